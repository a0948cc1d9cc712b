"""vla0 demos libero: the recorded dataset's features, keys, shapes and fps (those of LeRobot's
LIBERO data), its record of seeds, training reading it with the lerobot/libero keys, failed
tries listed, resume after a kill, a finished dataset left alone, other settings and bad input
refused in one line, and the seeds' placements (reproducible, never an evaluation init state).

The slow tests run the real simulator and the real expert (``vla0.sim.libero_expert``) on one
task of libero_spatial, 2 episodes at 64 px with --fast-render."""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch/mujoco: busy-waiting OpenMP threads stall 2 cores
os.environ.setdefault("MUJOCO_GL", "egl")

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from vla0.cli import main
from vla0.errors import UserError
from vla0.sim import libero as L
from vla0.sim import libero_demos as ld
from vla0.sim import libero_env as E
from vla0.sim import libero_expert, libero_seeds
from vla0.sim.metaworld import DEMOS_META_FILE, partial_folder

SUITE = "libero_spatial"
ARGV = ["demos", "libero", "--suite", SUITE, "--tasks", "0", "--episodes", "2", "--image-size", "64", "--fast-render"]
KEYS = ["observation.images.image", "observation.images.image2", "observation.state", "action"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Two demos of libero_spatial task 0, made through the CLI."""
    out = tmp_path_factory.mktemp("demos") / "spatial"
    assert main([*ARGV, "--out", str(out)]) == 0
    return out


def _task():
    return L.resolve_tasks(SUITE, [0])[0]


def _files(folder: Path) -> dict:
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*") if p.is_file()}


@pytest.mark.parametrize("argv, message", [
    (["--suite", "libero_nope"], "unknown LIBERO suite 'libero_nope'; valid: libero_spatial"),
    (["--suite", "libero_spatial,libero_goal"], "--suite takes one LIBERO suite"),
    (["--suite", SUITE, "--tasks", "10"], "task index 10 out of range for libero_spatial (0-9)"),
    (["--suite", SUITE, "--episodes", "0"], "--episodes must be >= 1, got 0"),
    (["--suite", SUITE, "--image-size", "0"], "--image-size must be in 16..256"),
    (["--suite", SUITE, "--num-envs", "0"], "--num-envs must be >= 1, got 0"),
    (["--suite", SUITE, "--max-steps", "0"], "--max-steps must be in 1..990, got 0"),
    (["--suite", "libero_10", "--tasks", "9"], "the scripted LIBERO expert has no primitive for the goal of libero_10[9]"),
    (["--suite", SUITE, "--noise", "1.5"], "--noise must be in 0..1"),
    (["--suite", SUITE, "--noise", "-0.1"], "--noise must be in 0..1"),
    (["--suite", SUITE, "--noise", "nan"], "--noise must be in 0..1"),
])  # fmt: skip
def test_bad_input_is_one_line(argv, message, tmp_path, capsys):
    flags = {"--episodes": "1", "--out": str(tmp_path / "d"), **dict(zip(argv[::2], argv[1::2]))}
    assert main(["demos", "libero", *[x for kv in flags.items() for x in kv]]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "d").exists() and not partial_folder(tmp_path / "d").exists()


def test_bad_input_to_the_library_is_a_user_error(tmp_path):
    for kwargs, message in [({"episodes": 0}, "--episodes must be >= 1"), ({"image_size": 300}, "--image-size must be"),
                            ({"suite": "pro"}, "--suite takes one LIBERO suite"), ({"tasks": ["nope"]}, "unknown LIBERO task"),
                            ({"max_tries": 0}, "--max-tries must be >= 1"), ({"seed_start": -1}, "--seed-start must be")]:
        call = {"suite": SUITE, "tasks": [0], "episodes": 1, **kwargs}
        with pytest.raises(UserError, match=message):
            ld.generate_demos(call.pop("suite"), call.pop("tasks"), call.pop("episodes"), tmp_path / "e", **call)
    assert not any(tmp_path.iterdir())


def test_a_placement_within_1_mm_of_an_init_state_is_that_init_state():
    rng = np.random.default_rng(0)
    states, columns = rng.uniform(-1, 1, (50, 30)), [3, 4, 5, 20]
    state = states[7].copy()
    state[columns] += 0.0009
    state[[0, 10]] += 5.0  # time, the robot's joints: not compared
    assert ld.matching_init_state(state, states, columns) == 7
    state[20] += 0.0002  # 1.1 mm off in one coordinate
    assert ld.matching_init_state(state, states, columns) is None
    assert ld.matching_init_state(state, states, []) is None


@pytest.mark.slow
def test_a_seed_gives_the_same_placement_in_the_same_and_a_new_env():
    task = _task()
    states = E.init_states(task)
    a, b = E.make_env(task, hard_reset=False), E.make_env(task)  # the recorder's resets, and the protocol's
    try:
        ld.place(a, 0)
        first = a.get_sim_state()
        for _ in range(5):  # an episode moved things: the next reset must not remember it
            a.step([0.5, 0.5, -0.5, 0, 0, 0.3, 1.0])
        columns = ld.object_columns(a.sim.model)
        assert len(columns) >= 15  # 5 objects' x, y, z, and the cabinet's and stove's joints
        ld.place(a, 1)
        other = a.get_sim_state()
        ld.place(a, 0)
        again = a.get_sim_state()
        ld.place(b, 0)
        fresh = b.get_sim_state()
        assert np.array_equal(first, again) and np.array_equal(first, fresh)
        assert np.abs(first[columns] - other[columns]).max() > 0.005  # another seed, another placement
        assert ld.matching_init_state(first, states, columns) is None  # the demo seeds are not eval states
        b.set_init_state(states[4])
        assert ld.matching_init_state(b.get_sim_state(), states, columns) == 4  # the columns are the objects
    finally:
        a.close()
        b.close()


@pytest.mark.slow
def test_noise_pushes_the_executed_translation_and_records_the_experts_action(monkeypatch):
    """DART: the env steps the expert's action plus a push on x, y, z; the dataset keeps the
    expert's action at the state the push led to; a seed's pushes are the same every time."""
    task = _task()
    env, executed = E.make_env(task, hard_reset=False), []
    step = env.step
    monkeypatch.setattr(env, "step", lambda a: executed.append(np.array(a, dtype=np.float64)) or step(a))
    settings = {"max_steps": 300, "image_size": 16, "fast_render": True}  # frames only of a success
    try:
        runs = []
        for noise in (0.0, 0.3, 0.3):
            executed.clear()
            _, _, frames, _ = ld.play_seed(env, task, 0, np.zeros((0, 1)), {**settings, "noise": noise})
            runs.append((np.stack([f[2] for f in frames]), np.stack([f[3] for f in frames]),
                         np.stack(executed[-len(frames):])))  # fmt: skip
    finally:
        env.close()
    (s0, a0, x0), (s1, a1, x1), (s2, a2, x2) = runs
    assert np.allclose(a0, x0)  # no noise: the recorded action is the executed one
    assert np.allclose(a1[:, 3:], x1[:, 3:]) and not np.allclose(a1[:, :3], x1[:, :3])  # rotation, gripper: the expert's
    assert np.abs(s1[-1, :3] - s0[-1, :3]).max() > 1e-3  # the pushes moved the arm off the unpushed path
    assert np.array_equal(s1, s2) and np.array_equal(a1, a2)  # reproducible per seed


@pytest.mark.slow
def test_the_dataset_has_lerobot_libero_features_and_a_record_of_its_seeds(demos):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = json.loads((demos / "meta" / "info.json").read_text())
    assert info["fps"] == ld.DATASET_FPS == 10 and info["robot_type"] == "panda" and info["codebase_version"] == "v3.0"
    features = info["features"]
    assert [k for k in features if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")] == KEYS
    for camera in KEYS[:2]:
        assert features[camera]["dtype"] == "image" and features[camera]["shape"] == [64, 64, 3]
    assert features["observation.state"]["shape"] == [8] and features["action"]["shape"] == [7]

    record = json.loads((demos / DEMOS_META_FILE).read_text())
    task = _task()
    entry = record["tasks"][task.name]
    assert record["complete"] and record["suite"] == SUITE and record["fps"] == 10 and record["control_hz"] == 20
    assert record["settings"]["max_steps"] == E.step_limit(SUITE) == 220 and record["settings"]["fast_render"]
    assert {k: entry[k] for k in ("suite", "task_index", "bddl", "instruction")} == {
        "suite": SUITE, "task_index": 0, "bddl": Path(task.bddl_file).name, "instruction": task.instruction}  # fmt: skip
    tried = sorted(entry["seeds"] + entry["rejected_seeds"] + [s for s, _ in entry["eval_state_seeds"]])
    assert len(entry["seeds"]) == 2 and tried == list(range(len(tried))) and entry["seeds"][-1] == tried[-1]
    assert entry["episode_index"] == [0, 1] and all(1 <= n <= 220 for n in entry["steps"])

    ds = LeRobotDataset(ld.REPO_ID, root=demos)
    assert ds.num_episodes == 2 and len(ds) == sum(entry["steps"])
    frame = ds[0]
    assert frame["task"] == task.instruction
    assert frame["observation.images.image"].shape == (3, 64, 64) and frame["observation.state"].shape == (8,)
    actions = np.asarray(ds.hf_dataset.with_format("numpy")["action"])
    assert actions.shape == (len(ds), 7) and set(np.unique(actions[:, -1])) <= {-1.0, 1.0}
    assert np.abs(actions).max() <= 1.0

    # the first frame is the seed's placement after the settle steps, upright, resized as the policy resizes
    env = E.make_env(task)
    try:
        ld.place(env, entry["seeds"][0], fast=True)
        for _ in range(L.SETTLE_STEPS):
            raw, _, _, _ = env.step(L.NOOP)
    finally:
        env.close()
    obs = L.observation(raw, task.instruction)
    stored = (ds[0]["observation.images.image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    assert np.array_equal(stored, ld.resize(obs["images"]["image"], 64))
    assert np.allclose(ds[0]["observation.state"].numpy(), obs["state"], atol=1e-6)


@pytest.mark.slow
def test_training_reads_it_with_the_lerobot_libero_keys(demos):
    from vla0.train.config import libero_run, policy_from_dataset
    from vla0.train.dataset import KEY_PRESETS, DataConfig, open_dataset, open_frames, to_sample

    cfg = libero_run()  # --preset libero: --data.keys lerobot/libero
    cfg.data.dataset = str(demos)
    assert cfg.data.keys == "lerobot/libero"
    pc = policy_from_dataset(cfg)
    assert pc.images.cameras == KEY_PRESETS["lerobot/libero"]["cameras"] and pc.images.camera_shape == [64, 64]
    assert len(pc.action.low) == 7
    data = DataConfig(dataset=str(demos), keys="lerobot/libero")
    _, info = open_dataset(data, cameras=None, horizon=4, with_state=True)
    assert info.state_key == "observation.state" and len(info.state_low) == 8
    sample = to_sample(open_frames(info, horizon=4)[0], info)
    assert sample["actions"].shape == (4, 7) and sample["state"].shape == (8,)
    assert list(sample["images"]) == KEY_PRESETS["lerobot/libero"]["cameras"]
    assert sample["images"]["observation.images.image"].shape == (3, 64, 64)  # uint8 CHW, as training reads it


@pytest.mark.slow
def test_a_finished_dataset_is_left_alone_and_other_settings_are_refused(demos, capsys):
    before = _files(demos)
    capsys.readouterr()
    assert main([*ARGV, "--out", str(demos)]) == 0
    assert "already complete" in capsys.readouterr().out and _files(demos) == before
    assert main([*ARGV[:-2], "48", "--fast-render", "--out", str(demos)]) == 2
    err = capsys.readouterr().err
    assert "holds demos recorded with other settings: image_size was 64, now 48" in err
    assert len(err.strip().splitlines()) == 1 and _files(demos) == before


class NoOpExpert:
    def __init__(self, env):
        pass

    def reset(self):
        pass

    def act(self, raw):
        return np.array(L.NOOP)


@pytest.mark.slow
def test_failed_tries_and_evaluation_states_are_listed(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(libero_expert, "LiberoExpert", NoOpExpert)
    calls = []
    real = ld.matching_init_state

    def seed_0_is_eval_state_7(state, states, columns, tolerance=ld.MATCH_TOLERANCE):
        calls.append(real(state, states, columns, tolerance))
        return 7 if len(calls) == 1 else calls[-1]

    monkeypatch.setattr(libero_seeds, "matching_init_state", seed_0_is_eval_state_7)  # where play_seed reads it
    out = tmp_path / "d"
    with pytest.raises(UserError, match="the expert solved only 0 of 3 seeds of libero_spatial.0. "):
        ld.generate_demos(SUITE, [0], 1, out, image_size=32, max_steps=3, max_tries=3, fast_render=True,
                          progress=False)  # fmt: skip
    assert calls == [None, None, None]  # the real check finds none of seeds 0-2 an evaluation state
    assert "seed 0 of libero_spatial[0] places the objects as its evaluation init state 7: not played" in (
        capsys.readouterr().err)  # fmt: skip
    assert not out.exists()
    record = json.loads((partial_folder(out) / "dataset" / DEMOS_META_FILE).read_text())
    entry = record["tasks"][_task().name]
    assert record["complete"] is False and entry["seeds"] == [] and entry["rejected_seeds"] == [1, 2]
    assert entry["eval_state_seeds"] == [[0, 7]]


KILLED = textwrap.dedent("""
    import os, signal, sys
    from vla0.sim import libero_demos as ld, libero_expert
    from vla0.cli import main

    ld.CHECKPOINT_EVERY = 1
    saved, Real = [], libero_expert.LiberoExpert
    real_checkpoint = ld.save_checkpoint

    def checkpoint(staging, where, record):
        real_checkpoint(staging, where, record)
        saved.append(sum(len(e["seeds"]) for e in record["tasks"].values()))

    class KilledAfterTheFirstSave(Real):
        def act(self, raw):
            if saved and saved[-1] >= 1:
                os.kill(os.getpid(), signal.SIGKILL)  # no finally, no finalize: a real kill
            return super().act(raw)

    ld.save_checkpoint, libero_expert.LiberoExpert = checkpoint, KilledAfterTheFirstSave
    sys.exit(main(sys.argv[1:]))
""")


@pytest.mark.slow
def test_a_killed_recording_resumes_from_its_last_checkpoint(tmp_path, monkeypatch, capsys):
    out = tmp_path / "d"
    argv = [*ARGV, "--out", str(out)]
    done = subprocess.run([sys.executable, "-c", KILLED, *argv], capture_output=True, text=True, timeout=900)
    assert done.returncode == -9, done.stderr[-2000:]
    assert not out.exists()
    manifest = json.loads((partial_folder(out) / ld.CHECKPOINTS / "manifest.json").read_text())
    kept = manifest["record"]["tasks"][_task().name]["seeds"]
    assert len(kept) == 1
    played = []
    Real = libero_expert.LiberoExpert

    class Counting(Real):
        def __init__(self, env):
            played.append(1)  # one expert per episode played
            super().__init__(env)

    monkeypatch.setattr(libero_expert, "LiberoExpert", Counting)
    capsys.readouterr()
    assert main(argv) == 0
    assert f"resuming {partial_folder(out)}: 1 episodes kept" in capsys.readouterr().out
    record = json.loads((out / DEMOS_META_FILE).read_text())
    entry = record["tasks"][_task().name]
    assert record["complete"] and entry["seeds"][0] == kept[0] and len(entry["seeds"]) == 2
    assert len(played) == len(entry["rejected_seeds"]) + 1 - sum(s < kept[0] for s in entry["rejected_seeds"])
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(ld.REPO_ID, root=out)
    assert ds.num_episodes == 2 and len(ds) == sum(entry["steps"]) and not partial_folder(out).exists()
