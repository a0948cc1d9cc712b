"""vla0 ablate: variants as flags, the interval arithmetic, resume after a kill, the LIBERO driver."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vla0.cli import main
from vla0.cli.train import _flatten as flatten
from vla0.errors import UserError
from vla0.experiments.ablate import (
    GOAL_BLIND,
    VARIANTS,
    MetaWorldAblation,
    metaworld_train_args,
    parse_variants,
)
from vla0.experiments.ablate_report import report
from vla0.experiments.ablate_stats import interval

ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}


def _resolved(args, capsys):
    assert main([*args, "--print-config"]) == 0
    return flatten(json.loads(capsys.readouterr().out))


def test_each_trained_variant_differs_from_full_in_exactly_one_setting(tmp_path, capsys):
    cfg = MetaWorldAblation()
    base = _resolved(metaworld_train_args(cfg, tmp_path / "demos", "m", tmp_path / "run", 0, VARIANTS["full"]), capsys)
    expected = {"no-masking": {"policy.masking.enabled": False}, "bins-250": {"policy.action.bins": 250},
                "bins-4000": {"policy.action.bins": 4000}, "untiled": {"policy.images.tile": False}}  # fmt: skip
    for name, change in expected.items():
        got = _resolved(metaworld_train_args(cfg, tmp_path / "demos", "m", tmp_path / "run", 0, VARIANTS[name]), capsys)
        assert {k: v for k, v in got.items() if base[k] != v} == change, name
    # the seed is the only thing that differs between two seeds of one variant
    seed1 = _resolved(metaworld_train_args(cfg, tmp_path / "demos", "m", tmp_path / "run", 1, VARIANTS["full"]), capsys)
    assert {k for k in seed1 if seed1[k] != base[k]} == {"train.seed"}
    # no-ensemble trains nothing of its own: it evaluates full's model with ensembling off
    assert VARIANTS["no-ensemble"].train == () and VARIANTS["no-ensemble"].training == "full"
    assert VARIANTS["no-ensemble"].eval == ("--ensemble", "none")
    assert base["policy.ensemble.mode"] == "v1" and base["policy.action.bins"] == 1000


@pytest.mark.parametrize("text, message", [
    ("full,nope", "unknown variant nope"),
    ("", "--variants is empty"),
    ("full,full", "names a variant twice"),
])  # fmt: skip
def test_bad_variant_lists_are_one_line(text, message):
    with pytest.raises(UserError, match=message):
        parse_variants(text)


def test_interval_on_fixed_inputs():
    # one seed, two episodes, one success: the bootstrap distribution is {0, 0.5, 1} w.p. 1/4, 1/2, 1/4
    mean, lo, hi = interval([[1, 2]])
    assert (mean, lo, hi) == (0.5, 0.0, 1.0)
    # every episode of every seed succeeded: nothing to resample
    assert interval([[20, 20], [20, 20], [20, 20]]) == (1.0, 1.0, 1.0)
    # seeds that disagree completely (all or nothing): the interval spans almost everything
    mean, lo, hi = interval([[[20, 20]], [[0, 20]]])
    assert mean == 0.5 and lo == 0.0 and hi == 1.0
    # seeds that agree, many episodes: narrow, around the mean (binomial sd of the mean of 3000 draws ~ 0.009)
    mean, lo, hi = interval([[500, 1000], [500, 1000], [500, 1000]])
    assert mean == 0.5 and 0.47 < lo < 0.5 < hi < 0.53
    # the same input gives the same interval; the mean is over seeds then tasks
    counts = [[[13, 20], [20, 20]], [[15, 20], [20, 20]], [[13, 20], [20, 20]]]
    assert interval(counts) == interval(counts)
    mean, lo, hi = interval(counts)
    assert mean == pytest.approx(np.mean([13 / 20, 1, 15 / 20, 1, 13 / 20, 1])) and lo < mean < hi <= 1.0
    # more seed disagreement, wider interval
    spread = [[[5, 20], [20, 20]], [[20, 20], [20, 20]], [[13, 20], [20, 20]]]
    def width(c):
        _, lo, hi = interval(c)
        return hi - lo

    assert width(spread) > width(counts)
    for bad in ([[3, 2]], [[1, 0]], [[-1, 2]], [1, 2, 3]):
        with pytest.raises(ValueError):
            interval(bad)


def _table(full, no_masking, blind):
    keys = [("metaworld", "a-v3"), ("metaworld", "b-v3")]
    return {"full": {"keys": keys, "counts": np.array(full)}, "no-masking": {"keys": keys, "counts": np.array(no_masking)},
            "goal-blind": {"keys": keys, "counts": np.array(blind)}}  # fmt: skip


@pytest.mark.parametrize("full, blind, verdict", [
    # full 75%, blind 35%, 100% out of reach: room to rank the variants
    ([[[14, 20], [16, 20]]] * 3, [[[7, 20], [7, 20]]],
     "Headroom: full (75.0%) is clearly above goal-blind (35.0%, intervals apart), below 100%: "
     "an ablation can show a difference here."),
    # full solves everything: nothing can be shown above it
    ([[[20, 20], [20, 20]]] * 3, [[[7, 20], [7, 20]]],
     "Headroom: full (100.0%) is clearly above goal-blind (35.0%, intervals apart), NOT below 100% (its interval "
     "reaches 100%): this benchmark cannot rank the variants well."),
    # full no better than replaying a demo blind
    ([[[8, 20], [7, 20]]] * 3, [[[7, 20], [7, 20]]],
     "Headroom: full (37.5%) is NOT clearly above goal-blind (35.0%, intervals overlap), below 100%: "
     "this benchmark cannot rank the variants well."),
])  # fmt: skip
def test_report_puts_the_goal_blind_baseline_beside_the_variants(full, blind, verdict):
    variants = [VARIANTS["full"], VARIANTS["no-masking"]]
    text, record = report(variants, [0, 1, 2], _table(full, [[[10, 20], [10, 20]]] * 3, blind), "t", "cmd",
                          baselines=(GOAL_BLIND,))  # fmt: skip
    rows = [line for line in text.splitlines() if line.startswith("| ")]
    assert [r.split(" | ")[0] for r in rows[1:]] == ["| full", "| no-masking", "| *goal-blind* (baseline)"]
    assert rows[-1].split(" | ")[2:4] == ["35.0", "35.0"]  # per task, one evaluation (no seeds)
    assert text.strip().splitlines()[-1] == verdict and record["headroom"] == verdict
    assert record["baselines"]["goal-blind"]["counts"]["metaworld/a-v3"] == [[7, 20]]
    assert "baselines" not in report(variants, [0, 1, 2], _table(full, full, blind), "t", "cmd")[1]


def test_a_partial_report_names_its_seeds_and_what_is_missing():
    variants = [VARIANTS["full"], VARIANTS["no-masking"], VARIANTS["bins-250"]]
    keys = [("metaworld", "a-v3"), ("metaworld", "b-v3")]
    table = {"full": {"keys": keys, "counts": np.array([[[20, 20], [16, 20]], [[18, 20], [14, 20]]]), "seeds": [0, 1]},
             "no-masking": {"keys": keys, "counts": np.array([[[20, 20], [15, 20]]]), "seeds": [0]},
             "goal-blind": {"keys": keys, "counts": np.array([[[8, 20], [6, 20]]]), "seeds": []}}  # fmt: skip
    text, record = report(variants, [0, 1, 2], table, "t", "cmd", baselines=(GOAL_BLIND,))
    rows = [line.split(" | ") for line in text.splitlines() if line.startswith("| ")][1:]
    assert [r[0] for r in rows] == ["| full (seeds 0, 1)", "| no-masking (seed 0)", "| *goal-blind* (baseline)"]
    assert rows[0][2:4] == ["95.0", "75.0"] and rows[1][2:4] == ["100.0", "75.0"]
    assert rows[1][5] == "-2.5"  # against full's seed 0 (90%), not its mean over seeds 0 and 1 (85%)
    assert "PARTIAL" in text and record["partial"] and record["variants"]["full"]["seeds"] == [0, 1]
    assert "Not finished yet: full (seed 2); no-masking (seeds 1, 2); bins-250 (seeds 0, 1, 2)." in text
    assert record["missing"] == {"full": [2], "no-masking": [1, 2], "bins-250": [0, 1, 2]}
    # every row complete: the table of a finished run, no marks
    whole = {k: {**v, "seeds": [0, 1, 2]} for k, v in _table([[[20, 20], [16, 20]]] * 3, [[[20, 20], [15, 20]]] * 3,
                                                            [[[8, 20], [6, 20]]]).items()}  # fmt: skip
    text, record = report(variants[:2], [0, 1, 2], whole, "t", "cmd", baselines=(GOAL_BLIND,))
    assert "PARTIAL" not in text and "Not finished" not in text and not record["partial"]
    assert "| full | - |" in text
    with pytest.raises(UserError, match="no variant has a finished evaluation yet"):
        report([VARIANTS["bins-250"]], [0], table, "t", "cmd")


def test_report_only_tables_the_carried_run_without_running_anything(tmp_path, capsys):
    """docs/ablation-run (the documented run's finished evaluations, as the runner wrote them)
    -> `--report-only`: a row per finished variant x seed, counted from the episode logs; no
    lock, no model, no demos."""
    from vla0.storage.lock import FolderLock

    carried = Path(__file__).parents[1] / "docs" / "ablation-run"
    out = tmp_path / "abl"
    out.mkdir()
    shutil.copy(carried / "ablate.json", out)
    shutil.copytree(carried / "evals", out / "evals")
    with FolderLock(out, "a running vla0 ablate metaworld"):  # beside the driver
        assert main(["ablate", "metaworld", "--out", str(out), "--report-only", "true"]) == 0
    text = capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == [".vla0.lock", "ablate.json", "ablations.json", "ablations.md",
                                                     "ablations.png", "evals"]  # fmt: skip
    assert (out / "ablations.md").read_text() in text
    record = json.loads((out / "ablations.json").read_text())
    for d in sorted((out / "evals").iterdir()):
        episodes = [json.loads(line) for line in (d / "episodes.jsonl").read_text().splitlines()]
        name, _, seed = d.name.rpartition("-seed")
        entry = record["baselines"]["goal-blind"] if d.name == "goal-blind" else record["variants"][name]
        if d.name != "goal-blind":
            assert int(seed) in entry["seeds"]
        k = 0 if d.name == "goal-blind" else entry["seeds"].index(int(seed))
        for task, counts in entry["counts"].items():
            mine = [e for e in episodes if e["task"] == task.split("/")[1]]
            assert counts[k] == [sum(e["success"] for e in mine), len(mine)], (d.name, task)


@pytest.mark.parametrize("setup, flags, message", [
    ("none", [], "holds no ablation (ablate.json is missing); run it without --report-only first"),
    ("carried", ["--bins", "250"], "holds an ablation with other settings: bins 1000 -> 250; use another --out"),
    ("empty", [], "no variant has a finished evaluation yet"),
])  # fmt: skip
def test_bad_report_only_folders_are_one_line(tmp_path, capsys, setup, flags, message):
    out = tmp_path / "abl"
    if setup != "none":
        out.mkdir()
        shutil.copy(Path(__file__).parents[1] / "docs" / "ablation-run" / "ablate.json", out)
    if setup == "carried":
        shutil.copytree(Path(__file__).parents[1] / "docs" / "ablation-run" / "evals", out / "evals")
    assert main(["ablate", "metaworld", "--out", str(out), "--report-only", "true", *flags]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith(message)
    assert setup != "none" or not out.exists()


@pytest.mark.parametrize("flags, message", [
    (["--lr", "0"], "--lr must be > 0, got 0.0"),
    (["--seeds", "0"], "--seeds must be >= 1, got 0"),
    (["--max-chunks", "0"], "--max-chunks must be >= 1, got 0"),
    (["--workers", "-1"], "--workers must be >= 0, got -1"),
    (["--execute-steps", "6"], "--execute-steps 6 is more than the 4 actions a call predicts (--horizon)"),
])  # fmt: skip
def test_bad_ablate_flags_are_one_line_before_any_work(tmp_path, capsys, flags, message):
    assert main(["ablate", "metaworld", "--out", str(tmp_path / "abl"), *flags]) == 2
    assert capsys.readouterr().err == f"vla0 ablate: error: {message}\n"
    assert not (tmp_path / "abl").exists()


def _ablate(out: Path, demos: Path, *extra) -> list[str]:
    return [sys.executable, "-m", "vla0.cli", "ablate", "metaworld", "--out", str(out), "--tasks",
            "button-press-topdown-v3", "--demos-dataset", str(demos), "--image-size", "56", "--episodes", "1",
            "--max-steps", "8", "--seeds", "1", "--steps", "40", "--batch-size", "2", "--warmup-steps", "0",
            "--jobs", "1", *extra]  # fmt: skip


@pytest.mark.slow
def test_killed_ablation_resumes_without_rerunning_what_finished(tmp_path):
    demos = tmp_path / "demos"
    subprocess.run([sys.executable, "-m", "vla0.cli", "demos", "metaworld", "--tasks", "button-press-topdown-v3",
                    "--episodes", "2", "--out", str(demos), "--image-size", "56", "--max-steps", "150",
                    "--cameras", "corner,topview"],
                   env=ENV, check=True, capture_output=True)  # fmt: skip
    out = tmp_path / "abl"
    cmd = _ablate(out, demos, "--variants", "full,bins-250")
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    ckpts = out / "runs" / "bins-250-seed0" / "checkpoints"
    deadline = time.time() + 600
    while not any(ckpts.glob("step_*")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, proc.stdout.read().decode()[-3000:]
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and the training it runs, mid-way
    proc.wait()
    first = proc.stdout.read().decode()
    assert "bins-250 seed 0: training" in first and "full seed 0: evaluated" in first, first
    assert "goal-blind: evaluated" in first, first  # the baseline runs first
    assert not (out / "ablations.md").exists()
    full_log = (out / "logs" / "train-full-seed0.log").read_text()

    again = subprocess.run(cmd, env=ENV, capture_output=True, text=True)
    assert again.returncode == 0, again.stdout + again.stderr
    text = again.stdout
    # its evaluation had finished before the kill: reused, and its training not even looked at
    assert "full seed 0: evaluated (" in text and "reused" in text and "full seed 0: train" not in text
    assert "bins-250 seed 0: resuming" in text
    assert (out / "logs" / "train-full-seed0.log").read_text() == full_log
    assert "resumed from" in (out / "logs" / "train-bins-250-seed0.log").read_text()
    record = json.loads((out / "ablations.json").read_text())
    assert list(record["variants"]) == ["full", "bins-250"]
    assert record["variants"]["bins-250"]["train_flags"] == ["--policy.action.bins", "250"]
    assert (out / "ablations.png").stat().st_size > 0
    table = (out / "ablations.md").read_text()
    assert "| bins-250 | train: --policy.action.bins 250 |" in table and "94.7" in table
    assert "| *goal-blind* (baseline) |" in table and "Headroom: full" in table
    assert record["baselines"]["goal-blind"]["counts"]["metaworld/button-press-topdown-v3"][0][1] == 1

    # a third run re-runs nothing; other settings are refused, naming the field
    third = subprocess.run(cmd, env=ENV, capture_output=True, text=True)
    steps = [line for line in third.stdout.splitlines() if line.startswith("[ablate")]
    assert third.returncode == 0 and steps and all("reused" in s or "done in" in s for s in steps), steps
    # a training whose every evaluation is done is not needed again: its folder may go (disk)
    shutil.rmtree(out / "runs" / "bins-250-seed0")
    fourth = subprocess.run(cmd, env=ENV, capture_output=True, text=True)
    assert fourth.returncode == 0 and "bins-250 seed 0: evaluated (" in fourth.stdout, fourth.stdout + fourth.stderr
    assert "bins-250 seed 0: train" not in fourth.stdout and not (out / "runs" / "bins-250-seed0").exists()
    other = subprocess.run(_ablate(out, demos, "--variants", "full", "--bins", "100"), env=ENV,
                           capture_output=True, text=True)  # fmt: skip
    assert other.returncode == 2
    assert other.stderr.strip().splitlines()[-1] == (
        f"vla0 ablate: error: {out} holds an ablation with other settings: bins 1000 -> 100; use another --out")


@pytest.mark.slow
def test_libero_driver_end_to_end_on_the_tiny_model(tmp_path, tiny_model_dir):
    from lerobot_utils import make_dataset

    data = make_dataset(tmp_path / "libero-like", episodes=2, length=10, dims=7, side=56,
                        cameras=("observation.images.image", "observation.images.image2"))  # fmt: skip
    out = tmp_path / "abl"
    flags = ("--batch-size 2 --policy.images.size 56 --policy.action.horizon 2 --policy.action.bins 100 "
             "--train.mixed-precision no --train.save-every 2 --data.allow-constant-dims true")  # fmt: skip
    cmd = [sys.executable, "-m", "vla0.cli", "ablate", "libero", "--dataset", str(data), "--out", str(out),
           "--model", str(tiny_model_dir), "--steps", "2", "--train-flags", flags, "--variants", "full,no-ensemble",
           "--suites", "libero_spatial", "--tasks", "0", "--episodes", "1", "--max-steps", "3", "--fast-render", "true",
           "--device", "cpu"]  # fmt: skip
    run = subprocess.run(cmd, env=ENV, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    record = json.loads((out / "ablations.json").read_text())
    assert set(record["variants"]) == {"full", "no-ensemble"}
    for v in record["variants"].values():
        assert sum(n for _, n in next(iter(v["counts"].values()))) == 1  # one episode of one task
    commands = (out / "logs" / "commands.txt").read_text()
    assert "train --preset libero" in commands and "eval libero" in commands and "--ensemble none" in commands
    # started again, it trains nothing more, and each evaluation finds its episode done
    again = subprocess.run(cmd, env=ENV, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "full seed 0: trained (" in again.stdout and "training ->" not in again.stdout
    assert json.loads((out / "ablations.json").read_text())["variants"] == record["variants"]
    # the table of what has finished: here everything, so the run's own table, unmarked
    table = (out / "ablations.md").read_text()
    shutil.rmtree(out / "evals" / "no-ensemble-seed0")
    partial = subprocess.run([*cmd, "--report-only", "true"], env=ENV, capture_output=True, text=True)
    assert partial.returncode == 0, partial.stderr[-2000:]
    assert "| full (seed 0) |" in partial.stdout and "Not finished yet: no-ensemble (seed 0)." in partial.stdout
    assert "training ->" not in partial.stdout and "evaluating ->" not in partial.stdout
    assert "| full | - |" in table and "PARTIAL" not in table
