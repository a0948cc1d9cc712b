"""vla0.model.decode synchronises host and device at most once per forward (docs/decoding.md).

On a GPU every ``tolist``/``item``/``bool`` of a device tensor, every ``nonzero`` or boolean-mask
index, every blocking host-to-device copy (``.to(device)``, ``torch.tensor(..., device=)``,
indexing with a Python list) stalls the host until the device has caught up. This machine has
no GPU, so the test counts the calls that would be such a transfer, with a ``TorchFunctionMode``
around ``vla0.model.decode.decode``, bucketed per forward of the model. The model's own code (its
forward, the positions it computes for generation) is generate's and is not counted. Each
forward may read once (the greedy choices) and upload once, from pinned memory with
``non_blocking`` (no synchronisation); a blocking copy is one too many. Greedy, the grammar, the
repetition penalty, batched speculative decoding with holes and rows leaving the batch, one
step, and the reference mode without a cache are all covered; the tokens themselves are
tests/test_decode.py's."""

import collections
import copy
import dataclasses

import numpy as np
import pytest
import torch
from conftest import make_policy_config, random_sample
from torch.overrides import TorchFunctionMode

import vla0.model.vlm
from vla0.model.vlm import VLA0Model

READS = {"tolist", "item", "__bool__", "__int__", "__float__", "__index__", "cpu", "numpy", "nonzero", "masked_select",
         "unique", "argwhere"}  # fmt: skip


def transfer(func, args: tuple, kwargs: dict) -> str | None:
    """'sync' (a read, or a blocking copy to a device), 'upload' (non_blocking) or None."""
    name = getattr(func, "__name__", "")
    if name in READS:
        return "sync"
    if name in ("__getitem__", "__setitem__") and len(args) > 1:
        for index in args[1] if isinstance(args[1], tuple) else (args[1],):
            if isinstance(index, list) or (isinstance(index, torch.Tensor) and index.dtype == torch.bool):
                return "sync"  # a list is copied to the device first; a mask becomes indices through nonzero
    if name in ("to", "cuda", "copy_"):
        targets = [a for a in (*args[1:], *kwargs.values()) if isinstance(a, (torch.device, str, torch.Tensor))]
        if name == "to" and not targets:
            return None  # a dtype
        blocking = not (kwargs.get("non_blocking") or (name == "copy_" and len(args) > 2 and args[2]))
        return "sync" if blocking else "upload"
    if name in ("tensor", "as_tensor", "asarray") and kwargs.get("device") is not None:
        return "sync"
    return None


class Transfers(TorchFunctionMode):
    """Per forward of the model: the transfers of the decode loop since the forward before it
    started. ``before``: those before the first forward (setting up)."""

    def __init__(self, vlm):
        super().__init__()
        self.before, self.forwards, self.inside = collections.Counter(), [], 0
        modules = [vlm, *([vlm.model] if hasattr(vlm, "model") else [])]
        self.hooks = [m.register_forward_pre_hook(self.enter) for m in modules]
        self.hooks += [m.register_forward_hook(self.leave) for m in modules]
        positions = vlm._prepare_position_ids_for_generation  # the model's own code, as generate calls it

        def own(*args, **kwargs):
            self.inside += 1
            try:
                return positions(*args, **kwargs)
            finally:
                self.inside -= 1

        vlm._prepare_position_ids_for_generation = own
        self.vlm = vlm

    def enter(self, *_):
        if not self.inside:
            self.forwards.append(collections.Counter())
        self.inside += 1

    def leave(self, *_):
        self.inside -= 1

    def close(self):
        for h in self.hooks:
            h.remove()
        del self.vlm._prepare_position_ids_for_generation

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        kind = None if self.inside else transfer(func, args, kwargs)
        if kind:
            (self.forwards[-1] if self.forwards else self.before)[kind] += 1
        return func(*args, **kwargs)


@pytest.fixture
def count(monkeypatch):
    """``count(model, fn)`` -> (``fn()``, the ``Transfers`` of every decode loop it ran)."""
    decode = vla0.model.vlm.decode_batch

    def run(model, fn):
        runs = []

        def counted(vlm, *args, **kwargs):
            mode = Transfers(vlm)
            try:
                with mode:
                    return decode(vlm, *args, **kwargs)
            finally:
                mode.close()
                runs.append(mode)

        monkeypatch.setattr(vla0.model.vlm, "decode_batch", counted)
        try:
            return fn(), runs
        finally:
            monkeypatch.setattr(vla0.model.vlm, "decode_batch", decode)

    return run


