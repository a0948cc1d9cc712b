"""What an evaluation folder holds and reports: ``vla0 eval merge`` for LIBERO and Meta-World
(equal settings, each episode once, a new output folder left untouched when refused), a rerun
that asks for fewer episodes than its folder holds, and the model's device and dtype in the
folder's identity. LIBERO runs on the fake env of ``test_libero``; Meta-World's merge runs
the real simulator (zero policy, 3 steps, 32 px)."""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch/mujoco: busy-waiting OpenMP threads stall 2 cores
os.environ.setdefault("MUJOCO_GL", "egl")

import json

import pytest
import torch
from conftest import make_policy_config
from test_libero import CountingPolicy, FakeEnv, lines

from vla0.cli import main
from vla0.errors import UserError
from vla0.sim import libero as L
from vla0.sim.identity import model_placement, policy_identity

KW = {"suites": "libero_spatial", "tasks": "0,1", "episodes": 2, "max_steps": 3, "env_factory": FakeEnv,
      "progress": False}  # fmt: skip


def snapshot(folder):
    """Every file under ``folder`` with its bytes and modification time."""
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.rglob("*"))}


def test_merge_refuses_a_folder_that_holds_results_and_leaves_it_untouched(tmp_path):
    for i in range(2):
        L.run(CountingPolicy(), out_dir=tmp_path / f"s{i}", shard=(i, 2), video=True, **KW)
    L.run(CountingPolicy(), out_dir=tmp_path / "other", **{**KW, "suites": "libero_goal"})
    before = snapshot(tmp_path / "other")
    with pytest.raises(UserError, match=r"other already holds results \(run.json, episodes.jsonl, results.json, "
                                        r"results.md\); merge writes only into a new folder"):  # fmt: skip
        L.merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "other")
    assert snapshot(tmp_path / "other") == before  # not a byte, not a timestamp
    with pytest.raises(UserError, match="s0 already holds results"):  # an input as the output
        L.merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "s0")
    L.merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "m")
    videos = [json.loads(x)["extra"]["video"] for x in lines(tmp_path / "m")]
    assert len(videos) == 4 and all((tmp_path / "m" / v).is_file() for v in videos)  # the shards' videos, relative to m
    with pytest.raises(UserError, match="m already holds results"):  # the same merge again
        L.merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "m")
    (tmp_path / "empty").mkdir()
    assert L.merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "empty")["episodes"] == 4  # new, if empty


def test_merge_takes_each_episode_from_one_folder(tmp_path):
    for i in range(2):
        L.run(CountingPolicy(), out_dir=tmp_path / f"s{i}", shard=(i, 2), **KW)
    L.run(CountingPolicy(), out_dir=tmp_path / "whole", **KW)
    task = L.suite_tasks("libero_spatial")[0].name
    with pytest.raises(UserError, match=f"s0 and .*s0 both hold libero_spatial {task} episode 0: each episode must "
                                        "come from one folder"):  # fmt: skip
        L.merge([tmp_path / "s0", tmp_path / "s0"], tmp_path / "m")
    with pytest.raises(UserError, match="s1 and .*whole both hold"):
        L.merge([tmp_path / "s1", tmp_path / "whole"], tmp_path / "m")
    assert not (tmp_path / "m").exists()


def test_a_rerun_with_fewer_episodes_reports_what_it_asked(tmp_path, capsys):
    """Asked for 1 episode in a folder that holds 2 per task: the summary, results.json and
    results.md count the 1 asked; the log keeps both, and a line says so."""
    assert L.run(CountingPolicy(), out_dir=tmp_path, **KW)["episodes"] == 4
    again = CountingPolicy()
    summary = L.run(again, out_dir=tmp_path, **{**KW, "episodes": 1})
    assert again.resets == 0  # nothing played: both asked episodes were done
    assert summary["episodes"] == 2 and summary["suites"]["libero_spatial"]["episodes"] == 2
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["summary"] == summary and sorted(e["episode"] for e in saved["episodes"]) == [0, 0]
    assert "Episodes: Spatial 2 " in (tmp_path / "results.md").read_text()
    assert len(lines(tmp_path)) == 4
    assert "also holds 2 episodes this run did not ask for: results.json counts the 2 asked" in capsys.readouterr().out
    assert L.run(CountingPolicy(), out_dir=tmp_path, **{**KW, "tasks": "1"})["episodes"] == 2  # fewer tasks, too


