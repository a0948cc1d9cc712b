"""The reference model's real shapes on the CPU.

Qwen2.5-VL-3B-Instruct's published config, with the text layers cut to 2 and everything else
as published (the 32-block vision tower, 2048-wide text, the 151,936-row tied output layer,
multimodal rotary settings, the image processor), random weights in bfloat16 (the published
dtype; float32 on a CPU without native bf16, where bf16 is emulated and many times slower), and the LIBERO preset: two 256x256 cameras centre-cropped to 224 and tiled 448x224,
H = 8, D = 7, B = 1000. The fast test checks the whole 36-layer architecture on the meta
device; the slow one runs one training step and one chunk generation for real.
"""

import math

import numpy as np
import pytest
import torch

from vla0.config import libero_policy
from vla0.recipe.chat import IGNORE
from vla0.testing.shapes import (
    IMAGE_PROCESSOR,
    PUBLISHED_PARAMETERS,
    TEXT,
    TOKEN_IDS,
    build_qwen25_vl_3b,
    build_qwen25_vl_3b_processor,
    cpu_dtype,
    expected_parameters,
    qwen25_vl_3b_config,
)
from vla0.testing.tiny import count_parameters

LAYERS = 2
CAMERAS = ("image", "wrist_image")


def _numel(module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_published_config_builds_the_published_architecture():
    from transformers import Qwen2_5_VLForConditionalGeneration

    with torch.device("meta"):  # shapes only: no memory
        vlm = Qwen2_5_VLForConditionalGeneration(qwen25_vl_3b_config())
    parts = expected_parameters()
    assert parts["total"] == PUBLISHED_PARAMETERS
    assert count_parameters(vlm) == PUBLISHED_PARAMETERS  # the tied output layer counted once
    assert _numel(vlm.model.visual) == parts["vision"]
    assert vlm.lm_head.weight is vlm.model.language_model.embed_tokens.weight
    assert len(vlm.model.language_model.layers) == 36 and len(vlm.model.visual.blocks) == 32
    attn = vlm.model.language_model.layers[0].self_attn
    assert (attn.q_proj.out_features, attn.k_proj.out_features) == (2048, 256)  # 16 heads, 2 KV heads of 128
    text = vlm.config.text_config
    assert sum(text.rope_parameters["mrope_section"]) * 2 == text.hidden_size // text.num_attention_heads
    assert vlm.model.visual.merger.mlp[-1].out_features == text.hidden_size
    cut = qwen25_vl_3b_config(LAYERS)
    assert (
        cut.text_config.num_hidden_layers == LAYERS
        and cut.vision_config.to_dict() == vlm.config.vision_config.to_dict()
    )
    assert expected_parameters(LAYERS)["total"] == PUBLISHED_PARAMETERS - 34 * (
        _numel(vlm.model.language_model.layers[0]))  # fmt: skip


def test_published_processor_settings_and_token_ids(tokenizer):
    from PIL import Image

    from vla0.model.encoder import pin_image_size

    processor = build_qwen25_vl_3b_processor(tokenizer)
    ip = processor.image_processor
    assert ip.size == {"shortest_edge": IMAGE_PROCESSOR["min_pixels"], "longest_edge": IMAGE_PROCESSOR["max_pixels"]}
    assert list(ip.image_mean) == IMAGE_PROCESSOR["image_mean"] and list(ip.image_std) == IMAGE_PROCESSOR["image_std"]
    # The config's special-token ids are the real tokenizer's: the image tokens land where the model looks.
    names = {"image_token_id": "<|image_pad|>", "video_token_id": "<|video_pad|>",
             "vision_start_token_id": "<|vision_start|>", "vision_end_token_id": "<|vision_end|>"}  # fmt: skip
    assert {k: tokenizer.convert_tokens_to_ids(t) for k, t in names.items()} == TOKEN_IDS
    assert tokenizer.convert_tokens_to_ids("<|im_end|>") == TEXT["eos_token_id"]
    pin_image_size(processor, 224, 448)  # the LIBERO preset: two 224 crops side by side
    out = ip(images=[Image.new("RGB", (448, 224))], return_tensors="pt")
    assert out["image_grid_thw"].tolist() == [[1, 16, 32]]  # 16 x 32 patches of 14 px -> 8 x 16 = 128 tokens


def _libero_sample(rng, actions=True):
    s = {"images": {c: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for c in CAMERAS},
         "instruction": "put the black bowl on the plate"}  # fmt: skip
    if actions:
        s["actions"] = rng.uniform(-1, 1, (8, 7))
    return s


def _peak_rss_gib() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux reports KiB


@pytest.mark.slow
def test_real_shapes_one_training_step_and_one_chunk(tokenizer, capsys):
    import time

    from vla0.model.vlm import VLA0Model

    vlm = build_qwen25_vl_3b(LAYERS, dtype=cpu_dtype())  # bf16 (published) where the CPU has it natively
    processor = build_qwen25_vl_3b_processor(tokenizer)
    config = libero_policy()
    config.action.low, config.action.high = [-1.0] * 7, [1.0] * 7
    model = VLA0Model(vlm, processor, config)
    assert count_parameters(vlm) == expected_parameters(LAYERS)["total"] == 1_134_005_248
    assert _numel(vlm.model.visual) == expected_parameters(LAYERS)["vision"]

    # One training sample at the LIBERO preset's sizes.
    rng = np.random.default_rng(0)
    sample = _libero_sample(rng)
    feat = model.encode(sample, train=True, rng=rng)
    ids = feat["input_ids"]
    vision = int((ids == vlm.config.image_token_id).sum())
    assert vision == 128  # 448x224 px / 14 px patches / 2x2 merge
    assert feat["vision"]["image_grid_thw"].tolist() == [[1, 16, 32]]
    assert tuple(feat["vision"]["pixel_values"].shape) == (512, 3 * 2 * 14 * 14)  # patches x (C, T, 14, 14)
    supervised = int((feat["labels"] != IGNORE).sum())
    action_text = model.codec.encode(sample["actions"])
    tail = len(model.chat.end_ids) + len(model.chat.trailer_ids)
    start = len(ids) - tail - len(action_text)  # one token per digit or space
    span = slice(start, len(ids) - tail)
    kept = int((feat["labels"][span] != IGNORE).sum())
    masked = int((ids[span] == model.chat.mask_id).sum())  # "?" positions leave the loss
    assert kept + masked == len(action_text) and masked < 0.5 * len(action_text)
    assert supervised == kept + len(model.chat.end_ids)
    prompt = start - vision  # text tokens of the prompt: system prompt, instruction, chat template
    batch = model.collate([feat])
    opt = torch.optim.SGD(vlm.parameters(), lr=1e-5)  # AdamW's two states would add 4.5 GB
    vlm.train()
    t = time.perf_counter()
    loss = model.loss(batch)
    loss.backward()
    step_grads = {
        "vision patch embedding": vlm.model.visual.patch_embed.proj.weight.grad,  # the far end of the vision tower
        "vision merger": vlm.model.visual.merger.mlp[-1].weight.grad,
        "text layer 0": vlm.model.language_model.layers[0].mlp.down_proj.weight.grad,
        "tied embedding": vlm.model.language_model.embed_tokens.weight.grad,
    }
    for name, g in step_grads.items():
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0, name
    opt.step()
    opt.zero_grad(set_to_none=True)
    step_s = time.perf_counter() - t
    assert math.isfinite(loss.item())
    # Random weights spread the probability over the whole vocabulary: ln(V) plus a little for
    # the random logits' spread (std ~0.9 at initializer_range 0.02 and width 2048).
    assert math.log(TEXT["vocab_size"]) - 0.5 < loss.item() < math.log(TEXT["vocab_size"]) + 1.5
    assert all(torch.isfinite(p).all() for p in vlm.parameters())
    step_peak = _peak_rss_gib()
    del opt, step_grads

    # One chunk: greedy, constrained to digits, space and end-of-turn.
    t = time.perf_counter()
    results, texts = model.predict([_libero_sample(rng, actions=False)])
    gen_s = time.perf_counter() - t
    max_new = model.codec.max_text_tokens(8) + len(model.chat.end_ids)
    n_new = len(model.tokenizer.encode(texts[0], add_special_tokens=False))
    assert set(texts[0]) <= set("0123456789 ") and 0 < n_new <= max_new
    assert results[0].actions.shape == (8, 7) and np.isfinite(results[0].actions).all()
    assert (np.abs(results[0].actions) <= 1.0).all()
    with capsys.disabled():
        print(f"\nreal shapes: {count_parameters(vlm):,} parameters; tokens per sample {len(ids)} = {prompt} prompt "
              f"text + {vision} vision + {len(action_text)} action + {tail} end ({supervised} supervised); step {step_s:.1f} s (loss {loss.item():.2f}); "
              f"chunk {gen_s:.1f} s ({n_new} tokens); peak RSS {step_peak:.1f} GiB after the step, "
              f"{_peak_rss_gib():.1f} GiB at the end")  # fmt: skip
