"""The VLA-0 recipe as pure functions: the action codec, the prompt and chat, masking, images, the sample encoder."""
