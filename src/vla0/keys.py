"""Names shared across the package: the observation dict that every policy takes.

An observation is a plain dict:
  obs[IMAGES]      -> {camera name: HxWx3 uint8 numpy array, upright}
  obs[INSTRUCTION] -> str, the task in natural language
  obs[STATE]       -> optional 1-D float array (proprioception)

A camera is found under its exact key or its last dotted part: a checkpoint trained on
``observation.images.wrist`` reads ``images["wrist"]`` (``camera_key``, the one place the rule is).
"""

from collections.abc import Collection

IMAGES = "images"
INSTRUCTION = "instruction"
STATE = "state"

CONFIG_FILE = "vla0_config.json"  # inside every checkpoint folder
SCHEMA_VERSION = 1  # of the served messages and a policy's metadata: bumped when a field changes meaning


def camera_key(camera: str, keys: Collection[str]) -> str | None:
    """The key of ``keys`` that holds ``camera``: its exact name, else its last dotted part
    (``observation.images.wrist`` -> ``wrist``); None when neither is there."""
    if camera in keys:
        return camera
    short = camera.rsplit(".", 1)[-1]
    return short if short in keys else None
