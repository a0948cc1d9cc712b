"""Data and training on small LeRobot datasets made here: samples, CLI runs, checkpoints,
SIGKILL-and-resume equality (full, LoRA, accumulated), disjoint shards and the same lr schedule
across two gloo processes, one writer per run folder, a full disk, bad input."""

import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot_utils import make_dataset

from vla0.errors import UserError
from vla0.train.dataset import DataConfig, ShardedBatchSampler, frames_of, open_dataset, open_frames, to_sample

ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}


def ramp(e, t):
    return [t / 10, e, np.sin(t), 0.5 * t]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "two_cams", episodes=3, length=12, action_fn=ramp)


@pytest.fixture(scope="module")
def video_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "odd_keys_video"
    return make_dataset(root, episodes=2, length=8, cameras=("cam.left top", "observation.images.side"),
                        action_key="robot_action", state_key=None, video=True, dims=3)  # fmt: skip


def test_samples_have_future_actions_padding_and_stats(dataset):
    ds, info = open_dataset(DataConfig(dataset=str(dataset), val_episodes=1), None, horizon=4)
    assert info.cameras == ["observation.images.front", "observation.images.wrist"]
    assert info.train_episodes == [0, 1] and info.val_episodes == [2]
    np.testing.assert_allclose(info.action_low, [0, 0, np.sin(np.arange(12)).min(), 0], atol=1e-6)
    np.testing.assert_allclose(info.action_high, [1.1, 1, np.sin(np.arange(12)).max(), 5.5], atol=1e-6)  # episodes 0, 1
    frames = open_frames(info, horizon=4)
    first = to_sample(frames[0], info)
    np.testing.assert_allclose(first["actions"], [ramp(0, t) for t in range(4)], atol=1e-6)
    last = to_sample(frames[11], info)  # last frame of episode 0: the chunk repeats it
    np.testing.assert_allclose(last["actions"], [ramp(0, 11)] * 4, atol=1e-6)
    assert first["instruction"] == "task number 0" and first["state"].shape == (3,)
    assert set(first["images"]) == set(info.cameras)
    assert list(frames_of(ds, [1])) == list(range(12, 24))


def test_statistics_come_from_the_training_episodes_only(tmp_path):
    """The codec's min..max (and the state's) are those of the training episodes: not of the held-out
    episodes (the last N) nor of the short ones dropped; the split itself stays the last N."""

    def actions(e, t):  # episode 1 (short, dropped) and 3 (held out) reach far outside episodes 0 and 2
        return [t / 10 + 100 * (e in (1, 3)), -50.0 * (e == 3) - t]

    root = make_dataset(tmp_path / "d", lengths=[6, 2, 6, 6], dims=2, action_fn=actions)
    cfg = DataConfig(dataset=str(root), val_episodes=1, drop_short_episodes=True)
    ds, info = open_dataset(cfg, None, horizon=4, with_state=True)
    assert info.train_episodes == [0, 2] and info.val_episodes == [3]
    np.testing.assert_allclose(info.action_low, [0.0, -5.0], atol=1e-6)
    np.testing.assert_allclose(info.action_high, [0.5, 0.0], atol=1e-6)
    states = np.asarray(ds.hf_dataset.with_format("numpy")["observation.state"])
    train = states[np.isin(np.asarray(ds.hf_dataset.with_format("numpy")["episode_index"]), [0, 2])]
    np.testing.assert_allclose(info.state_low, train.min(axis=0), atol=1e-6)
    np.testing.assert_allclose(info.state_high, train.max(axis=0), atol=1e-6)
    assert not np.allclose(info.state_low, states.min(axis=0))  # the held-out and dropped states differ
    # a dimension constant over the training episodes is constant, whatever the held-out ones hold
    const = make_dataset(tmp_path / "c", lengths=[5, 5], dims=2, action_fn=lambda e, t: [t, 0.25 + e])
    with pytest.raises(UserError, match=r"dimension\(s\) \[1\] .* are constant \(\[0.25\]\) over the training"):
        open_dataset(DataConfig(dataset=str(const), val_episodes=1), None, horizon=2)


