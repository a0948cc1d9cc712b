"""The tiny model end to end: training overfits, generation is constrained, cached and
uncached greedy decoding agree, and a saved checkpoint acts the same after loading."""

import copy

import numpy as np
import pytest
import torch
from conftest import make_policy_config, overfit_model, random_sample

from vla0.policy.local import Policy

STEPS = 90


@pytest.fixture(scope="module")
def overfit(tiny_model_dir):
    return overfit_model(tiny_model_dir, make_policy_config(tiny_model_dir, horizon=2, dims=3, bins=20), STEPS, lr=3e-3)


def test_training_overfits_a_fixed_batch(overfit):
    _, _, losses = overfit
    assert losses[0] > 5.0  # random init over a 512-token vocabulary: ln 512 = 6.2
    assert losses[-1] < 0.25 * losses[0]
    assert np.mean(losses[-5:]) < np.mean(losses[:5])


def test_fast_loss_equals_transformers_loss(tiny_model):
    rng = np.random.default_rng(5)
    batch = tiny_model.collate([tiny_model.encode(random_sample(rng)) for _ in range(3)])
    with torch.no_grad():
        fast = tiny_model.loss(dict(batch))
        labels = batch["labels"]
        ref = tiny_model.vlm(**{k: v for k, v in batch.items()}, use_cache=False).loss
    assert labels.ne(-100).sum() > 0
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)


def test_generation_emits_only_allowed_tokens_and_decodes_to_h_by_d(tiny_model):
    rng = np.random.default_rng(2)
    obs = [random_sample(rng, with_actions=False) for _ in range(3)]
    obs[0]["instruction"] = "x"  # different prompt lengths: left padding
    batch = tiny_model.collate([tiny_model.encode(o) for o in obs], padding_side="left")
    rows = tiny_model.generate_ids(batch, max_new_tokens=30)
    allowed = set(tiny_model.chat.allowed_ids)
    assert all(set(r) <= allowed for r in rows)
    results, texts = tiny_model.predict(obs)
    for r, t in zip(results, texts):
        assert r.actions.shape == (4, 7) and np.isfinite(r.actions).all()
        assert set(t) <= set("0123456789 ")


def test_overfit_model_writes_its_target_actions(overfit):
    model, samples, _ = overfit
    results, texts = model.predict([{**s, "actions": None} for s in samples])
    for r, t, s in zip(results, texts, samples):
        assert t == model.codec.encode(s["actions"])
        assert not r.repairs
        np.testing.assert_allclose(r.actions, s["actions"], atol=(2 / 20) / 2 + 1e-9)


def test_greedy_with_and_without_kv_cache_identical(overfit):
    model, samples, _ = overfit
    obs = [{**s, "actions": None} for s in samples]
    batch = model.collate([model.encode(o) for o in obs], padding_side="left")
    with_cache = model.generate_ids(copy.deepcopy(batch), use_cache=True)
    without = model.generate_ids(copy.deepcopy(batch), use_cache=False)
    assert with_cache == without
    assert all(len(r) > 0 for r in with_cache)


def test_batched_generation_equals_one_by_one(overfit):
    model, samples, _ = overfit
    obs = [{**s, "actions": None} for s in samples]
    _, batched = model.predict(obs)
    single = [model.predict([o])[1][0] for o in obs]
    assert batched == single


def test_save_load_same_greedy_output_and_policy_api(overfit, tmp_path):
    model, samples, _ = overfit
    obs = {**samples[0], "actions": None}
    _, before = model.predict([obs])
    model.save_pretrained(tmp_path / "ckpt")
    policy = Policy.from_pretrained(tmp_path / "ckpt", device="cpu")
    _, after = policy.model.predict([obs])
    assert before == after
    assert policy.horizon == 2 and policy.action_dim == 3 and policy.cameras == ["image", "wrist_image"]
    chunk = policy.predict_chunk(obs)
    assert chunk.shape == (2, 3)
    policy.reset()
    a0 = policy.act(obs)
    a1 = policy.act(obs)  # second step: ensembled with the first chunk's remaining step
    assert a0.shape == (3,) and a1.shape == (3,)
    assert policy.chunks >= 3 and policy.failed_calls == 0


def test_missing_camera_and_bad_checkpoint_are_clear_errors(tiny_model, tmp_path):
    from vla0.errors import UserError

    with pytest.raises(UserError, match="camera 'wrist_image' not in the observation"):
        tiny_model.predict([{"images": {"image": np.zeros((64, 64, 3), np.uint8)}, "instruction": "x"}])
    with pytest.raises(UserError, match="does not exist"):
        Policy.from_pretrained(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="vla0_config.json is missing"):
        Policy.from_pretrained(tmp_path / "empty")


def test_checkpoint_loads_with_plain_transformers(overfit, tmp_path):
    """A vla0 checkpoint is a transformers model folder: plain from_pretrained gives the same weights and logits."""
    from transformers import AutoModelForImageTextToText, AutoProcessor

    model, samples, _ = overfit
    model.save_pretrained(tmp_path / "ckpt")
    plain, info = AutoModelForImageTextToText.from_pretrained(tmp_path / "ckpt", output_loading_info=True)
    processor = AutoProcessor.from_pretrained(tmp_path / "ckpt")
    assert not info["missing_keys"] and not info["unexpected_keys"] and not info["mismatched_keys"]
    assert type(plain).__name__ == type(model.vlm).__name__ and type(processor).__name__ == "Qwen2_5_VLProcessor"
    ours = model.vlm.state_dict()
    theirs = plain.state_dict()
    assert ours.keys() == theirs.keys()
    assert all(torch.equal(ours[k], theirs[k]) for k in ours)
    assert not torch.equal(ours["lm_head.weight"], AutoModelForImageTextToText.from_pretrained(
        model.config.model).state_dict()["lm_head.weight"])  # the trained weights were saved, not the base  # fmt: skip
    batch = model.collate([model.encode({**s, "actions": None}) for s in samples], padding_side="left")
    batch.pop("labels", None)
    plain.eval()
    with torch.no_grad():
        torch.testing.assert_close(plain(**batch).logits, model.vlm(**batch).logits, rtol=0, atol=0)
