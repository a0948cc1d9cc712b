"""The published shapes of ``Qwen/Qwen2.5-VL-3B-Instruct``, for random-weight models of the real size.

The reference model cannot be downloaded everywhere (CI, offline machines), yet its shapes
decide what the recipe costs: 128 vision tokens from a 32-layer, 1280-wide vision tower,
a 2048-wide text model and a 151,936-row tied output layer. This module writes the model's
published ``config.json`` and ``preprocessor_config.json`` down as data, builds
``Qwen2_5_VLForConditionalGeneration`` from them with random weights (optionally with fewer
text layers; every other shape stays as published), and counts the parameters those
shapes imply, so a test can check that what transformers built is the real architecture.
It knows nothing of the VLA-0 recipe.
"""

from __future__ import annotations

MODEL_ID = "Qwen/Qwen2.5-VL-3B-Instruct"

# From the model's config.json on the Hugging Face hub (top level; transformers 5 reads
# the text fields into text_config). "rope_scaling": {"type": "mrope", "mrope_section":
# [16, 24, 24]} there is written as transformers 5's rope_parameters.
TEXT = dict(
    vocab_size=151936,
    hidden_size=2048,
    intermediate_size=11008,
    num_hidden_layers=36,
    num_attention_heads=16,
    num_key_value_heads=2,  # grouped-query attention: head_dim 128, so k/v are 256 wide
    hidden_act="silu",
    max_position_embeddings=128000,
    rms_norm_eps=1e-6,
    rope_parameters={"rope_type": "default", "rope_theta": 1000000.0, "mrope_section": [16, 24, 24]},
    use_sliding_window=False,
    sliding_window=32768,
    max_window_layers=70,
    attention_dropout=0.0,
    initializer_range=0.02,
    tie_word_embeddings=True,
    bos_token_id=151643,
    eos_token_id=151645,
)

# config.json's "vision_config" (its "in_chans" is transformers' in_channels).
VISION = dict(
    depth=32,
    hidden_size=1280,
    hidden_act="silu",
    intermediate_size=3420,
    num_heads=16,
    in_channels=3,
    out_hidden_size=2048,  # = the text hidden size: the merger projects into the text model
    patch_size=14,
    spatial_merge_size=2,
    temporal_patch_size=2,
    window_size=112,
    fullatt_block_indexes=[7, 15, 23, 31],  # the other 28 blocks attend within 112-pixel windows
    tokens_per_second=2,
)

# config.json's special-token ids (the Qwen2 tokenizer gives the same ids to these tokens).
TOKEN_IDS = dict(image_token_id=151655, video_token_id=151656, vision_start_token_id=151652, vision_end_token_id=151653)

# preprocessor_config.json (image_processor_type Qwen2VLImageProcessor); the mean/std are CLIP's.
IMAGE_PROCESSOR = dict(
    min_pixels=3136,
    max_pixels=12845056,
    patch_size=14,
    temporal_patch_size=2,
    merge_size=2,
    image_mean=[0.48145466, 0.4578275, 0.40821073],
    image_std=[0.26862954, 0.26130258, 0.27577711],
)

# Parameters of the whole published model: the hub lists 3.75B; the exact figure is the sum
# of the per-module counts in a public summary of the model (patch embedding 1,505,280,
# vision block 19,702,200, merger 36,708,608, decoder layer 77,076,992, embedding
# 311,164,928, final norm 2,048). expected_parameters() must reproduce it from the shapes above.
PUBLISHED_PARAMETERS = 3_754_622_976


def qwen25_vl_3b_config(num_hidden_layers: int | None = None):
    """The published config as a transformers ``Qwen2_5_VLConfig``; optionally fewer text layers."""
    from transformers import Qwen2_5_VLConfig

    text = dict(TEXT, pad_token_id=TEXT["bos_token_id"])
    if num_hidden_layers is not None:
        text["num_hidden_layers"] = num_hidden_layers
    return Qwen2_5_VLConfig(text_config=text, vision_config=dict(VISION), tie_word_embeddings=True, **TOKEN_IDS)


