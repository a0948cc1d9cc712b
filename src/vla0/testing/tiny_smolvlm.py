"""A tiny random-weight SmolVLM2 (``SmolVLMForConditionalGeneration`` + ``SmolVLMProcessor``), offline.

SmolVLM2's own vocabulary (SmolLM2's, 49k tokens) cannot be downloaded here, so the tokenizer
is a byte-level BPE trained in place with SmolLM2's pre-tokenisation (every digit its own
piece, then GPT-2's byte-level split) plus SmolVLM's special tokens, and the chat template is
the one published with SmolVLM2. The folder loads with plain ``transformers`` and with vla0.

Differences from Qwen2.5-VL that matter to VLA-0 (see docs/models.md): one ``<image>`` per
image in the template, expanded by the processor to ``image_seq_len`` tokens between
``<fake_token_around_image><global-img>`` and ``<fake_token_around_image>``; the turn ends
with ``<end_of_utterance>``; the assistant text follows ``Assistant:`` after a space; every
image is a square; no "Picture N:" labels.
"""

from __future__ import annotations

from vla0.testing.tiny_common import padded_rows, seeded_model, small_vocab_corpus, text_sizes

# The special tokens of SmolVLM2's tokenizer that the processor and the template use.
SMOLVLM_SPECIAL_TOKENS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<fake_token_around_image>",
    "<image>",
    "<global-img>",
    "<end_of_utterance>",
    "<video>",
]

# SmolVLM2's chat template, as published with the SmolVLM2 Instruct models (system, user with images, assistant).
SMOLVLM_CHAT_TEMPLATE = (
    "<|im_start|>{% for message in messages %}{{message['role'] | capitalize}}"
    "{% if message['content'][0]['type'] == 'image' %}{{':'}}{% else %}{{': '}}{% endif %}"
    "{% for line in message['content'] %}{% if line['type'] == 'text' %}{{line['text']}}"
    "{% elif line['type'] == 'image' %}{{ '<image>' }}{% elif line['type'] == 'video' %}{{ '<video>' }}"
    "{% endif %}{% endfor %}<end_of_utterance>\n{% endfor %}"
    "{% if add_generation_prompt %}{{ 'Assistant:' }}{% endif %}"
)

# Vision geometry: patch 8 px, pixel shuffle 2 -> one image token per 16x16 pixels.
PATCH_SIZE = 8
SCALE_FACTOR = 2
NATIVE_IMAGE_SIZE = 64  # (64 / 16) ** 2 = 16 image tokens per image at the native size
DEFAULT_VOCAB = 512  # TinyModelConfig.vocab_size 0: SmolVLM2's own vocabulary is not available offline


def build_tiny(cfg):
    """The tiny SmolVLM2 of a ``TinyModelConfig`` -> (model, processor)."""
    processor = build_smolvlm_processor(build_smolvlm_tokenizer(cfg.vocab_size or DEFAULT_VOCAB))
    return build_smolvlm_model(cfg, processor.tokenizer), processor


def build_smolvlm_tokenizer(vocab_size: int):
    """Byte-level BPE with SmolLM2's pre-tokenisation (digits single) and SmolVLM's special tokens."""
    from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Digits(individual_digits=True),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True),
        ]
    )
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size - len(SMOLVLM_SPECIAL_TOKENS),
        show_progress=False,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    )
    corpus = small_vocab_corpus() + ["System: User: Assistant: User:<image>"]
    bpe.train_from_iterator(corpus, trainer)
    base = bpe.get_vocab_size()
    bpe.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in SMOLVLM_SPECIAL_TOKENS])
    tok = PreTrainedTokenizerFast(
        tokenizer_object=bpe,
        bos_token="<|im_start|>",
        eos_token="<end_of_utterance>",
        pad_token="<|im_end|>",
        unk_token=None,
    )
    for i, t in enumerate(SMOLVLM_SPECIAL_TOKENS):  # after the BPE tokens, in order: ids cannot drift
        if tok.convert_tokens_to_ids(t) != base + i:
            raise RuntimeError(f"{t} got id {tok.convert_tokens_to_ids(t)}, expected {base + i}")
    tok.chat_template = SMOLVLM_CHAT_TEMPLATE
    return tok


def build_smolvlm_processor(tokenizer):
    from transformers import SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor

    side = NATIVE_IMAGE_SIZE
    image_processor = SmolVLMImageProcessor(
        size={"longest_edge": side}, max_image_size={"longest_edge": side}, do_image_splitting=False
    )
    video_processor = SmolVLMVideoProcessor(size={"longest_edge": side}, max_image_size={"longest_edge": side})
    seq = (side // (PATCH_SIZE * SCALE_FACTOR)) ** 2
    return SmolVLMProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video_processor,
        image_seq_len=seq,
        chat_template=SMOLVLM_CHAT_TEMPLATE,
    )


def build_smolvlm_model(cfg, tokenizer):
    """A random ``SmolVLMForConditionalGeneration`` sized by a ``TinyModelConfig``."""
    from transformers import SmolVLMConfig, SmolVLMForConditionalGeneration

    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SMOLVLM_SPECIAL_TOKENS}
    rows = padded_rows(tokenizer)
    text_config = text_sizes(
        cfg,
        rows,
        bos=ids["<|im_start|>"],
        eos=ids["<end_of_utterance>"],
        pad=ids["<|im_end|>"],
        model_type="llama",
        rope_parameters={"rope_type": "default", "rope_theta": 100000.0},
    )
    vision_config = dict(
        hidden_size=cfg.vision_hidden_size,
        intermediate_size=cfg.vision_intermediate_size,
        num_hidden_layers=cfg.vision_depth,
        num_attention_heads=cfg.vision_heads,
        image_size=NATIVE_IMAGE_SIZE,
        patch_size=PATCH_SIZE,
    )
    config = SmolVLMConfig(
        text_config=text_config,
        vision_config=vision_config,
        scale_factor=SCALE_FACTOR,
        image_token_id=ids["<image>"],
        tie_word_embeddings=True,
        pad_token_id=ids["<|im_end|>"],
    )
    return seeded_model(
        SmolVLMForConditionalGeneration,
        config,
        cfg.seed,
        eos=ids["<end_of_utterance>"],
        pad=ids["<|im_end|>"],
        bos=ids["<|im_start|>"],
    )
