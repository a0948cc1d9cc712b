"""The LeRobot plugin acts through vla0's one episode stream (``vla0.policy.stream``): in a batch
whose rows hold different observations, each row's actions are what a single-row vla0 ``Policy``
gives on that row's observations; without ensembling only the executed timesteps are decoded;
served rows reach the server together, so it batches them; a trained folder loads through
``Policy.from_pretrained``, in the device and dtype ``vla0 eval`` uses.

The model is ``served_checkpoint`` (tests/conftest.py), exported as a LeRobot folder: overfit to two
samples, its chunks depend on the images and the instruction, so a row that got another row's
chunk, or a stale one, shows.
"""

import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import random_sample
from lerobot_policy_vla0 import VLA0Config
from lerobot_policy_vla0.modeling_vla0 import CHECKPOINT_DIR, VLA0Policy

from vla0.policy.local import Policy

CAMERAS = ("image", "wrist_image")
ROWS = 3


@pytest.fixture(scope="module")
def folder(served_checkpoint, tmp_path_factory):
    """``served_checkpoint`` as a LeRobot policy folder (3 action dimensions, H = 2)."""
    from vla0.cli import main

    out = tmp_path_factory.mktemp("acting") / "policy"
    assert main(["export", "lerobot", str(served_checkpoint), "--out", str(out), "--device", "cpu"]) == 0
    return out


def observations() -> list[dict]:
    """The two samples the checkpoint was overfit to (other actions each), then a random one."""
    rng = np.random.default_rng(0)
    trained = [random_sample(rng, horizon=2, dims=3, with_actions=True) for _ in range(2)]
    trained[1]["instruction"] = "open the top drawer"
    other = random_sample(np.random.default_rng(7), with_actions=False)
    other["instruction"] = "press the red button"
    return [{"images": s["images"], "instruction": s["instruction"]} for s in [*trained, other]]


def varied_batch(step: int) -> dict:
    """A LeRobot batch of ``ROWS`` rows, each another observation, the rows rotated every step."""
    obs = observations()
    obs = [obs[(i + step) % len(obs)] for i in range(ROWS)]
    images = {f"observation.images.{cam}": torch.stack([torch.as_tensor(o["images"][cam]).permute(2, 0, 1) / 255.0
                                                        for o in obs]) for cam in CAMERAS}  # fmt: skip
    return {**images, "task": [o["instruction"] for o in obs]}


def row(batch: dict, i: int) -> dict:
    """Row ``i`` of a LeRobot batch as the observation a single-row vla0 Policy reads."""
    return {"images": {cam: batch[f"observation.images.{cam}"][i] for cam in CAMERAS}, "instruction": batch["task"][i]}


@pytest.mark.parametrize("mode, execute_steps", [("none", 1), ("v2", 2)])
def test_rows_with_different_observations_each_act_as_a_single_row_policy(folder, mode, execute_steps):
    config = VLA0Config.from_pretrained(folder, cli_overrides=[
        f"--ensemble_mode={mode}", f"--execute_steps={execute_steps}"])  # fmt: skip
    policy = VLA0Policy.from_pretrained(folder, config=config)
    base = Policy.from_pretrained(folder / CHECKPOINT_DIR, device="cpu")
    singles = [base.with_ensemble(mode=mode, execute_steps=execute_steps) for _ in range(ROWS)]
    policy.reset()
    sizes, predict_chunks = [], policy.local.predict_chunks  # the rows of every decode call

    def counted(observations, **kwargs):
        sizes.append(len(observations))
        return predict_chunks(observations, **kwargs)

    policy.local.predict_chunks = counted
    rows_differ = False
    for step in range(5):
        batch = varied_batch(step)
        actions = policy.select_action(batch).numpy()
        assert actions.shape == (ROWS, 3)
        for i, single in enumerate(singles):
            np.testing.assert_allclose(
                actions[i], single.act(row(batch, i)), atol=1e-4, err_msg=f"row {i}, step {step}"
            )
        rows_differ |= not np.allclose(actions[0], actions[1], atol=0.1)
    assert rows_differ  # else this test could not tell the rows apart
    # the same decoding work as the single-row policies: one-step decoding without ensembling (Policy.act_steps)
    local = policy.local
    assert local.act_steps() == singles[0].act_steps() == (1 if mode == "none" else None)
    assert local.chunks == sum(s.chunks for s in singles)
    assert local.generated_tokens == sum(s.generated_tokens for s in singles)
    assert sizes and set(sizes) == {ROWS}  # the rows that needed a chunk shared one decode call