def test_video_dataset_with_odd_keys(video_dataset):
    _, info = open_dataset(DataConfig(dataset=str(video_dataset), action_key="robot_action"), None, horizon=2)
    assert info.cameras == ["cam.left top", "observation.images.side"] and info.state_key is None
    s = to_sample(open_frames(info, 2)[3], info)
    assert s["actions"].shape == (2, 3)
    assert tuple(s["images"]["cam.left top"].shape) == (3, 32, 32)


@pytest.mark.parametrize("video", [False, True])
def test_future_actions_are_lerobots_delta_timestamps_query(tmp_path, video):
    """open_frames gathers the H future actions itself (lerobot's query decodes the images of every
    row it reads): every frame, episode ends included, must equal lerobot's own query, tensor for tensor."""
    from vla0.train.dataset import load_lerobot

    root = make_dataset(tmp_path / "d", lengths=[5, 9, 3], dims=2, video=video)
    horizon = 4
    _, info = open_dataset(DataConfig(dataset=str(root), val_episodes=1), None, horizon=3)
    ours = open_frames(info, horizon)
    delta = {"action": [k / info.fps for k in range(horizon)]}
    theirs = load_lerobot(info.repo_id, info.root, delta_timestamps=delta, return_uint8=True)
    assert len(ours) == len(theirs) == 17
    for i in range(17):
        a, b = theirs[i], ours[i]
        assert set(a) - {"action_is_pad"} == set(b)
        for key in b:
            if isinstance(b[key], torch.Tensor):
                assert b[key].dtype == a[key].dtype and torch.equal(b[key], a[key]), (i, key)
            else:
                assert b[key] == a[key], (i, key)
    assert torch.equal(ours[13]["action"], ours[13]["action"][:1].expand(4, 2))  # the last frame of episode 1
    assert not torch.equal(ours[12]["action"][0], ours[12]["action"][1])


def test_sharded_sampler_is_disjoint_and_deterministic():
    frames = np.arange(100, 150)
    a = ShardedBatchSampler(frames, 4, rank=0, world=2, seed=3)
    b = ShardedBatchSampler(frames, 4, rank=1, world=2, seed=3)
    for pos in range(a.per_epoch):
        ia, ib = {i for _, i in a.batch(pos)}, {i for _, i in b.batch(pos)}
        assert not ia & ib and len(ia) == len(ib) == 4
    one_epoch = [i for pos in range(a.per_epoch) for s in (a, b) for _, i in s.batch(pos)]
    assert len(set(one_epoch)) == len(one_epoch) == 48  # 50 frames, tail of 2 dropped
    resumed = ShardedBatchSampler(frames, 4, rank=0, world=2, seed=3, start=5)
    assert next(iter(resumed)) == a.batch(5)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"dataset": "/nonexistent/data"}, "not found"),
        ({"dataset": "not-a-hub-id"}, "not found"),
        ({"action_key": "actions"}, "action key 'actions' not in dataset"),
    ],
)
def test_bad_dataset_arguments(dataset, kwargs, message):
    cfg = DataConfig(**{"dataset": str(dataset), **kwargs})
    with pytest.raises(UserError, match=message):
        open_dataset(cfg, None, horizon=4)


def test_unknown_camera_lists_available(dataset):
    with pytest.raises(UserError, match=r"not in dataset .* its cameras are \['observation.images.front'"):
        open_dataset(DataConfig(dataset=str(dataset)), ["observation.images.top"], horizon=4)


def test_a_short_camera_name_means_its_observation_images_key(dataset):
    _, info = open_dataset(DataConfig(dataset=str(dataset)), ["front"], horizon=4)
    assert info.cameras == ["observation.images.front"]
    with pytest.raises(UserError, match=r"camera\(s\) \['top'\] not in dataset"):
        open_dataset(DataConfig(dataset=str(dataset)), ["top"], horizon=4)