def expected_parameters(num_hidden_layers: int = TEXT["num_hidden_layers"]) -> dict[str, int]:
    """Parameter counts that the published shapes imply, per part (tied output layer counted once)."""
    v, t = VISION, TEXT
    vh, vi = v["hidden_size"], v["intermediate_size"]
    patch = v["in_channels"] * v["temporal_patch_size"] * v["patch_size"] ** 2 * vh  # Conv3d, no bias
    block = (
        2 * vh  # two RMSNorms
        + (vh * 3 * vh + 3 * vh)  # qkv (with bias)
        + (vh * vh + vh)  # attention output
        + (2 * (vh * vi + vi) + vi * vh + vh)  # gated MLP (with biases)
    )
    merged = vh * v["spatial_merge_size"] ** 2  # 2x2 neighbouring patches concatenated
    merger = vh + merged * merged + merged + merged * v["out_hidden_size"] + v["out_hidden_size"]
    h, i = t["hidden_size"], t["intermediate_size"]
    kv = t["num_key_value_heads"] * (h // t["num_attention_heads"])
    layer = (
        (h * h + h)  # q (with bias)
        + 2 * (h * kv + kv)  # k, v (with bias)
        + h * h  # o (no bias)
        + 3 * h * i  # gate, up, down (no bias)
        + 2 * h  # two RMSNorms
    )
    parts = {
        "vision": patch + v["depth"] * block + merger,
        "embedding": t["vocab_size"] * h,  # tied: also the output layer
        "text_layers": num_hidden_layers * layer + h,  # + the final RMSNorm
    }
    parts["total"] = sum(parts.values())
    return parts


def cpu_dtype():
    """bfloat16 where this CPU multiplies it natively (oneDNN's bf16 path: AVX-512 and newer),
    else float32: on an AVX2-only CPU bf16 products are emulated and the real-shapes training
    step takes many minutes instead of ~20 s."""
    import torch

    try:
        fast = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        fast = False
    return torch.bfloat16 if fast else torch.float32


def build_qwen25_vl_3b(num_hidden_layers: int | None = None, dtype=None, seed: int = 0):
    """A random-weight ``Qwen2_5_VLForConditionalGeneration`` of the published shapes."""
    import torch
    from transformers import Qwen2_5_VLForConditionalGeneration

    config = qwen25_vl_3b_config(num_hidden_layers)
    torch.manual_seed(seed)
    # Initialised in float32 and then cast: torch's normal_ is ~4x slower in bfloat16 on
    # the CPU (a minute for 1.1B parameters), and .to() casts one tensor at a time.
    model = Qwen2_5_VLForConditionalGeneration(config)
    if dtype is not None:
        model.to(dtype)
    gen = model.generation_config
    gen.eos_token_id, gen.pad_token_id, gen.bos_token_id = (
        TEXT["eos_token_id"],
        TEXT["bos_token_id"],
        TEXT["bos_token_id"],
    )
    return model


def build_qwen25_vl_3b_processor(tokenizer=None):
    """The stock Qwen2.5-VL processor with the published image-processor settings.

    ``tokenizer`` defaults to the real Qwen2 tokenizer built offline (``vla0.testing.tiny``).
    """
    from transformers.models.qwen2_vl.image_processing_qwen2_vl import Qwen2VLImageProcessor

    from vla0.testing.tiny import build_qwen2_tokenizer, build_tiny_processor

    processor = build_tiny_processor(tokenizer or build_qwen2_tokenizer())
    ip = IMAGE_PROCESSOR
    processor.image_processor = Qwen2VLImageProcessor(
        size={"shortest_edge": ip["min_pixels"], "longest_edge": ip["max_pixels"]},
        patch_size=ip["patch_size"],
        temporal_patch_size=ip["temporal_patch_size"],
        merge_size=ip["merge_size"],
        image_mean=ip["image_mean"],
        image_std=ip["image_std"],
    )
    return processor
