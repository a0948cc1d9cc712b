"""vla0.model.decode_static: the preallocated cache with bucketed widths writes the tokens the
dynamic cache writes (greedy, grammar, speculative, one step; batch 1 and 4; three families)."""

import copy
import dataclasses

import numpy as np
import pytest
from conftest import SMALL_VOCAB, make_policy_config, random_sample

from vla0.model.decode_static import cache_length, widths
from vla0.model.vlm import VLA0Model


@pytest.fixture(scope="module")
def qwen3_vl_model_dir(tmp_path_factory):
    from vla0.testing.tiny import TinyModelConfig, make_tiny_model

    folder = tmp_path_factory.mktemp("tiny-qwen3-vl")
    return make_tiny_model(folder, TinyModelConfig(family="qwen3_vl", vocab_size=SMALL_VOCAB))


def observations(seed: int, n: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    obs = [random_sample(rng, with_actions=False) for _ in range(n)]
    for i, o in enumerate(obs):
        o["instruction"] = "x" * (i + 1) + " open the drawer"  # prompts of different lengths: left padding
    return obs


def test_widths_and_cache_length():
    assert widths(1) == [1] and widths(49) == [1, 2, 4, 8, 16, 32, 49] and widths(64) == [1, 2, 4, 8, 16, 32, 64]
    assert cache_length(100, 49) == 256 and cache_length(30, 49) == 128  # prompt + 2 x budget, in steps of 128


# The families whose position handling differs: Qwen2.5-VL's [4, B, L] rotary positions from the
# image grid, Qwen3-VL's (the same scheme, deepstack visual layers), SmolVLM2's plain 1-D ones.
@pytest.mark.parametrize(
    "folder, size", [("tiny_model_dir", 56), ("qwen3_vl_model_dir", 64), ("smolvlm_model_dir", 64)]
)
def test_static_cache_decodes_the_dynamic_caches_tokens(request, folder, size):
    """Eager, no compiling: the cache, the widths and the padding alone. Greedy and the grammar,
    speculative (a good, a wrong and no draft: rows accept, reject and finish apart) and one step,
    alone and in a left-padded batch of four; the counters too."""
    folder = request.getfixturevalue(folder)
    cfg = make_policy_config(folder, horizon=2, dims=3, bins=100, tile=size == 56, size=size)
    for constraint in ("tokens", "grammar"):
        model = VLA0Model.from_pretrained(str(folder), dataclasses.replace(cfg, constraint=constraint))
        model.vlm.eval()
        obs = observations(0, 4)
        for group in (obs[:1], obs):
            batch = model.collate([model.encode(o) for o in group], padding_side="left")
            ids, stats = model.decode_ids(copy.deepcopy(batch))
            assert model.decode_ids(copy.deepcopy(batch), static=True) == (ids, stats)
            drafts = [model.tokenizer.decode(r).split() for r in ids]
            drafts[-1], drafts[len(drafts) // 2] = ["5", "17", "99"] * 2, []
            spec = model.decode_ids(copy.deepcopy(batch), drafts=drafts)
            assert spec[0] == ids and model.decode_ids(copy.deepcopy(batch), drafts=drafts, static=True) == spec
            one = model.decode_ids(copy.deepcopy(batch), steps=1, drafts=drafts)
            assert model.decode_ids(copy.deepcopy(batch), steps=1, drafts=drafts, static=True) == one
        # the drafts were used, not only greedy (the untrained SmolVLM2 accepts none of them)
        assert folder.name.startswith("tiny-smolvlm") or any(s.accepted_draft_tokens for s in spec[1])
