"""``vla0 eval metaworld|libero --num-envs N``: N simulator processes, one batched decode call
per step, and exactly the per-episode results of N = 1 (success, steps, decode counters; only
the timing differs). A run killed mid-way resumes and plays every episode once. ``--shard``
comes from torchrun's or SLURM's environment when it is not given."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import make_policy_config

from vla0.cli import main
from vla0.errors import UserError
from vla0.model.vlm import VLA0Model
from vla0.sim.shards import resolve_shard

TIMING = ("seconds",)  # the only fields of an episode record that may differ between N = 1 and N > 1


def records(out) -> dict:
    """(task, episode) -> the episode record without its timing fields."""
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    for r in rows:
        for k in TIMING:
            r["extra"].pop(k)
    return {(r["task"], r["episode"]): r for r in rows}


@pytest.fixture(scope="module")
def metaworld_checkpoint(tiny_model_dir, tmp_path_factory):
    """A tiny 4-D Meta-World policy overfit to a smooth trajectory: its chunks overlap from step to
    step, so that speculative decoding accepts drafts (as a trained policy's would)."""
    torch.manual_seed(0)
    config = make_policy_config(tiny_model_dir, cameras=("corner", "gripperPOV"), horizon=4, dims=4, bins=100)
    model = VLA0Model.from_pretrained(str(tiny_model_dir), config)
    rng = np.random.default_rng(0)
    t = np.arange(12)
    trajectory = np.stack([np.sin(t / 3), np.cos(t / 4), np.linspace(-0.8, 0.8, t.size), np.ones(t.size)], 1)
    samples = []
    for i in range(8):
        images = {c: rng.integers(0, 256, (56, 56, 3), dtype=np.uint8) for c in config.images.cameras}
        samples.append({"images": images, "instruction": "reach the goal", "actions": trajectory[i : i + 4]})
    batch = model.collate([model.encode(s) for s in samples])
    opt = torch.optim.AdamW(model.vlm.parameters(), lr=3e-3, weight_decay=0.0)
    model.vlm.train()
    for _ in range(60):
        model.loss(dict(batch)).backward()
        opt.step()
        opt.zero_grad()
    folder = tmp_path_factory.mktemp("mw") / "ckpt"
    model.save_pretrained(folder)
    return folder


def eval_metaworld(policy, out, num_envs, *flags, episodes=4, max_steps=8):
    argv = ["eval", "metaworld", "--policy", str(policy), "--tasks", "reach-v3", "--episodes", str(episodes),
            "--max-steps", str(max_steps), "--image-size", "56", "--out", str(out), "--num-envs", str(num_envs),
            *flags]  # fmt: skip
    assert main(argv) == 0


@pytest.mark.slow
def test_metaworld_four_envs_give_the_episodes_of_one(metaworld_checkpoint, tmp_path, capsys):
    """Speculative decoding over 4 envs batched: each env drafts from its own previous chunk. With
    --policy-per-env a copy of the model decodes in each of 2 simulator processes: the same again."""
    for n in (1, 4):
        eval_metaworld(metaworld_checkpoint, tmp_path / f"n{n}", n, "--decode", "speculative")
    eval_metaworld(metaworld_checkpoint, tmp_path / "per-env", 2, "--decode", "speculative", "--policy-per-env")
    one, four = records(tmp_path / "n1"), records(tmp_path / "n4")
    assert one == four == records(tmp_path / "per-env") and len(one) == 4
    for r in one.values():
        e = r["extra"]
        assert e["calls"] == e["model_calls"] == r["steps"] == 8  # a call per step, no success
        assert e["accepted_draft_tokens"] > 0 and e["forward_passes"] < e["generated_tokens"]
    assert len({r["extra"]["min_target_distance"] for r in one.values()}) == 4  # four different episodes
    assert "shard 0/1 (from default)" in capsys.readouterr().out


@pytest.mark.slow
def test_a_served_policy_gets_one_connection_per_env(metaworld_checkpoint, tmp_path):
    from vla0.policy.local import Policy
    from vla0.serve.server import PolicyServer, ServerThread

    server = PolicyServer(Policy.from_pretrained(metaworld_checkpoint, device="cpu", decode="speculative"))
    with ServerThread(server) as thread:
        for n in (1, 2):
            eval_metaworld(thread.url, tmp_path / f"n{n}", n, episodes=2, max_steps=4)
    one = records(tmp_path / "n1")
    assert one == records(tmp_path / "n2") and all(r["extra"]["calls"] == 4 for r in one.values())
    assert server.policy.accepted_draft_tokens > 0  # the server drafted each connection from its own chunks


@pytest.mark.slow
def test_metaworld_scripted_expert_runs_in_the_workers(tmp_path):
    for n in (1, 3):
        eval_metaworld("expert", tmp_path / f"n{n}", n, episodes=3, max_steps=60)
    one = records(tmp_path / "n1")
    assert one == records(tmp_path / "n3") and any(r["success"] for r in one.values())
    assert len({r["steps"] for r in one.values()}) > 1  # episodes end at different steps


@pytest.mark.slow
def test_libero_four_envs_give_the_episodes_of_one(tiny_model, tmp_path):
    """Seeded before every episode, a task's episodes are independent and spread over the workers,
    each with its own env (seeded once per task, they stay in one worker, in order: work_units).
    A LIBERO reset takes seconds, hence only two episodes."""
    tiny_model.save_pretrained(tmp_path / "ckpt")  # 7-D actions, cameras image + wrist_image
    for n, extra in ((1, []), (4, []), (2, ["--policy-per-env"])):  # the last: a model copy in each process
        assert main(["eval", "libero", "--policy", str(tmp_path / "ckpt"), "--suites", "libero_spatial", "--tasks",
                     "0", "--episodes", "2", "--max-steps", "3", "--fast-render", "--seed-every-episode",
                     "--device", "cpu", "--out", str(tmp_path / f"n{n}"), "--num-envs", str(n), *extra]) == 0  # fmt: skip
    one = records(tmp_path / "n1")
    assert one == records(tmp_path / "n4") == records(tmp_path / "n2") and len(one) == 2
    assert all(r["extra"]["calls"] == 3 and r["extra"]["generated_tokens"] > 0 for r in one.values())


def test_work_units_keep_a_shared_env_in_order_and_spread_independent_episodes():
    from vla0.sim.runner import WorkItem
    from vla0.sim.vectorised import work_units

    items = [WorkItem("s", t, e, 0, 1, t) for t in ("a", "b") for e in range(3)] + [WorkItem("s", "a", 9, 0, 1, "a")]
    units = [[(i.task, i.episode) for i in u] for u in work_units(items, independent=False)]
    assert units == [[("a", 0), ("a", 1), ("a", 2)], [("b", 0), ("b", 1), ("b", 2)], [("a", 9)]]
    assert [len(u) for u in work_units(items, independent=True)] == [1] * 7


@pytest.mark.slow
def test_a_run_killed_mid_way_resumes_and_plays_each_episode_once(tmp_path):
    out, episodes = tmp_path / "out", 6
    cmd = [sys.executable, "-m", "vla0.cli", "eval", "metaworld", "--policy", "zero", "--tasks", "reach-v3",
           "--episodes", str(episodes), "--max-steps", "40", "--image-size", "32", "--num-envs", "2",
           "--out", str(out)]  # fmt: skip
    log = out / "episodes.jsonl"
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while not (log.exists() and log.read_text().count("\n") >= 2) and time.time() < deadline:
            assert proc.poll() is None, "the run ended before it was killed"
            time.sleep(0.1)
        proc.send_signal(signal.SIGKILL)  # the main process only: its workers see the pipe close and exit
        proc.wait()
    finally:
        proc.kill()
    done = log.read_text().count("\n")
    assert 2 <= done < episodes
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert f"{episodes} episodes, {done} already done" in rerun.stdout
    keys = [(r["task"], r["episode"]) for r in map(json.loads, log.read_text().splitlines())]
    assert sorted(keys) == [("reach-v3", e) for e in range(episodes)]  # every episode once


SHARDS = [  # (--shard, environment) -> (shard, where it came from)
    (None, {}, (0, 1), "default"),
    (None, {"RANK": "3", "WORLD_SIZE": "8"}, (3, 8), "RANK/WORLD_SIZE (torchrun)"),
    (None, {"SLURM_ARRAY_TASK_ID": "2", "SLURM_ARRAY_TASK_COUNT": "4"}, (2, 4),
     "SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT (a SLURM job array)"),
    (None, {"SLURM_ARRAY_TASK_ID": "5", "SLURM_ARRAY_TASK_COUNT": "4", "SLURM_ARRAY_TASK_MIN": "3"}, (2, 4),
     "SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT (a SLURM job array)"),  # --array=3-6
    (None, {"RANK": "1", "WORLD_SIZE": "2", "SLURM_ARRAY_TASK_ID": "1", "SLURM_ARRAY_TASK_COUNT": "2"}, (1, 2),
     "RANK/WORLD_SIZE (torchrun)"),  # both launchers agree
    ("1/4", {"RANK": "3", "WORLD_SIZE": "8"}, (1, 4), "--shard"),  # the flag wins
]  # fmt: skip

SHARD_ERRORS = [  # (--shard, environment) -> the one line the user reads
    (None, {"RANK": "1"}, "RANK is set but WORLD_SIZE is not: cannot tell this process's shard; give --shard i/n"),
    (None, {"SLURM_ARRAY_TASK_COUNT": "4"}, "SLURM_ARRAY_TASK_COUNT is set but SLURM_ARRAY_TASK_ID is not"),
    (None, {"RANK": "x", "WORLD_SIZE": "2"}, "RANK='x' and WORLD_SIZE='2' are not a shard (integers expected)"),
    (None, {"RANK": "2", "WORLD_SIZE": "2"}, "RANK/WORLD_SIZE give shard 2/2, not i/n with 0 <= i < n"),
    (None, {"RANK": "0", "WORLD_SIZE": "2", "SLURM_ARRAY_TASK_ID": "1", "SLURM_ARRAY_TASK_COUNT": "2"},
     "RANK/WORLD_SIZE (torchrun) say shard 0/2 but SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT (a SLURM job array) "
     "say 1/2; give --shard i/n"),
    ("3", {}, "--shard must look like i/n (e.g. 0/8), got '3'"),
    ("4/4", {}, "shard must be i/n with 0 <= i < n, got 4/4"),
]  # fmt: skip


@pytest.mark.parametrize("flag, env, shard, source", SHARDS)
def test_the_shard_comes_from_the_flag_or_the_launcher(flag, env, shard, source):
    assert resolve_shard(flag, env) == (shard, source)


@pytest.mark.parametrize("flag, env, message", SHARD_ERRORS)
def test_an_inconsistent_shard_is_one_line(flag, env, message):
    with pytest.raises(UserError) as e:
        resolve_shard(flag, env)
    assert message in str(e.value) and "\n" not in str(e.value)


@pytest.mark.slow
def test_the_eval_commands_read_the_shard_from_the_environment(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    eval_metaworld("zero", tmp_path, 1, max_steps=2)
    assert "shard 1/2 (from RANK/WORLD_SIZE (torchrun))" in capsys.readouterr().out
    assert sorted(records(tmp_path)) == [("reach-v3", 1), ("reach-v3", 3)]  # every 2nd episode from 1
    monkeypatch.delenv("WORLD_SIZE")
    for sim in (["metaworld", "--tasks", "reach-v3", "--episodes", "1"], ["libero"]):
        assert main(["eval", *sim, "--policy", "zero", "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err.strip()
        assert err == ("vla0 eval: error: RANK is set but WORLD_SIZE is not: cannot tell this process's "
                       "shard; give --shard i/n")  # fmt: skip
    monkeypatch.delenv("RANK")
    assert main(["eval", "libero", "--policy", "zero", "--num-envs", "0", "--out", str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err.strip() == "vla0 eval: error: --num-envs must be >= 1, got 0"


PER_ENV_MISTAKES = [
    (["--policy", "zero", "--num-envs", "2"], "--policy-per-env copies a checkpoint into each simulator process; "
                                              "--policy zero is not a checkpoint"),
    (["--policy", "ws://127.0.0.1:9", "--num-envs", "2"], "--policy ws://127.0.0.1:9 is not a checkpoint"),
    (["--policy", "zero"], "--policy-per-env copies the checkpoint into each simulator process: give it with "
                           "--num-envs 2 or more (got --num-envs 1)"),
]  # fmt: skip


@pytest.mark.parametrize("sim", [["metaworld", "--tasks", "reach-v3", "--episodes", "1"], ["libero"]],
                         ids=["metaworld", "libero"])  # fmt: skip
@pytest.mark.parametrize("flags, line", PER_ENV_MISTAKES, ids=["baseline", "served", "one env"])
def test_policy_per_env_without_a_checkpoint_or_envs_is_one_line(sim, flags, line, tmp_path, capsys):
    """Refused before anything runs, rather than a flag that silently does nothing."""
    assert main(["eval", *sim, *flags, "--policy-per-env", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vla0 eval: error: ") and err.endswith(line) and len(err.splitlines()) == 1, err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("sim", ["metaworld", "libero"])
def test_help_names_the_variables_read(sim, capsys):
    with pytest.raises(SystemExit):
        main(["eval", sim, "--help"])
    out = capsys.readouterr().out
    assert "--num-envs" in out and "RANK/WORLD_SIZE" in out and "SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT" in out
