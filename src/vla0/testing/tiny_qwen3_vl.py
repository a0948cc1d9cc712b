"""A tiny random-weight Qwen3-VL (``Qwen3VLForConditionalGeneration`` + ``Qwen3VLProcessor``), offline.

Same tokenizer family as Qwen2.5-VL (the Qwen2 vocabulary and special tokens, or the small
BPE trained with Qwen2's pre-tokenisation), so the action text and the end-of-turn token are
the same. What differs for VLA-0: 16-pixel patches (image sides are multiples of 32, not 28),
interleaved multimodal rope, DeepStack visual features, and a chat template with no default
system message (the VLA-0 prompt always brings its own).
"""

from __future__ import annotations

from vla0.testing.tiny_common import (
    QWEN_SPECIAL_TOKENS,
    build_qwen2_tokenizer,
    build_small_tokenizer,
    mrope_section,
    padded_rows,
    qwen_vision_sizes,
    qwen_vision_token_ids,
    seeded_model,
    text_sizes,
)

# Qwen3-VL's chat template, as published with the Instruct models, without tools and reasoning.
QWEN3_VL_CHAT_TEMPLATE = (
    "{%- set image_count = namespace(value=0) %}{%- set video_count = namespace(value=0) %}"
    "{%- for message in messages %}"
    "{{- '<|im_start|>' + message.role + '\\n' }}"
    "{%- if message.content is string %}{{- message.content }}{%- else %}"
    "{%- for content in message.content %}"
    "{%- if content.type == 'image' or 'image' in content or 'image_url' in content %}"
    "{%- set image_count.value = image_count.value + 1 %}"
    "{%- if add_vision_id %}{{- 'Picture ' ~ image_count.value ~ ': ' }}{%- endif %}"
    "{{- '<|vision_start|><|image_pad|><|vision_end|>' }}"
    "{%- elif content.type == 'video' or 'video' in content %}"
    "{%- set video_count.value = video_count.value + 1 %}"
    "{%- if add_vision_id %}{{- 'Video ' ~ video_count.value ~ ': ' }}{%- endif %}"
    "{{- '<|vision_start|><|video_pad|><|vision_end|>' }}"
    "{%- elif 'text' in content %}{{- content.text }}{%- endif %}"
    "{%- endfor %}{%- endif %}"
    "{{- '<|im_end|>\\n' }}"
    "{%- endfor %}"
    "{%- if add_generation_prompt %}{{- '<|im_start|>assistant\\n' }}{%- endif %}"
)

PATCH_SIZE = 16
MERGE_SIZE = 2


def build_tiny(cfg):
    """The tiny Qwen3-VL of a ``TinyModelConfig`` -> (model, processor): the real Qwen2 vocabulary, or a small one."""
    tokenizer = build_small_tokenizer(cfg.vocab_size) if cfg.vocab_size else build_qwen2_tokenizer()
    processor = build_qwen3_vl_processor(tokenizer)
    return build_qwen3_vl_model(cfg, processor.tokenizer), processor


def build_qwen3_vl_processor(tokenizer):
    from transformers import Qwen3VLProcessor
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import Qwen2VLImageProcessor
    from transformers.models.qwen3_vl.video_processing_qwen3_vl import Qwen3VLVideoProcessor

    tokenizer.chat_template = QWEN3_VL_CHAT_TEMPLATE
    return Qwen3VLProcessor(
        image_processor=Qwen2VLImageProcessor(patch_size=PATCH_SIZE, merge_size=MERGE_SIZE),
        tokenizer=tokenizer,
        video_processor=Qwen3VLVideoProcessor(patch_size=PATCH_SIZE, merge_size=MERGE_SIZE),
        chat_template=QWEN3_VL_CHAT_TEMPLATE,
    )


def build_qwen3_vl_model(cfg, tokenizer):
    """A random ``Qwen3VLForConditionalGeneration`` sized by a ``TinyModelConfig``."""
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}
    rows = padded_rows(tokenizer)
    head_dim = cfg.hidden_size // cfg.num_heads
    mrope = mrope_section(head_dim)
    text_config = text_sizes(
        cfg,
        rows,
        bos=ids["<|endoftext|>"],
        eos=ids["<|im_end|>"],
        pad=ids["<|endoftext|>"],
        head_dim=head_dim,
        rope_parameters={
            "rope_type": "default",
            "rope_theta": 5000000.0,
            "mrope_section": mrope,
            "mrope_interleaved": True,
        },
    )
    vision_config = dict(
        **qwen_vision_sizes(cfg),
        patch_size=PATCH_SIZE,
        spatial_merge_size=MERGE_SIZE,
        temporal_patch_size=2,
        num_position_embeddings=256,  # a 16 x 16 grid of learned positions, interpolated
        deepstack_visual_indexes=[cfg.vision_depth - 1],
    )
    config = Qwen3VLConfig(
        text_config=text_config, vision_config=vision_config, tie_word_embeddings=True, **qwen_vision_token_ids(ids)
    )
    return seeded_model(
        Qwen3VLForConditionalGeneration,
        config,
        cfg.seed,
        eos=ids["<|im_end|>"],
        pad=ids["<|endoftext|>"],
        bos=ids["<|endoftext|>"],
    )