def test_nan_constant_and_short_episodes_rejected(tmp_path):
    nan = make_dataset(tmp_path / "nan", episodes=1, length=5, dims=2,
                       action_fn=lambda e, t: [t, np.nan if t == 3 else 1.0])  # fmt: skip
    with pytest.raises(UserError, match="NaN/inf in 1 frame"):
        open_dataset(DataConfig(dataset=str(nan)), None, horizon=2)
    const = make_dataset(tmp_path / "const", episodes=1, length=5, dims=2, action_fn=lambda e, t: [t, 0.25])
    with pytest.raises(UserError, match=r"dimension\(s\) \[1\] .* are constant"):
        open_dataset(DataConfig(dataset=str(const)), None, horizon=2)
    _, info = open_dataset(DataConfig(dataset=str(const), allow_constant_dims=True), None, horizon=2)
    np.testing.assert_allclose([info.action_low[1], info.action_high[1]], [-0.75, 1.25])  # 0.25 -+ 1: encodes as B/2
    short = make_dataset(tmp_path / "short", lengths=[6, 2, 6], dims=2)
    with pytest.raises(UserError, match="shorter than the horizon H=4 .*episode 1: 2 frames"):
        open_dataset(DataConfig(dataset=str(short)), None, horizon=4)
    _, info = open_dataset(DataConfig(dataset=str(short), drop_short_episodes=True), None, horizon=4)
    assert info.train_episodes == [0, 2]


def test_v2_dataset_gets_conversion_message(tmp_path):
    root = tmp_path / "old"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.0"}))
    with pytest.raises(UserError, match="format v2.0; vla0 reads v3.0.*lerobot/libero"):
        open_dataset(DataConfig(dataset=str(root)), None, horizon=4)


def _train_cmd(data, model, out, steps, extra=()):
    return [sys.executable, "-m", "vla0.cli", "train", "--preset", "debug", "--dataset", str(data), "--model",
            str(model), "--out", str(out), "--steps", str(steps), "--batch-size", "2", "--save-every", "2",
            "--train.log-every", "1", "--train.threads", "1", "--train.tensorboard", "false", *extra]  # fmt: skip


def _resume_cmd(out, steps):
    """`--resume` alone (plus a new budget): the run's own configuration does the rest."""
    return [sys.executable, "-m", "vla0.cli", "train", "--out", str(out), "--resume", "--steps", str(steps)]


def _rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def _losses(out: Path) -> dict[int, float]:
    return {r["step"]: r["loss"] for r in _rows(out) if "loss" in r}


def _logged_steps(out: Path) -> list[int]:
    return [r["step"] for r in _rows(out) if "loss" in r]