def test_the_models_device_and_dtype_are_part_of_the_folder_identity(tiny_model_dir, tmp_path):
    """bf16 on a GPU and fp32 on a CPU decode different actions: their episodes never share a
    folder. Moving the weights to bf16, or to another device (``meta`` stands in for a GPU
    here: refused before any decode), is refused naming the field."""
    from vla0.model.vlm import VLA0Model
    from vla0.policy.local import Policy

    policy = Policy(VLA0Model.from_pretrained(str(tiny_model_dir), make_policy_config(tiny_model_dir)))
    kw = {**KW, "suites": "libero_10", "tasks": "5", "episodes": 1, "max_steps": 1}
    L.run(policy, out_dir=tmp_path, **kw)
    settings = json.loads((tmp_path / "run.json").read_text())
    assert (settings["device"], settings["dtype"]) == ("cpu", "float32")
    policy.model.vlm.to(torch.bfloat16)
    with pytest.raises(UserError, match="holds episodes made by another run: dtype was 'float32', now 'bfloat16'"):
        L.run(policy, out_dir=tmp_path, **kw)
    policy.model.vlm.to("meta")
    with pytest.raises(UserError, match=r"device was 'cpu', now 'meta' \(and dtype\)"):
        L.run(policy, out_dir=tmp_path, **kw)
    assert len(lines(tmp_path)) == 1
    assert model_placement(CountingPolicy()) == {} and "device" not in policy_identity(CountingPolicy())
    assert policy_identity(policy)["device"] == "meta"  # the device's type: every cuda:N of torchrun is "cuda"


@pytest.mark.slow
def test_merge_joins_metaworld_shards_with_the_same_checks(tmp_path, capsys):
    argv = ["eval", "metaworld", "--policy", "zero", "--tasks", "reach-v3", "--episodes", "2",
            "--max-steps", "3", "--image-size", "32", "--cameras", "corner"]  # fmt: skip
    assert main([*argv, "--out", str(tmp_path / "whole")]) == 0
    for i in range(2):
        assert main([*argv, "--shard", f"{i}/2", "--out", str(tmp_path / f"s{i}")]) == 0
        assert [json.loads(x)["episode"] for x in lines(tmp_path / f"s{i}")] == [i]
    assert main(["eval", "merge", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(tmp_path / "m")]) == 0
    assert "2 episodes from 2 folders merged into" in capsys.readouterr().out
    merged, whole = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("m", "whole"))
    assert merged["summary"] == whole["summary"] and merged["meta"] == whole["meta"]

    def episodes(d):
        return sorted((e["task"], e["episode"], e["seed"], e["success"], e["steps"]) for e in d["episodes"])

    assert episodes(merged) == episodes(whole)
    assert (tmp_path / "m/results.md").read_text() == (tmp_path / "whole/results.md").read_text()
    assert json.loads((tmp_path / "m/run.json").read_text()) == json.loads((tmp_path / "whole/run.json").read_text())

    capsys.readouterr()
    before = snapshot(tmp_path / "whole")
    assert main(["eval", "merge", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(tmp_path / "whole")]) == 2
    assert snapshot(tmp_path / "whole") == before
    assert main(["eval", "merge", str(tmp_path / "s0"), str(tmp_path / "whole"), "--out", str(tmp_path / "x")]) == 2
    assert main([*argv, "--max-steps", "2", "--episodes", "1", "--out", str(tmp_path / "short")]) == 0  # the last wins
    assert main(["eval", "merge", str(tmp_path / "s0"), str(tmp_path / "short"), "--out", str(tmp_path / "x")]) == 2
    L.run(CountingPolicy(), out_dir=tmp_path / "libero", **KW)
    assert main(["eval", "merge", str(tmp_path / "s0"), str(tmp_path / "libero"), "--out", str(tmp_path / "x")]) == 2
    assert main(["eval", "merge", str(tmp_path / "libero"), str(tmp_path / "s0"), "--out", str(tmp_path / "x")]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("vla0 eval")]  # not the bars
    assert len(err) == 5 and not (tmp_path / "x").exists()
    assert "whole already holds results" in err[0] and "s0 and " in err[1] and "both hold metaworld" in err[1]
    assert "other settings than" in err[2] and "max_steps was 3, now 2" in err[2]
    assert "libero is not a Meta-World output folder" in err[3] and "s0 is not a LIBERO output folder" in err[4]
