"""Tiny random-weight VLMs, built offline: ``make_tiny_model`` dispatches by family through
``vla0.model.families.FAMILIES`` (each family names its builder there). The Qwen2.5-VL one, with the
real Qwen2 vocabulary by default, is built here; ``vla0.testing.tiny_qwen3_vl`` and ``vla0.testing.tiny_smolvlm``
build the others, and ``vla0.testing.tiny_common`` holds what they share (the vocabularies, the text sizes).

The saved folder loads with plain ``transformers`` ``from_pretrained`` and with
``vla0.model.vlm.VLA0Model.from_pretrained``.
"""

from __future__ import annotations

import importlib
from dataclasses import asdict, dataclass
from pathlib import Path

from vla0.errors import UserError
from vla0.model.families import FAMILIES as _ALL_FAMILIES
from vla0.model.families import family_named
from vla0.testing.tiny_common import (  # noqa: F401  (the tiny vocabulary's names, re-exported)
    QWEN2_VL_CHAT_TEMPLATE,
    QWEN_PLAIN_ADDED_TOKENS,
    QWEN_SPECIAL_TOKENS,
    QWEN_VOCAB_ROWS,
    build_qwen2_tokenizer,
    build_small_tokenizer,
    mrope_section,
    padded_rows,
    qwen_vision_sizes,
    qwen_vision_token_ids,
    seeded_model,
    set_generation_ids,
    text_sizes,
)

FAMILIES = tuple(f.name for f in _ALL_FAMILIES if f.tiny)  # the families `make-tiny-model --family` builds


@dataclass
class TinyModelConfig:
    """Sizes of the tiny model. Defaults give ~10M parameters, most in the embedding."""

    hidden_size: int = 64
    num_layers: int = 2
    num_heads: int = 4
    num_kv_heads: int = 2
    intermediate_size: int = 128
    vision_hidden_size: int = 64
    vision_depth: int = 2
    vision_heads: int = 4
    vision_intermediate_size: int = 128
    vocab_size: int = 0  # 0: the real Qwen2 vocabulary (smolvlm: 512); N: a byte-level BPE of N tokens trained here
    seed: int = 0
    family: str = "qwen2_5_vl"  # one of FAMILIES

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise UserError(f"unknown model family {self.family!r}; known: {', '.join(FAMILIES)}")
        if self.vocab_size and self.vocab_size < 300:
            raise UserError("vocab_size must be 0 (the real Qwen vocabulary) or at least 300 (256 bytes + merges)")
        for name, value in asdict(self).items():
            if name not in ("seed", "vocab_size", "family") and (not isinstance(value, int) or value < 1):
                raise UserError(f"{name} must be a positive integer, got {value!r}")
        if self.hidden_size % self.num_heads or (self.hidden_size // self.num_heads) % 2:
            raise UserError("hidden_size / num_heads must be an even whole number (the head size)")
        if self.num_heads % self.num_kv_heads:
            raise UserError("num_heads must be a multiple of num_kv_heads")
        if self.vision_hidden_size % self.vision_heads:
            raise UserError("vision_hidden_size must be a multiple of vision_heads")


def build_tiny_processor(tokenizer=None):
    """Stock Qwen2.5-VL processor around the real tokenizer."""
    from transformers import Qwen2_5_VLProcessor
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import Qwen2VLImageProcessor
    from transformers.models.qwen2_vl.video_processing_qwen2_vl import Qwen2VLVideoProcessor

    tokenizer = tokenizer or build_qwen2_tokenizer()
    return Qwen2_5_VLProcessor(
        image_processor=Qwen2VLImageProcessor(),
        tokenizer=tokenizer,
        video_processor=Qwen2VLVideoProcessor(),
        chat_template=QWEN2_VL_CHAT_TEMPLATE,
    )


def build_tiny_model(config: TinyModelConfig | None = None, tokenizer=None):
    """A random-weight ``Qwen2_5_VLForConditionalGeneration`` sized by ``config``."""
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    cfg = config or TinyModelConfig()
    ids = {t: 151643 + i for i, t in enumerate(QWEN_SPECIAL_TOKENS)}
    rows = QWEN_VOCAB_ROWS
    if tokenizer is not None:
        ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}
        if cfg.vocab_size:
            rows = padded_rows(tokenizer)
    mrope = mrope_section(cfg.hidden_size // cfg.num_heads)
    text_config = text_sizes(
        cfg,
        rows,
        bos=ids["<|endoftext|>"],
        eos=ids["<|im_end|>"],
        pad=ids["<|endoftext|>"],
        rope_parameters={"rope_type": "default", "rope_theta": 1000000.0, "mrope_section": mrope},
    )
    vision_config = dict(
        **qwen_vision_sizes(cfg),
        fullatt_block_indexes=[cfg.vision_depth - 1],
        window_size=112,
        patch_size=14,
        spatial_merge_size=2,
        temporal_patch_size=2,
    )
    config = Qwen2_5_VLConfig(
        text_config=text_config, vision_config=vision_config, tie_word_embeddings=True, **qwen_vision_token_ids(ids)
    )
    return seeded_model(
        Qwen2_5_VLForConditionalGeneration,
        config,
        cfg.seed,
        eos=ids["<|im_end|>"],
        pad=ids["<|endoftext|>"],
        bos=ids["<|endoftext|>"],
    )


def build_tiny_qwen2_5_vl(cfg: TinyModelConfig):
    """The tiny Qwen2.5-VL -> (model, processor): the real Qwen2 vocabulary, or a small one of ``cfg.vocab_size``."""
    processor = build_tiny_processor(build_small_tokenizer(cfg.vocab_size) if cfg.vocab_size else None)
    return build_tiny_model(cfg, processor.tokenizer), processor


def make_tiny_model(out_dir: str | Path, config: TinyModelConfig | None = None) -> Path:
    """Build and save the tiny model of ``config.family`` and its processor into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = config or TinyModelConfig()
    module, function = family_named(cfg.family).tiny.split(":")
    model, processor = getattr(importlib.import_module(module), function)(cfg)
    model.save_pretrained(out)
    processor.save_pretrained(out)
    return out


def count_parameters(model) -> int:
    """Parameters of a model, or of a saved folder's safetensors (tied weights counted once)."""
    if isinstance(model, (str, Path)):
        from safetensors import safe_open

        with safe_open(str(Path(model) / "model.safetensors"), "pt") as f:
            return sum(_prod(f.get_slice(k).get_shape()) for k in f.keys())
    return sum(p.numel() for p in model.parameters())


def _prod(shape) -> int:
    n = 1
    for s in shape:
        n *= s
    return n
