"""A quickstart shrunk to about a minute: it finishes and writes its table, plot and videos."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json  # noqa: E402

import pytest  # noqa: E402

from vla0.errors import UserError  # noqa: E402
from vla0.experiments.quickstart import QuickstartConfig, quickstart  # noqa: E402


@pytest.mark.slow
def test_shrunk_quickstart_writes_table_plot_and_videos(tmp_path, capsys):
    cfg = QuickstartConfig(out=str(tmp_path / "qs"), tasks=["button-press-topdown-v3"], demos=2, episodes=2,
                           untrained_episodes=1, steps=3, batch_size=4, num_workers=0, max_steps=150, videos=1)  # fmt: skip
    text = quickstart(cfg)
    out = tmp_path / "qs"
    # the baselines were played by the helper process during the training, and only read back after it
    helper_log = (out / "eval" / "baselines.log").read_text()
    printed = capsys.readouterr().out
    for row, n in (("untrained", 1), ("goal-blind", 2), ("expert", 2)):
        assert f"evaluating {row} on {n} held-out seeds" in helper_log
        assert f"vla0 eval metaworld: {n} episodes, 0 already done in {out / 'eval' / row}" in helper_log
        assert f"vla0 eval metaworld: {n} episodes, {n} already done in {out / 'eval' / row}" in printed
    assert "vla0 eval metaworld: 2 episodes, 0 already done in " + str(out / "eval" / "trained") in printed
    for row in ("| trained |", "| untrained |", "| goal-blind |", "| expert |"):
        assert row in text
    assert "| expert | 2/2 (100%)" in text  # success detection and the action path, end to end
    # the untrained row is whatever its one episode did (random weights): the table must say exactly that
    (untrained,) = [json.loads(x) for x in (out / "eval" / "untrained" / "episodes.jsonl").read_text().splitlines()]
    k = int(untrained["success"])
    assert f"| untrained | {k}/1 ({100 * k}%) | {untrained['steps']} |" in text
    assert (out / "results.md").read_text().startswith("# vla0 quickstart")
    assert (out / "quickstart.png").stat().st_size > 10_000
    videos = list((out / "videos").iterdir())  # the videos themselves, directly in OUT/videos
    assert len(videos) == 1 and videos[0].suffix == ".mp4" and videos[0].stat().st_size > 1000
    assert (out / "train" / "checkpoints" / "last" / "vla0_config.json").is_file()
    saved = json.loads((out / "quickstart_config.json").read_text())
    assert saved["steps"] == 3
    # the held-out seeds never overlap the demonstration seeds
    seeds = {json.loads(x)["seed"] for x in (out / "eval" / "trained" / "episodes.jsonl").read_text().splitlines()}
    assert min(seeds) >= 10_000
    # every evaluation folder records what produced it: the trained one its checkpoint and digest
    trained = json.loads((out / "eval" / "trained" / "run.json").read_text())
    assert trained["policy"] == str((out / "train" / "checkpoints" / "last").resolve())
    assert json.loads((out / "train" / "checkpoints" / "last" / "vla0_config.json").read_text())["images"]["tile"] is cfg.tile
    assert len(trained["policy_digest"]) == 16 and trained["execute_steps"] == cfg.execute_steps
    assert json.loads((out / "eval" / "expert" / "run.json").read_text())["policy"] == "expert"
    # a second run reuses what is done (no new demos or training) and gives the same table
    capsys.readouterr()
    assert quickstart(cfg).split("Times:")[0] == text.split("Times:")[0]
    assert "beside the training" not in capsys.readouterr().out  # nothing to train: no helper
    # a helper that died leaves its rows to the main process, which plays them itself
    import multiprocessing
    import shutil
    import sys

    from vla0.experiments.quickstart import evaluate_all

    shutil.rmtree(out / "eval" / "expert")
    dead = multiprocessing.get_context("spawn").Process(target=sys.exit, args=(3,))
    dead.start()
    ckpt = out / "train" / "checkpoints" / "last"
    summaries = evaluate_all(cfg, ckpt, str(out / "base-model"), out / "demos", out, dead)
    assert summaries["expert"]["suites"]["metaworld"]["tasks"]["button-press-topdown-v3"]["successes"] == 2
    printed = capsys.readouterr().out
    assert "the baselines' process exited with 3" in printed and "2 episodes, 0 already done in " + str(out / "eval" / "expert") in printed

    # --demos-dataset reuses a recorded dataset, if it fits the run
    from vla0.experiments.quickstart import make_demos

    reuse = QuickstartConfig(out=str(tmp_path / "qs2"), tasks=cfg.tasks, demos_dataset=str(out / "demos"))
    assert make_demos(reuse, tmp_path / "qs2") == out / "demos" and not (tmp_path / "qs2" / "demos").exists()
    for change, match in ((dict(tasks=["drawer-open-v3"]), "no demos of drawer-open-v3"),
                          (dict(image_size=64), f"rendered at {cfg.image_size} px"), (dict(cameras=["gripperPOV"]), "no camera"),
                          (dict(demos_dataset=str(tmp_path)), "not a vla0 Meta-World demo dataset")):  # fmt: skip
        with pytest.raises(UserError, match=match):
            make_demos(QuickstartConfig(**{**vars(reuse), **change}), tmp_path / "qs2")


def test_quickstart_rejects_bad_settings():
    with pytest.raises(UserError, match="at least 2"):
        QuickstartConfig(demos=1)
    with pytest.raises(UserError, match="unknown"):
        quickstart(QuickstartConfig(tasks=["fly-to-the-moon-v3"]))
    with pytest.raises(UserError, match="^--num-envs must be >= 1, got 0$"):
        QuickstartConfig(num_envs=0)
    with pytest.raises(UserError, match="^--decode must be one of greedy, speculative; got 'beam'$"):
        QuickstartConfig(decode="beam")


@pytest.mark.parametrize("flags, message", [
    (["--lr", "-1"], "--lr must be > 0, got -1.0"),
    (["--batch-size", "0"], "--batch-size must be >= 1, got 0"),
    (["--bins", "0"], "--bins must be >= 1, got 0"),
    (["--warmup-steps", "-5"], "--warmup-steps must be >= 0, got -5"),
    (["--videos", "-1"], "--videos must be >= 0, got -1"),
    (["--execute-steps", "5"], "--execute-steps 5 is more than the 4 actions a call predicts (--horizon)"),
])
def test_bad_quickstart_flags_are_one_line_before_any_work(flags, message, tmp_path, capsys):
    from vla0.cli import main

    assert main(["quickstart", "--out", str(tmp_path / "qs"), *flags]) == 2
    assert capsys.readouterr().err == f"vla0 quickstart: error: {message}\n"
    assert not (tmp_path / "qs").exists()  # refused before a folder, a demo or a model was made


def test_quickstart_execute_steps_flag_and_its_old_name():
    from vla0.cli import build_parser
    from vla0.cli.flags import apply_flags

    for flag in ("--execute-steps", "--action-horizon"):
        args = build_parser().parse_args(["quickstart", flag, "3", "--steps", "5"])
        cfg = apply_flags(QuickstartConfig(), args)
        assert (cfg.execute_steps, cfg.steps) == (3, 5)
    assert QuickstartConfig().execute_steps == 2


def test_quickstart_tile_flag_reaches_the_training(tmp_path):
    from pathlib import Path

    from vla0.cli import build_parser
    from vla0.cli.flags import apply_flags
    from vla0.experiments.quickstart import run_config

    def tile(flags):
        cfg = apply_flags(QuickstartConfig(), build_parser().parse_args(["quickstart", *flags]))
        return run_config(cfg, "model", Path("demos"), tmp_path).policy.images.tile

    assert tile([]) is True  # one tiled image by default (docs/benchmarks.md: untiled seed 0 did worse here)
    assert tile(["--tile", "false"]) is False


def test_a_rerun_with_other_settings_is_refused_before_any_work(tmp_path):
    from vla0.experiments.quickstart import claim_folder

    out = tmp_path / "qs"
    claim_folder(QuickstartConfig(out=str(out)), out)
    claim_folder(QuickstartConfig(out=str(out), num_envs=1, num_workers=0, videos=0), out)  # speed only: resumes
    for change, match in ((dict(tile=False), r"--tile True -> False"),
                          (dict(bins=100, seed=1), r"--bins 1000 -> 100, --seed 0 -> 1"),
                          (dict(tasks=["reach-v3"]), r"--tasks \['button-press-topdown-v3', 'drawer-open-v3'\] -> \['reach-v3'\]")):  # fmt: skip
        with pytest.raises(UserError, match=match):
            claim_folder(QuickstartConfig(out=str(out), **change), out)
    assert json.loads((out / "quickstart_config.json").read_text())["tile"] is True  # the record is untouched
    (out / "quickstart_config.json").write_text("{")
    with pytest.raises(UserError, match="not readable JSON"):
        claim_folder(QuickstartConfig(out=str(out)), out)


def test_untrained_episodes_0_leaves_that_row_out_of_the_table_and_plot(tmp_path):
    """--untrained-episodes 0 used to play everything, then fail in the table with a KeyError."""
    from vla0.experiments.quickstart import baselines, plot, tables
    from vla0.sim.results import EpisodeLog, EpisodeResult, summarize

    cfg = QuickstartConfig(out=str(tmp_path), tasks=["button-press-topdown-v3"], untrained_episodes=0)
    assert list(baselines(cfg, "no-model-is-loaded", tmp_path / "demos", None)) == ["goal-blind", "expert"]
    played = [EpisodeResult("metaworld", "button-press-topdown-v3", i, 10_000 + i, i < 3, 40 + i,
                            {"calls": 10, "repaired_calls": 1}) for i in range(4)]  # fmt: skip
    for r in played:
        EpisodeLog(tmp_path / "eval" / "trained").append(r)
    summaries = {"trained": summarize(played), "expert": summarize(played[:2])}
    text = tables(cfg, summaries, {}, tmp_path)
    assert "| trained | 3/4 (75%) | 42 | 10.0% of 40 |" in text
    assert "| untrained | not played (--untrained-episodes 0) | - | - |" in text
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "metrics.jsonl").write_text('{"step": 1, "loss": 2.0}\n{"step": 2, "loss": 1.0}\n')
    plot(cfg, summaries, tmp_path / "train", tmp_path / "quickstart.png")
    assert (tmp_path / "quickstart.png").stat().st_size > 10_000