def test_a_new_episode_or_batch_size_starts_fresh_streams(folder):
    policy = VLA0Policy.from_pretrained(folder, config=VLA0Config.from_pretrained(
        folder, cli_overrides=["--ensemble_mode=none", "--execute_steps=2"]))  # fmt: skip
    single = Policy.from_pretrained(folder / CHECKPOINT_DIR, device="cpu").with_ensemble(
        mode="none", execute_steps=2)  # fmt: skip
    batch = varied_batch(0)
    policy.select_action(batch)  # each row has one queued action left
    policy.reset()
    first = varied_batch(1)
    np.testing.assert_allclose(policy.select_action(first)[2].numpy(), single.act(row(first, 2)), atol=1e-4)
    # one row fewer: new streams, none replays a chunk queued for the old batch
    single.reset()
    two = {k: v[1:] for k, v in varied_batch(2).items()}
    np.testing.assert_allclose(policy.select_action(two)[1].numpy(), single.act(row(two, 1)), atol=1e-4)


def test_an_episode_stream_uses_each_chunk_once():
    """A stream given no new chunk refuses to act rather than replay its last one."""
    from vla0.policy.stream import EpisodeStream
    from vla0.recipe.ensemble import EnsembleConfig

    stream = EpisodeStream(EnsembleConfig(mode="none", execute_steps=1))
    stream.give(np.arange(6.0).reshape(2, 3), "0 1 2 3 4 5")
    np.testing.assert_array_equal(stream.act({}), [0.0, 1.0, 2.0])
    assert stream.needs_chunk and stream.previous() == ("0 1 2 3 4 5", 1)
    with pytest.raises(RuntimeError, match="needs a chunk"):
        stream.act({})


def test_served_rows_reach_the_server_together_and_act_as_the_local_rows(folder):
    """Each row is one connection; asked one after another, the server could only decode batches of one."""
    from vla0.serve.server import PolicyServer, ServerThread

    class FirstCallWaits(Policy):
        """The first model call waits (up to 5 s) until every row's request has reached the server."""

        server: PolicyServer | None = None
        waited = False

        def predict_chunks(self, observations, **kwargs):
            deadline = time.monotonic() + 5
            while not self.waited and self.server.requests < ROWS and time.monotonic() < deadline:
                time.sleep(0.01)
            self.waited = True
            return super().predict_chunks(observations, **kwargs)

    checkpoint = Policy.from_pretrained(folder / CHECKPOINT_DIR, device="cpu")
    served = FirstCallWaits(checkpoint.model, checkpoint.ensembler.config)
    served.server = PolicyServer(served, max_batch=8)
    local = VLA0Policy.from_pretrained(folder)
    with ServerThread(served.server) as server:
        config = VLA0Config.from_pretrained(folder, cli_overrides=[f"--server_url={server.url}"])
        remote = VLA0Policy.from_pretrained(folder, config=config)
        assert remote.model is None
        for step in range(3):
            batch = varied_batch(step)
            np.testing.assert_allclose(remote.select_action(batch).numpy(), local.select_action(batch).numpy(),
                                       atol=1e-4, err_msg=f"step {step}")  # fmt: skip
        batch = varied_batch(9)
        np.testing.assert_allclose(remote.predict_action_chunk(batch).numpy(),
                                   local.predict_action_chunk(batch).numpy(), atol=1e-4)  # fmt: skip
    sizes = served.server.batcher.batch_sizes
    assert max(sizes) >= 2, dict(sizes)  # rows of one select_action call shared a model call
    assert sum(size * n for size, n in sizes.items()) == 3 * ROWS + ROWS


def test_a_trained_folder_loads_as_vla0_eval_loads_it(folder, monkeypatch):
    """Through ``Policy.from_pretrained`` with the config's device and its dtype choice (bf16 on CUDA),
    so that lerobot-eval and vla0 eval score one checkpoint alike; lerobot-train (which passes its
    dataset) fine-tunes float32 weights."""
    calls = []
    load = Policy.from_pretrained.__func__

    def spy(cls, folder, *args, **kwargs):
        calls.append((Path(folder), kwargs.get("device"), kwargs.get("dtype")))
        return load(cls, folder, *args, **kwargs)

    monkeypatch.setattr(Policy, "from_pretrained", classmethod(spy))
    acting = VLA0Policy.from_pretrained(folder)
    assert calls == [(folder / CHECKPOINT_DIR, "cpu", None)]
    assert acting.local.model is acting.model and acting.vlm is acting.model.vlm
    vla0s = Policy.from_pretrained(folder / CHECKPOINT_DIR, device="cpu")
    assert acting.vlm.dtype == vla0s.model.vlm.dtype
    calls.clear()
    training = VLA0Policy.from_pretrained(folder, dataset_stats={}, dataset_meta=object())
    assert calls == [(folder / CHECKPOINT_DIR, "cpu", torch.float32)]
    assert training.vlm.dtype == torch.float32
    # the optimiser LeRobot builds sees the VLM's weights
    assert {id(p) for p in training.get_optim_params()} == {id(p) for p in training.vlm.parameters()}
