"""vla0.model.decode_static: the preallocated cache with bucketed widths writes the tokens the
dynamic cache writes (greedy, grammar, speculative, one step; batch 1 and 4; three families), and
``torch.compile`` of its forwards writes them too, over whole episodes, with a bounded number of
graphs (dynamo's ``unique_graphs`` counter): none more once every width has been seen."""

import copy
import dataclasses

import numpy as np
import pytest
from conftest import TRAJECTORY, left_padded_observations, make_policy_config, trajectory_episode, trajectory_model
from torch._dynamo.utils import counters

from vla0.model.decode_static import cache_length, widths
from vla0.model.vlm import VLA0Model
from vla0.policy.local import Policy
from vla0.recipe.ensemble import EnsembleConfig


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
        obs = left_padded_observations(0, 4)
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


def graphs() -> int:
    return counters["stats"]["unique_graphs"]


def episode(policy: Policy, obs: list[dict]) -> tuple[list[np.ndarray], list[str]]:
    policy.reset()
    actions, texts = [], []
    for o in obs:
        actions.append(policy.act(o))
        texts.append(policy.previous_text)
    return actions, texts


@pytest.mark.slow  # inductor compiles ~20 graphs: minutes on 2 cores with a cold cache (seconds with a warm one)
def test_compiled_decoding_is_eager_token_for_token_with_bounded_graphs(tiny_model_dir):
    """An episode under speculative decoding and ensembling (a greedy first chunk, then verify
    forwards of many widths, each as wide as its draft): the same texts and actions as eager, at
    most one graph per width; a second episode compiles nothing. Then a batch of four (greedy,
    speculative, the grammar) and one step, compiled, equal eager. The untrained model at the
    trained policy's shapes (``TRAJECTORY``): compiling depends on shapes, not on weights."""
    horizon, dims, bins, length = TRAJECTORY
    model = trajectory_model(tiny_model_dir, horizon, dims, bins)
    model.vlm.eval()
    # the grammar: an untrained model's text is then always whole numbers, so every chunk drafts the next
    grammar = VLA0Model(model.vlm, model.processor, dataclasses.replace(model.config, constraint="grammar"))
    obs = trajectory_episode(horizon, length)[0]
    ensemble = EnsembleConfig(mode="v1", execute_steps=1)
    eager = episode(Policy(grammar, ensemble, decode="speculative"), obs)
    before = graphs()
    policy = Policy(grammar, ensemble, decode="speculative", compile=True)
    compiled = episode(policy, obs)
    assert compiled[1] == eager[1] and all(np.array_equal(a, b) for a, b in zip(compiled[0], eager[0]))
    budget = model.codec.max_text_tokens(horizon) + len(model.chat.end_ids)
    assert 1 < graphs() - before <= len(widths(budget))  # one per width seen, at batch 1
    seen = graphs()
    assert episode(policy, obs)[1] == eager[1] and graphs() == seen  # every shape seen: nothing compiled

    batch, texts = obs[2:6], eager[1][1:5]  # each observation's previous chunk: the draft
    previous = [(t, 1) for t in texts]
    for m, kwargs in ((model, dict(decode="speculative", previous=previous)), (grammar, dict(decode="greedy")),
                      (model, dict(steps=1))):  # fmt: skip
        want = [p.text for p in m.predict_chunks(batch, **kwargs)]
        assert [p.text for p in m.predict_chunks(batch, compile=True, **kwargs)] == want, kwargs