def _run_ok(cmd) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def _start_until(cmd, line_has: str) -> subprocess.Popen:
    """Start a run and read its stdout line by line until a line contains ``line_has``."""
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    for line in proc.stdout:
        if line_has in line:
            return proc
    proc.wait()
    raise AssertionError(f"the run ended (exit {proc.returncode}) before printing {line_has!r}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # ~15 s; test_lora_with_gradient_checkpointing... is the fast end-to-end run
def test_cli_trains_checkpoints_and_policy_acts(dataset, tiny_model_dir, tmp_path):
    out = tmp_path / "run"
    r = subprocess.run(_train_cmd(dataset, tiny_model_dir, out, 4, ["--data.val-episodes", "1",
                       "--train.val-samples", "2"]), env=ENV, capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    saved = json.loads((out / "run_config.json").read_text())
    assert saved["train"]["steps"] == 4 and saved["policy"]["images"]["cameras"] == [
        "observation.images.front", "observation.images.wrist"]  # fmt: skip
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in rows if "loss" in x] == [1, 2, 3, 4]
    assert any("val/l1" in x and "val/repair_rate" in x for x in rows)
    last = (out / "checkpoints" / "last").resolve()
    assert last.name == "step_000004"
    assert f"saved {out / 'checkpoints' / 'step_000002'}" in r.stdout  # one line per checkpoint
    assert saved["policy"]["images"]["camera_shape"] == [32, 32]  # the dataset's frames are 32x32
    assert json.loads((last / "vla0_config.json").read_text())["images"]["camera_shape"] == [32, 32]
    # the weights are stored once: at the root (what the policy and a resume load), not in training_state
    state = last / "training_state"
    assert not [f.name for f in state.iterdir() if f.name.startswith(("model", "pytorch_model"))]
    weights = (last / "model.safetensors").stat().st_size
    state_bytes = sum(f.stat().st_size for f in state.rglob("*") if f.is_file())
    assert state_bytes < 3 * weights  # AdamW's two moments; no third copy of the weights
    from vla0.policy.local import Policy

    policy = Policy.from_pretrained(last, device="cpu")
    frames = open_frames(open_dataset(DataConfig(dataset=str(dataset)), None, 4)[1], 4)
    obs = to_sample(frames[0], open_dataset(DataConfig(dataset=str(dataset)), None, 4)[1], with_actions=False)
    obs["images"] = {k.rsplit(".", 1)[-1]: v.permute(1, 2, 0).numpy() for k, v in obs["images"].items()}
    a = policy.act(obs)
    assert a.shape == (4,) and np.isfinite(a).all()
    assert np.all(a >= policy.model.codec.low - 1e-9) and np.all(a <= policy.model.codec.high + 1e-9)
    # a second run into the same folder without --resume must not overwrite it
    again = subprocess.run(_train_cmd(dataset, tiny_model_dir, out, 4), env=ENV, capture_output=True, text=True)
    assert again.returncode == 2 and "pass --resume" in again.stderr


@pytest.mark.slow
def test_sigkill_and_resume_reproduces_the_losses(dataset, tiny_model_dir, tmp_path):
    steps = 8
    ref = tmp_path / "uninterrupted"
    _run_ok(_train_cmd(dataset, tiny_model_dir, ref, steps))

    out = tmp_path / "killed"  # a budget it cannot reach before the kill; the resume sets the real one
    proc = _start_until(_train_cmd(dataset, tiny_model_dir, out, 1000), f"saved {out / 'checkpoints' / 'step_000004'}")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    r = _run_ok(_resume_cmd(out, steps))
    assert "resumed from" in r.stdout
    a, b = _losses(ref), _losses(out)
    assert _logged_steps(out) == list(range(1, steps + 1))  # no step logged twice
    assert [a[s] for s in a] == [b[s] for s in a]  # bit-identical on the CPU


@pytest.mark.slow
@pytest.mark.parametrize("extra", [["--train.lora-rank", "4"], ["--train.grad-accum", "2"]], ids=["lora", "accum"])
def test_stop_and_resume_reproduces_the_losses(dataset, tiny_model_dir, tmp_path, extra):
    ref, out = tmp_path / "ref", tmp_path / "resumed"
    _run_ok(_train_cmd(dataset, tiny_model_dir, ref, 4, extra))
    _run_ok(_train_cmd(dataset, tiny_model_dir, out, 2, extra))
    state = out / "checkpoints" / "last" / "training_state"
    assert not (state / "model.safetensors").exists()
    if "--train.lora-rank" in extra:  # the root holds merged weights: the adapters live in training_state
        from safetensors import safe_open

        with safe_open(str(state / "adapters.safetensors"), "pt") as f:
            assert f.keys() and all("lora_" in k for k in f.keys())
    r = _run_ok(_resume_cmd(out, 4))
    assert "resumed from" in r.stdout and "at step 2" in r.stdout
    assert _logged_steps(out) == [1, 2, 3, 4]
    assert _losses(ref) == _losses(out)


@pytest.mark.slow
def test_resume_refuses_a_dataset_whose_actions_changed(tiny_model_dir, tmp_path):
    data = make_dataset(tmp_path / "data", episodes=2, length=8, dims=4)
    out = tmp_path / "run"
    _run_ok(_train_cmd(data, tiny_model_dir, out, 2))
    shutil.rmtree(data)
    make_dataset(data, episodes=2, length=8, dims=5)  # same folder, now 5-D
    r = subprocess.run(_resume_cmd(out, 4), env=ENV, capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "trained on 4-D actions" in r.stderr and "now has 5-D" in r.stderr
    assert len(json.loads((out / "checkpoints" / "last" / "vla0_config.json").read_text())["action"]["low"]) == 4


@pytest.mark.slow
def test_a_second_training_into_the_same_folder_is_refused(dataset, tiny_model_dir, tmp_path):
    out = tmp_path / "busy"
    first = _start_until(_train_cmd(dataset, tiny_model_dir, out, 1000), "saved ")
    try:
        for extra in ([], ["--resume"]):
            r = subprocess.run(_train_cmd(dataset, tiny_model_dir, out, 4, extra), env=ENV, capture_output=True,
                               text=True)  # fmt: skip
            assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
            assert "in use by vla0 train" in r.stderr and f"pid {first.pid}" in r.stderr
        assert first.poll() is None  # the first run was not disturbed
    finally:
        first.kill()
        first.wait()


@pytest.mark.slow
def test_a_full_disk_during_a_save_is_one_line_and_keeps_the_last_checkpoint(dataset, tiny_model_dir, tmp_path):
    out = tmp_path / "full"
    argv = _train_cmd(dataset, tiny_model_dir, out, 4)[3:]
    script = (  # the second checkpoint's write fails as a full disk does
        "import errno, sys, vla0.config as c\n"
        "orig, calls = c.PolicyConfig.save, []\n"
        "def save(self, folder):\n"
        "    calls.append(folder)\n"
        "    if len(calls) == 2:\n"
        "        raise OSError(errno.ENOSPC, 'No space left on device')\n"
        "    return orig(self, folder)\n"
        "c.PolicyConfig.save = save\n"
        "from vla0.cli import main\n"
        f"sys.exit(main({argv!r}))\n"
    )
    r = subprocess.run([sys.executable, "-c", script], env=ENV, capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-3000:]
    errors = re.findall(r"vla0 train: error: .*", r.stderr)
    assert len(errors) == 1 and errors[0].startswith("vla0 train: error: cannot write the checkpoint")
    line = errors[0]
    assert ".tmp-step_000004" in line and "No space left on device" in line
    assert f"the last checkpoint {(out / 'checkpoints' / 'step_000002').resolve()} is intact" in line
    assert not (out / "checkpoints" / ".tmp-step_000004").exists()
    assert (out / "checkpoints" / "last").resolve().name == "step_000002"


@pytest.mark.slow
def test_two_gloo_processes_see_disjoint_shards_and_the_same_lr(dataset, tiny_model_dir, tmp_path):
    steps, flags = 6, ["--train.grad-accum", "2", "--train.schedule", "cosine", "--train.warmup-steps", "2"]
    single = tmp_path / "single"
    _run_ok(_train_cmd(dataset, tiny_model_dir, single, steps, flags))
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
           "--master-port", str(_free_port()), "-m", "vla0.cli",
           *_train_cmd(dataset, tiny_model_dir, out, steps, [*flags, "--train.record-samples", "true"])[3:]]  # fmt: skip
    _run_ok(cmd)
    # the lr is a function of the optimizer step only: the same on 1 and 2 processes, and the schedule's
    lr = {r["step"]: r["lr"] for r in _rows(single) if "lr" in r}
    assert {r["step"]: r["lr"] for r in _rows(out) if "lr" in r} == lr
    base, warm = 1e-3, 2

    def expected(k):  # the lr after k optimizer steps (one scheduler step each, not one per micro-batch)
        if k < warm:
            return base * (k + 1) / warm
        return base * 0.5 * (1 + math.cos(math.pi * min(1.0, (k - warm) / (steps - warm))))

    assert [lr[s] for s in range(1, steps + 1)] == pytest.approx([expected(s) for s in range(1, steps + 1)])
    assert lr[steps] == pytest.approx(0.0) and lr[steps // 2] > 0.25 * base
    seen = {}
    for rank in (0, 1):
        rows = [json.loads(x) for x in (out / f"samples_rank{rank}.jsonl").read_text().splitlines()]
        seen[rank] = [tuple(row["indices"]) for row in rows]
    assert len(seen[0]) == len(seen[1]) == steps * 2  # steps x 2 accumulated micro-batches
    for s0, s1 in zip(seen[0], seen[1]):
        assert not set(s0) & set(s1)
    everything = [i for rank in (0, 1) for batch in seen[rank][:9] for i in batch]
    assert len(everything) == len(set(everything)) == 9 * 2 * 2  # epoch 0: all 36 frames, each once
    assert (out / "checkpoints" / "last" / "model.safetensors").is_file()


def test_cli_bad_input_is_one_clear_line(dataset, tiny_model_dir, tmp_path, capsys):
    from vla0.cli import main

    # a value that does not parse: refused by the flag parser, in-process (nothing is loaded)
    assert main(_train_cmd(dataset, tiny_model_dir, tmp_path / "y", 2, ["--train.lr", "fast"])[3:]) == 2
    err = capsys.readouterr().err
    assert "--train.lr" in err and "Traceback" not in err
    # a camera the dataset lacks: refused once the dataset is open, before the model loads
    assert main(_train_cmd(dataset, tiny_model_dir, tmp_path / "x", 2, ["--cameras", "observation.images.nope"])[3:]) == 2
    err = capsys.readouterr().err
    assert "vla0 train: error: camera(s) ['observation.images.nope'] not in dataset" in err
    assert "Traceback" not in err


def test_lora_with_gradient_checkpointing_saves_a_merged_policy(dataset, tiny_model_dir, tmp_path):
    from safetensors import safe_open

    from vla0.cli import main

    out = tmp_path / "lora"  # in-process: the runs in a process of their own are the slow tests above
    assert main(_train_cmd(dataset, tiny_model_dir, out, 2, ["--train.lora-rank", "4",
                                                             "--train.gradient-checkpointing", "true"])[3:]) == 0  # fmt: skip
    last = out / "checkpoints" / "last"
    with safe_open(str(last / "model.safetensors"), "pt") as f, \
            safe_open(str(tiny_model_dir / "model.safetensors"), "pt") as g:  # fmt: skip
        keys = list(f.keys())
        assert not any("lora" in k for k in keys) and set(keys) == set(g.keys())
        name = next(k for k in keys if k.endswith("self_attn.q_proj.weight") and "visual" not in k)
        assert not np.allclose(f.get_tensor(name).numpy(), g.get_tensor(name).numpy())  # the adapters are merged
        emb = next(k for k in keys if "embed_tokens" in k)
        assert np.array_equal(f.get_tensor(emb).numpy(), g.get_tensor(emb).numpy())  # frozen outside LoRA
    from vla0.policy.local import Policy

    assert Policy.from_pretrained(last, device="cpu").action_dim == 4


def test_resume_finds_a_checkpoint_published_just_before_a_kill(tmp_path):
    """Killed after a checkpoint was renamed into place but before ``last`` was repointed: the
    whole new checkpoint is the one to resume from; a half-written one (no trainer state) is not."""
    from vla0.train.run_folder import STATE_DIR, TRAINER_STATE, last_checkpoint

    ckpts = tmp_path / "checkpoints"
    assert last_checkpoint(tmp_path) is None
    for step in (10, 20, 100):
        (ckpts / f"step_{step:06d}" / STATE_DIR).mkdir(parents=True)
        if step != 100:  # step 100 has no trainer state: not a whole checkpoint
            (ckpts / f"step_{step:06d}" / STATE_DIR / TRAINER_STATE).write_text(json.dumps({"step": step}))
    (ckpts / ".tmp-step_000030").mkdir()
    assert last_checkpoint(tmp_path) == (ckpts / "step_000020").resolve()  # no `last` link at all
    (ckpts / "last").symlink_to("step_000010")  # the link one behind
    assert last_checkpoint(tmp_path) == (ckpts / "step_000020").resolve()


def test_loader_workers_give_the_same_batches_as_none(dataset, tiny_model_dir):
    """Workers (the default on a GPU) and pinned memory change no batch: the augmentation is a pure
    function of (seed, epoch, frame), whichever process draws it."""
    from conftest import make_policy_config

    from vla0.model.vlm import VLA0Model
    from vla0.train.dataset import FrameDataset
    from vla0.train.loop import _Collate, make_loader

    ds, info = open_dataset(DataConfig(dataset=str(dataset), val_episodes=1), None, horizon=2)
    cfg = make_policy_config(tiny_model_dir, cameras=("observation.images.front", "observation.images.wrist"),
                             horizon=2, dims=4)  # fmt: skip
    cfg.images.jitter = True  # random augmentation: what a worker's own RNG would change
    model = VLA0Model.from_pretrained(str(tiny_model_dir), cfg)
    frames = np.arange(len(ds))
    runs = []
    for workers in (0, 2):
        train_ds = FrameDataset(open_frames(info, 2), info, model.encoder, train=True, seed=5)
        loader = make_loader(train_ds, ShardedBatchSampler(frames, 3, 0, 1, seed=5), _Collate(model.encoder), workers,
                             torch.device("cpu"))  # fmt: skip
        assert loader.num_workers == workers
        batches = iter(loader)
        runs.append([next(batches) for _ in range(4)])
    for (a, ia), (b, ib) in zip(*runs):
        assert ia == ib and a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert make_loader(train_ds, ShardedBatchSampler(frames, 3, 0, 1, seed=5), None, None, torch.device("cpu")).num_workers == 0