def assert_budget(runs: list[Transfers]) -> None:
    """At most one synchronisation and one upload per forward; setting up: the output vocabulary
    and the constraint's table uploaded, nothing waited for."""
    assert runs and all(len(r.forwards) > 1 for r in runs)
    for r in runs:
        per_forward = [dict(c) for c in r.forwards]
        assert r.before["sync"] == 0 and r.before["upload"] <= 2, dict(r.before)
        assert all(c["sync"] <= 1 and c["upload"] <= 1 for c in r.forwards), per_forward
        assert sum(c["sync"] for c in r.forwards) == len(r.forwards)  # the choices, read once per forward


@pytest.mark.parametrize("folder, tile, size", [("tiny_model_dir", True, 56), ("smolvlm_model_dir", False, 64)])
def test_greedy_with_the_grammar_and_a_repetition_penalty_syncs_once_per_forward(request, folder, tile, size, count):
    """A left-padded batch, under the grammar, with the repetition penalty Qwen ships; Qwen2.5-VL
    and SmolVLM2 (whose images are squares, one per camera)."""
    folder = request.getfixturevalue(folder)
    cfg = make_policy_config(folder, horizon=2, dims=3, bins=100, tile=tile, size=size)
    model = VLA0Model.from_pretrained(str(folder), dataclasses.replace(cfg, constraint="grammar"))
    model.vlm.eval()
    model.vlm.generation_config.repetition_penalty = 1.05
    rng = np.random.default_rng(0)
    obs = [random_sample(rng, with_actions=False) for _ in range(3)]
    for i, o in enumerate(obs):
        o["instruction"] = "x" * (i + 1) + " open the drawer"  # prompts of different lengths: left padding
    batch = model.collate([model.encode(o) for o in obs], padding_side="left")
    plain = model.decode_ids(copy.deepcopy(batch))[0]
    ids, runs = count(model, lambda: model.decode_ids(copy.deepcopy(batch))[0])
    assert ids == plain  # counting changes nothing
    assert_budget(runs)
    _, runs = count(model, lambda: model.decode_ids(copy.deepcopy(batch), use_cache=False))  # rows stay, recomputed
    assert_budget(runs)


def test_batched_speculative_with_holes_and_rows_leaving_syncs_once_per_forward(trained, count):
    """Good, missing and wrong drafts in one batch: rows reject slots others keep (holes) and
    finish at different forwards (they leave the cache); then one step, and greedy."""
    model, episode = trained
    obs = [episode[3], episode[5], episode[1], episode[6]]
    texts = [p.text for p in model.predict_chunks([episode[2], episode[4], episode[0], episode[5]])]
    previous = [(texts[0], 1), (texts[1], 1), (None, 1), ("99 98 97 " * 4, 1)]
    out, runs = count(model, lambda: model.predict_chunks(obs, decode="speculative", previous=previous))
    assert [p.text for p in out] == [p.text for p in model.predict_chunks(obs)]
    assert out[0].stats.accepted_draft_tokens > 0 and len({p.stats.forward_passes for p in out}) > 1
    assert_budget(runs)
    _, runs = count(model, lambda: model.predict_chunks(obs, steps=1, decode="speculative", previous=previous))
    assert_budget(runs)
    _, runs = count(model, lambda: model.predict_chunks(obs))
    assert_budget(runs)


def test_fp16_outputs_that_overflow_are_one_line_naming_the_dtype_read_with_the_choices(tiny_model_dir, count):
    """fp16 weights scaled to overflow (the final norm's weight x 1e5: past fp16's 65,504): argmax
    over NaN or inf would pick a fixed token and return garbage. The finite check rides in the one
    read each forward already makes."""
    from vla0.model.decode_device import NonFiniteLogits

    cfg = make_policy_config(tiny_model_dir, horizon=2, dims=3, bins=100)
    model = VLA0Model.from_pretrained(str(tiny_model_dir), cfg, dtype=torch.float16)
    model.vlm.eval()
    obs = random_sample(np.random.default_rng(0), with_actions=False)
    batch = model.collate([model.encode(obs)], padding_side="left")
    ids, runs = count(model, lambda: model.decode_ids(copy.deepcopy(batch))[0])  # finite fp16: decodes
    assert ids and len(runs[0].forwards) > 1
    assert_budget(runs)  # the check costs no read of its own
    with torch.no_grad():
        model.vlm.get_decoder().norm.weight.mul_(1e5)
    with pytest.raises(NonFiniteLogits) as e:
        model.decode_ids(copy.deepcopy(batch))
    line = str(e.value)
    assert "\n" not in line and "not finite (NaN or inf) decoding in float16" in line and "dtype=torch.float32" in line
