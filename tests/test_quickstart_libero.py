"""LIBERO that learns on a CPU, shrunk for CI: the scripted expert succeeds on the benchmark's init
states through vla0's harness, its demos train, and the trained policy plays through the harness."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json  # noqa: E402

import pytest  # noqa: E402

from vla0.errors import UserError  # noqa: E402
from vla0.experiments.quickstart_libero import LiberoQuickstartConfig, quickstart  # noqa: E402


@pytest.mark.slow
def test_the_expert_succeeds_on_the_benchmarks_init_states(tmp_path):
    from vla0.sim import libero
    from vla0.sim.libero_policies import ExpertPolicy

    summary = libero.run(ExpertPolicy, ["libero_object"], tasks=[0], episodes=3, out_dir=tmp_path / "expert",
                         cameras=False, meta={"policy": "expert"}, progress=False)  # fmt: skip
    (task,) = summary["suites"]["libero_object"]["tasks"].values()
    assert task["successes"] == 3, task
    run = json.loads((tmp_path / "expert" / "run.json").read_text())
    assert run["cameras"] is False and run["settle_steps"] == 10 and run["seed"] == 7


@pytest.mark.slow
def test_shrunk_libero_quickstart_trains_and_plays_through_the_harness(tmp_path):
    out = tmp_path / "qs"
    cfg = LiberoQuickstartConfig(out=str(out), suite="libero_object", tasks=["0"], demos=2, episodes=1, untrained_episodes=1, steps=3,
                                 batch_size=2, num_workers=0, max_steps=6, videos=1, num_envs=1, image_size=56,
                                 perturbations=["lan"], robustness_episodes=1)  # fmt: skip
    text = quickstart(cfg)
    for row in ("| trained |", "| untrained |", "| goal-blind |", "| expert |"):
        assert row in text
    # the demos are a LeRobot dataset in lerobot/libero's layout, of placements that are no init state
    info = json.loads((out / "demos" / "meta" / "info.json").read_text())
    assert {"observation.images.image", "observation.images.image2", "observation.state", "action"} <= set(info["features"])
    assert info["features"]["action"]["shape"] == [7] and info["features"]["observation.state"]["shape"] == [8]
    # the trained checkpoint reads the two LIBERO cameras and played its episode through vla0's harness
    ckpt = json.loads((out / "train" / "checkpoints" / "last" / "vla0_config.json").read_text())
    assert ckpt["images"]["cameras"] == ["observation.images.image", "observation.images.image2"]
    (episode,) = [json.loads(x) for x in (out / "eval" / "trained" / "episodes.jsonl").read_text().splitlines()]
    assert episode["suite"] == "libero_object" and episode["steps"] == 6 and episode["extra"]["calls"] >= 3
    assert json.loads((out / "eval" / "trained" / "run.json").read_text())["fast_render"] is True
    # the blind rows ran without a renderer, the model rows with one
    assert json.loads((out / "eval" / "expert" / "run.json").read_text())["cameras"] is False
    assert "cameras" not in json.loads((out / "eval" / "trained" / "run.json").read_text())
    # the robustness table: the base suite and the perturbation, in one folder
    robust = json.loads((out / "eval" / "robustness" / "results.json").read_text())
    assert set(robust["summary"]["suites"]) == {"libero_object", "libero_object_lan"}
    assert "Robustness" in text and "Object" in text
    assert (out / "quickstart.png").stat().st_size > 10_000
    assert len(list((out / "videos").rglob("*.mp4"))) == 1
    # run again: everything is reused, the same table
    assert quickstart(cfg).split("Times:")[0] == text.split("Times:")[0]


@pytest.mark.parametrize("change, line", [
    ({"demos": 1}, "--demos must be at least 2"),
    ({"episodes": 51}, "must be <= 50"),
    ({"perturbations": ["env"]}, "--perturbations: unknown ['env']"),
    ({"tasks": []}, "--tasks: give at least one task"),
    ({"execute_steps": 9}, "--execute-steps"),
])  # fmt: skip
def test_bad_settings_are_one_line(change, line):
    with pytest.raises(UserError, match=None) as e:
        LiberoQuickstartConfig(**change)
    assert line in str(e.value)


def test_cli_sim_flag_keeps_the_settings_apart(tmp_path, capsys):
    from vla0.cli import main

    assert main(["quickstart", "--robustness-episodes", "3", "--out", str(tmp_path / "x")]) == 2
    assert "--robustness-episodes: a setting of --sim libero" in capsys.readouterr().err
    assert main(["quickstart", "--sim", "libero", "--suite", "libero_nope", "--out", str(tmp_path / "y")]) == 2
    assert "unknown LIBERO suite 'libero_nope'" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()  # refused before anything was made
