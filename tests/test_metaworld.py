"""Meta-World: seeding, upright images, the demo dataset, the runner and its resume, the CLI.

Real simulator, small images and few short episodes; every test that builds an env is ``slow``.
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch: busy-waiting OpenMP threads stall 2 cores
os.environ.setdefault("MUJOCO_GL", "egl")

import json

import metaworld  # noqa: E402,F401  (installed by the set-up: fail, never skip)
import numpy as np
import pytest

from vla0.cli import main
from vla0.errors import UserError
from vla0.policy.stream import ZeroPolicy
from vla0.sim import metaworld as mw
from vla0.sim import metaworld_env as mwe
from vla0.sim.metaworld_demos import generate_demos
from vla0.sim.results import EpisodeLog

REPO_ID = "vla0/metaworld-demos"
SIZE = 64


def assert_upright_corner(image):
    """The corner camera looks over the table at the robot. Upright, the table top (wood) is in
    the lower half and the robot (red) stands in the right half; the raw render has both
    the other way round (turned 180 degrees), a mirror image would put the robot left."""
    im = np.asarray(image).astype(int)
    r, g, b = im[..., 0], im[..., 1], im[..., 2]
    wood = (r > g) & (g > b) & (r - b > 30) & (r - g < 60) & (g > 40)
    red = (r > 90) & (r > 2 * g) & (r > 2 * b)
    assert wood.mean() > 0.1 and red.mean() > 0.03, "the corner view should show the table and the robot"
    assert np.nonzero(wood)[0].mean() / im.shape[0] > 0.6, "table top not in the lower part: upside down"
    assert np.nonzero(red)[1].mean() / im.shape[1] > 0.6, "robot not on the right: mirrored"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Two reach-v3 demos at 64 px, made through the CLI."""
    out = tmp_path_factory.mktemp("demos") / "reach"
    rc = main(["demos", "metaworld", "--tasks", "reach-v3", "--episodes", "2", "--out", str(out),
               "--image-size", str(SIZE), "--seed-start", "3"])
    assert rc == 0
    return out


@pytest.mark.slow
def test_unknown_task_is_a_user_error_that_lists_valid_tasks(capsys):
    with pytest.raises(UserError, match="reach-v4.*valid: .*reach-v3"):
        mw.check_tasks("reach-v3,reach-v4")
    with pytest.raises(UserError, match="button-press-topdown-v3"):
        mw.MetaWorldEnv("push", 0)
    assert main(["eval", "metaworld", "--policy", "zero", "--tasks", "nope-v3", "--episodes", "1",
                 "--out", "unused"]) == 2
    assert "nope-v3" in capsys.readouterr().err
    with pytest.raises(UserError, match="gripperPOV"):
        mw.MetaWorldEnv("reach-v3", 0, cameras=("nocam",))


def test_every_expert_task_has_an_instruction():
    from metaworld.policies import ENV_POLICY_MAP

    assert set(mw.INSTRUCTIONS) == set(ENV_POLICY_MAP)
    assert len(set(mw.INSTRUCTIONS.values())) == len(mw.INSTRUCTIONS)  # tasks are told apart by text


@pytest.mark.slow
def test_the_seed_an_env_is_built_with_fixes_the_episode():
    def first_obs(seed, resets=1):
        with mw.MetaWorldEnv("reach-v3", seed, cameras=()) as env:
            for _ in range(resets):
                obs = env.reset()
            return obs[mw.RAW_OBS]

    a = first_obs(7)
    np.testing.assert_array_equal(a, first_obs(7))
    np.testing.assert_array_equal(a, first_obs(7, resets=3))  # resets do not move the goal
    assert np.abs(a[-3:] - first_obs(8)[-3:]).max() > 1e-3  # another seed, another goal


@pytest.mark.slow
def test_observation_images_are_upright_and_state_is_proprioception():
    for task in ("reach-v3", "drawer-open-v3"):
        with mw.MetaWorldEnv(task, 10_000, image_size=SIZE) as env:
            obs = env.reset()
            assert obs["instruction"] == mw.INSTRUCTIONS[task]
            assert set(obs["images"]) == {"corner", "gripperPOV"}
            for image in obs["images"].values():
                assert image.shape == (SIZE, SIZE, 3) and image.dtype == np.uint8
            assert_upright_corner(obs["images"]["corner"])
            np.testing.assert_allclose(obs["state"], obs[mw.RAW_OBS][:4])
            assert obs["state"].shape == (mwe.STATE_DIM,)


@pytest.mark.slow
def test_demo_dataset_reloads_with_seeds_instruction_and_upright_images(demos):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    record = json.loads((demos / mw.DEMOS_META_FILE).read_text())
    entry = record["tasks"]["reach-v3"]
    assert entry["seeds"] == [3, 4] and entry["rejected_seeds"] == [] and entry["episode_index"] == [0, 1]
    assert mw.demo_seeds(demos) == {"reach-v3": [3, 4]}

    ds = LeRobotDataset(REPO_ID, root=demos)
    assert ds.num_episodes == 2 and len(ds) == sum(entry["steps"])
    shapes = {k: tuple(v["shape"]) for k, v in ds.features.items()}
    assert shapes["observation.images.corner"] == shapes["observation.images.gripperPOV"] == (SIZE, SIZE, 3)
    assert shapes["observation.state"] == (4,) and shapes["action"] == (4,) and shapes["seed"] == (1,)
    assert shapes["observation.environment_state"] == (39,)

    frame = ds[len(ds) - 1]
    assert frame["task"] == mw.INSTRUCTIONS["reach-v3"]
    assert int(frame["seed"]) == 4 and int(frame["episode_index"]) == 1
    corner = (frame["observation.images.corner"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    assert_upright_corner(corner)
    actions = np.stack([ds[i]["action"].numpy() for i in range(len(ds))])
    assert np.abs(actions).max() <= 1.0


@pytest.mark.slow
def test_demo_actions_replayed_in_their_seed_succeed_on_the_last_frame(demos):
    """Only successful episodes are kept, and a recorded seed reproduces its episode exactly."""
    for demo, seed in enumerate(mw.demo_seeds(demos)["reach-v3"]):
        replay = mw.goal_blind_policy(demos, "reach-v3", demo=demo)
        with mw.MetaWorldEnv("reach-v3", seed, cameras=()) as env:
            success, steps, _ = mw.rollout(replay, env, max_steps=len(replay.actions))
        assert success and steps == len(replay.actions)


@pytest.mark.slow
def test_failed_seeds_are_rejected_and_listed(tmp_path, monkeypatch):
    real = mw.rollout

    def fail_seed_0(policy, env, max_steps, record=False):
        success, steps, frames = real(policy, env, max_steps, record)
        return success and env.seed != 0, steps, frames

    monkeypatch.setattr(mw, "rollout", fail_seed_0)
    record = generate_demos(["button-press-topdown-v3"], 1, tmp_path / "d", image_size=32,
                               cameras=["corner"], progress=False)
    assert record["tasks"]["button-press-topdown-v3"]["seeds"] == [1]
    assert record["tasks"]["button-press-topdown-v3"]["rejected_seeds"] == [0]
    assert record["complete"] and not mw.partial_folder(tmp_path / "d").exists()
    with pytest.raises(UserError, match="solved only 0 of 2"):
        generate_demos(["reach-v3"], 1, tmp_path / "e", image_size=32, cameras=["corner"], max_steps=3,
                          max_tries=2, progress=False)
    assert not (tmp_path / "e").exists()  # nothing half-made where the dataset belongs
    unfinished = mw.partial_folder(tmp_path / "e") / "dataset"
    partial = json.loads((unfinished / mw.DEMOS_META_FILE).read_text())
    assert partial["tasks"]["reach-v3"]["rejected_seeds"] == [0, 1] and partial["complete"] is False
    with pytest.raises(UserError, match="unfinished demo dataset .*complete: false"):
        mw.load_demos_meta(unfinished)  # what training or --demos would read
    with pytest.raises(UserError, match="an unfinished one is in"):
        mw.load_demos_meta(tmp_path / "e")
    with pytest.raises(UserError, match="other settings: max_tries was 2, now 3"):
        generate_demos(["reach-v3"], 1, tmp_path / "e", image_size=32, cameras=["corner"], max_steps=3,
                          max_tries=3, progress=False)
    with pytest.raises(UserError, match="other settings: episodes was 1, now 2"):
        generate_demos(["button-press-topdown-v3"], 2, tmp_path / "d", image_size=32, cameras=["corner"],
                          progress=False)
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="not empty"):
        generate_demos(["reach-v3"], 1, tmp_path / "f", progress=False)


@pytest.mark.slow
def test_demos_killed_midway_then_the_same_command_finishes(tmp_path, monkeypatch, capsys):
    real, calls = mw.rollout, []

    def killed_at_the_third(policy, env, max_steps, record=False):
        calls.append(env.seed)
        if len(calls) == 3:
            raise KeyboardInterrupt  # a kill while the third episode runs
        return real(policy, env, max_steps, record)

    argv = ["demos", "metaworld", "--tasks", "reach-v3", "--episodes", "3", "--out", str(tmp_path / "d"),
            "--image-size", "32", "--cameras", "corner"]
    monkeypatch.setattr(mw, "rollout", killed_at_the_third)
    assert main(argv) == 130  # interrupted
    assert not (tmp_path / "d").exists() and mw.partial_folder(tmp_path / "d").exists()
    assert main([*argv[:-4], "--image-size", "48", "--cameras", "corner"]) == 2  # other settings: refused
    assert "image_size was 32, now 48" in capsys.readouterr().err
    monkeypatch.setattr(mw, "rollout", real)
    assert main(argv) == 0  # the same command: starts over and finishes
    err = capsys.readouterr().err
    assert "demos:" in err and "Map" not in err  # one bar of ours, not datasets' bar per saved episode
    import datasets

    assert not datasets.are_progress_bars_disabled()  # given back as they were
    assert not mw.partial_folder(tmp_path / "d").exists()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    record = mw.load_demos_meta(tmp_path / "d")
    assert record["complete"] and record["tasks"]["reach-v3"]["seeds"] == [0, 1, 2]
    assert LeRobotDataset(REPO_ID, root=tmp_path / "d").num_episodes == 3
    capsys.readouterr()
    assert main(argv) == 0  # once more: already complete, nothing is recorded again
    assert "already" in capsys.readouterr().out


@pytest.mark.slow
def test_demos_in_simulator_processes_are_the_one_process_dataset(tmp_path):
    """--num-envs plays seeds ahead in other processes; the kept seeds, the rejected ones and
    every frame are those of one process. reach-v3's expert needs 51, 45, 47, 36, 45, 45 steps
    on seeds 0-5: with 46 allowed, seeds 0 and 2 fail and seeds 4-5 are played ahead."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    kw = dict(image_size=32, cameras=["corner"], max_steps=46, progress=False)
    one = generate_demos(["reach-v3"], 3, tmp_path / "one", **kw)
    three = generate_demos(["reach-v3"], 3, tmp_path / "three", num_envs=3, **kw)
    assert one["tasks"]["reach-v3"]["seeds"] == [1, 3, 4] and one["tasks"]["reach-v3"]["rejected_seeds"] == [0, 2]
    assert three == one
    a, b = LeRobotDataset(REPO_ID, root=tmp_path / "one"), LeRobotDataset(REPO_ID, root=tmp_path / "three")
    assert len(a) == len(b) == sum(one["tasks"]["reach-v3"]["steps"])
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert x.keys() == y.keys()
        for k in x:
            assert (x[k] == y[k]) if isinstance(x[k], str) else np.array_equal(np.asarray(x[k]), np.asarray(y[k])), (i, k)
    with pytest.raises(UserError, match="--num-envs must be >= 1, got 0"):
        generate_demos(["reach-v3"], 3, tmp_path / "zero", num_envs=0, **kw)


@pytest.mark.slow
def test_expert_solves_held_out_seeds(tmp_path):
    summary = mw.run(mw.ExpertPolicy, ["reach-v3", "button-press-topdown-v3"], 4, out_dir=tmp_path, progress=False)
    tasks = summary["suites"]["metaworld"]["tasks"]
    assert set(tasks) == {"reach-v3", "button-press-topdown-v3"}
    assert all(t["episodes"] == 4 and t["success_rate"] >= 0.9 for t in tasks.values())
    records = EpisodeLog(tmp_path).read()
    seeds = sorted({r.seed for r in records})
    assert seeds == [10_000, 10_001, 10_002, 10_003]
    # reach succeeds within 5 cm of the goal: the closest distance recorded says so
    reach = [r.extra["min_target_distance"] for r in records if r.task == "reach-v3" and r.success]
    assert reach and all(0.0 <= d <= 0.05 for d in reach)
    assert (tmp_path / "results.md").read_text().count("reach-v3") == 1


class CountingZero(ZeroPolicy):
    def __init__(self):
        super().__init__(mw.ACTION_DIM)
        self.resets = 0

    def reset(self):
        super().reset()
        self.resets += 1


@pytest.mark.slow
def test_zero_policy_fails_and_a_rerun_skips_finished_episodes(tmp_path):
    kwargs = {"out_dir": tmp_path, "max_steps": 20, "image_size": 32, "cameras": ["corner"], "progress": False}
    policy = CountingZero()
    summary = mw.run(policy, ["reach-v3", "drawer-open-v3"], 2, **kwargs)
    assert policy.resets == 4 and summary["episodes"] == 4 and summary["mean_success_rate"] == 0.0
    # standing still leaves the hand where it starts, well away from reach's goal
    assert all(r.extra["min_target_distance"] > 0.05 for r in EpisodeLog(tmp_path).read() if r.task == "reach-v3")

    log = EpisodeLog(tmp_path)
    lines = log.path.read_text().splitlines()
    log.path.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:15])  # killed while writing the last one
    again = CountingZero()
    summary = mw.run(again, ["reach-v3", "drawer-open-v3"], 2, **kwargs)
    assert again.resets == 1  # only the lost episode ran again
    assert summary["episodes"] == 4 and len(log.read()) == 4
    assert summary["suites"]["metaworld"]["tasks"]["drawer-open-v3"]["episodes"] == 2

    summary = mw.run(again, ["reach-v3", "drawer-open-v3"], 2, **kwargs)
    assert again.resets == 1 and summary["episodes"] == 4
    with pytest.raises(UserError, match="seed_start was 10000, now 5"):
        mw.run(again, ["reach-v3"], 1, seeds=[5], **kwargs)


@pytest.mark.slow
def test_evaluation_seeds_that_were_demos_are_rejected(demos, tmp_path, capsys):
    with pytest.raises(UserError, match=r"\[4\] of reach-v3"):
        mw.run(mw.ExpertPolicy, ["reach-v3"], 2, seeds=[0, 4], out_dir=tmp_path, demos=demos, progress=False)
    with pytest.raises(UserError, match="were training demos"):
        mw.check_disjoint(["push-v3"], [1, 2], {"push-v3": [2]})
    mw.check_disjoint(["push-v3"], [1, 2], {"reach-v3": [1, 2]})  # other tasks' seeds are other episodes
    argv = ["eval", "metaworld", "--policy", "expert", "--tasks", "reach-v3", "--episodes", "2", "--out",
            str(tmp_path / "cli"), "--demos", str(demos)]
    assert main(argv + ["--seed-start", "3"]) == 2
    assert "training demos" in capsys.readouterr().err
    assert main(argv) == 0
    assert "| metaworld | reach-v3 | 2 | 100.0 |" in capsys.readouterr().out


@pytest.mark.slow
def test_goal_blind_policy_replays_a_demo_then_holds_still(demos):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(REPO_ID, root=demos, episodes=[0])
    expected = np.stack([ds[i]["action"].numpy() for i in range(len(ds))])
    policy = mw.goal_blind_policy(demos, "reach-v3")
    policy.reset()
    played = np.stack([policy.act({}) for _ in range(len(expected) + 2)])
    np.testing.assert_allclose(played[: len(expected)], expected, atol=1e-6)
    np.testing.assert_allclose(played[-1], [0, 0, 0, expected[-1, -1]], atol=1e-6)
    policy.reset()
    np.testing.assert_allclose(policy.act({}), expected[0], atol=1e-6)
    with pytest.raises(UserError, match="no episode of push-v3"):
        mw.goal_blind_policy(demos, "push-v3")


@pytest.mark.slow
def test_videos_are_written_and_decode(tmp_path):
    import av

    mw.run(ZeroPolicy(mw.ACTION_DIM), ["reach-v3"], 1, out_dir=tmp_path, max_steps=5, image_size=32,
           cameras=["corner", "gripperPOV"], video=True, progress=False)
    (result,) = EpisodeLog(tmp_path).read()
    with av.open(str(tmp_path / result.extra["video"])) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 6 and frames[0].shape == (32, 64, 3)  # 5 actions + the final state


@pytest.mark.slow
def test_a_tiny_vla0_policy_runs_in_the_runner(tiny_model_dir, tmp_path):
    """The real model stack behind the runner: camera names, 4-D actions, ensembling."""
    from conftest import make_policy_config

    from vla0.model.vlm import VLA0Model
    from vla0.policy.local import Policy

    config = make_policy_config(tiny_model_dir, cameras=("observation.images.corner", "gripperPOV"), dims=4)
    policy = Policy(VLA0Model.from_pretrained(str(tiny_model_dir), config))
    summary = mw.run(policy, ["reach-v3"], 1, out_dir=tmp_path, max_steps=2, image_size=SIZE, progress=False)
    assert summary["episodes"] == 1 and policy.chunks == 2
    (result,) = EpisodeLog(tmp_path).read()
    # the episode's counters are exactly the policy's own (random weights: the text itself is junk)
    assert (result.extra["calls"], result.extra["repaired_calls"], result.extra["failed_calls"]) == (
        policy.chunks, policy.repaired_calls, policy.failed_calls)  # fmt: skip
    decode = json.loads((tmp_path / "results.json").read_text())["meta"]["decode"]
    assert decode["calls"] == 2 and decode["failed_calls"] == policy.failed_calls
    assert json.loads((tmp_path / "results.json").read_text())["meta"]["cameras"] == ["corner", "gripperPOV"]


class StateRecorder(ZeroPolicy):
    def __init__(self):
        super().__init__(mw.ACTION_DIM)
        self.states = []

    def act(self, obs):
        self.states.append((obs["state"], obs[mw.RAW_OBS]))
        return super().act(obs)


@pytest.mark.slow
def test_full_state_gives_the_policy_all_39_numbers_and_the_cli_checks_the_checkpoint(tiny_model_dir, tmp_path, capsys):
    """``--state full``: the privileged diagnostic (goal included) a state-prompted policy can be trained on."""
    from conftest import make_policy_config

    from vla0.model.vlm import VLA0Model

    kwargs = {"max_steps": 2, "image_size": 32, "cameras": (), "progress": False}
    for full, dim in ((False, mwe.STATE_DIM), (True, mwe.FULL_STATE_DIM)):
        policy = StateRecorder()
        mw.run(policy, ["reach-v3"], 1, out_dir=tmp_path / str(full), full_state=full, **kwargs)
        meta = json.loads((tmp_path / str(full) / "results.json").read_text())["meta"]
        assert meta["state"] == ("full" if full else "proprio")
        state, raw = policy.states[0]
        assert state.shape == (dim,) and np.allclose(state, raw[:dim])
    assert not np.allclose(raw[36:39], 0)  # reach's goal position is in the full state

    config = make_policy_config(tiny_model_dir, cameras=("corner", "topview"), dims=4)
    config.images.camera_shape = [32, 32]  # trained on 32 px frames: eval renders at 32 by default
    config.prompt.use_state = True
    config.prompt.state_low, config.prompt.state_high = [-1.0] * mwe.FULL_STATE_DIM, [1.0] * mwe.FULL_STATE_DIM
    VLA0Model.from_pretrained(str(tiny_model_dir), config).save_pretrained(tmp_path / "ckpt")
    argv = ["eval", "metaworld", "--policy", str(tmp_path / "ckpt"), "--tasks", "reach-v3", "--episodes", "1",
            "--max-steps", "1", "--out", str(tmp_path / "eval")]
    assert main(argv) == 2
    assert "39-D state in its prompt; --state proprio gives 4: use --state full" in capsys.readouterr().err
    assert main([*argv, "--state", "full"]) == 0
    meta = json.loads((tmp_path / "eval" / "results.json").read_text())["meta"]
    assert meta["state"] == "full" and meta["image_size"] == 32  # the checkpoint's camera_shape
    assert "warning" not in capsys.readouterr().err
    assert main([*argv, "--state", "full", "--image-size", "48", "--out", str(tmp_path / "eval48")]) == 0
    assert "warning: rendering at 48 px, but" in capsys.readouterr().err
    assert main([*argv, "--state", "full", "--image-size", "48"]) == 2  # into the 32 px folder: refused
    assert "image_size was 32, now 48" in capsys.readouterr().err


@pytest.mark.slow
def test_two_policies_never_share_an_output_folder(tmp_path, capsys):
    argv = ["eval", "metaworld", "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "20",
            "--out", str(tmp_path)]
    assert main([*argv, "--policy", "expert"]) == 0
    capsys.readouterr()
    assert main([*argv, "--policy", "zero"]) == 2
    err = capsys.readouterr().err
    assert "error: " in err and "policy was 'expert', now 'zero'" in err and len(err.strip().splitlines()) == 1
    assert main([*argv, "--policy", "expert", "--episodes", "2"]) == 0  # the same policy: resumes, adds one
    assert len(EpisodeLog(tmp_path).read()) == 2


@pytest.mark.slow
def test_render_contexts_kept_per_task_draw_what_a_fresh_mujoco_renderer_draws():
    """The GL and render contexts are made once per process and task (``_Renderer``): episodes
    of other seeds, interleaved with another task, get the pixels of a renderer of their own."""
    import mujoco

    rng = np.random.default_rng(0)
    for task, seed in [("button-press-topdown-v3", 10000), ("drawer-open-v3", 10000), ("button-press-topdown-v3", 7)]:
        with mw.MetaWorldEnv(task, seed, image_size=64, cameras=("corner", "topview")) as env:
            env.reset()
            model = env.env.model
            model.vis.quality.offsamples = 0  # the settings of the contexts (no MSAA, shadows or reflections)
            model.vis.global_.offwidth, model.vis.global_.offheight = 640, 480
            with mujoco.Renderer(model, 64, 64) as fresh:
                fresh.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
                fresh.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
                for _ in range(3):
                    for cam, image in env.render().items():
                        fresh.update_scene(env.env.data, camera=cam)
                        expected = fresh.render()
                        expected = expected[::-1, ::-1] if env._rotate[cam] else expected
                        assert np.array_equal(image, expected), (task, seed, cam)
                    env.step(rng.uniform(-1, 1, mw.ACTION_DIM))


@pytest.mark.slow
def test_a_rollout_renders_only_the_observations_a_model_call_reads():
    """Rendering is most of a step's time: between model calls (``execute_steps`` 2) the env is
    stepped without images, which changes nothing in the episode."""
    from vla0.keys import IMAGES
    from vla0.policy.stream import ChunkPolicy
    from vla0.recipe.ensemble import EnsembleConfig

    class Circle(ChunkPolicy):  # the same actions whatever it sees; records what it was shown
        def __init__(self):
            super().__init__(EnsembleConfig(mode="none", execute_steps=2))
            self.seen = []

        def predict_chunk(self, obs, steps=None):
            self.seen.append(sorted(obs[IMAGES]))
            t = len(self.seen)
            return np.array([[np.sin(t), np.cos(t), 0.1, 0.0]] * 2)

    def play(render_always: bool):
        with mw.MetaWorldEnv("reach-v3", 10000, image_size=56, cameras=("corner",)) as env:
            renders, step = [0], env.step
            if render_always:
                env.step = lambda action, render=True: step(action)
            draw = env.render
            env.render = lambda: renders.__setitem__(0, renders[0] + 1) or draw()
            policy = Circle()
            success, steps, _ = mw.rollout(policy, env, max_steps=10)
            return success, steps, env._raw.copy(), renders[0], policy.seen

    lazy, always = play(False), play(True)
    assert lazy[:2] == always[:2] and np.array_equal(lazy[2], always[2])  # the same episode, to the last number
    assert lazy[4] == always[4] == [["corner"]] * 5  # every model call saw its image
    assert (always[3], lazy[3]) == (11, 6)  # reset + every step, against reset + the steps before a call


@pytest.mark.slow
def test_render_contexts_end_quietly_when_another_exit_handler_ended_egl_first():
    """robosuite (LIBERO) registers its own EGL terminate at exit; in a process that ran both
    simulators it runs before ours: the kept contexts must not print errors at exit."""
    import subprocess
    import sys

    code = "\n".join([
        "import atexit",
        "from vla0.sim.metaworld import MetaWorldEnv",
        "with MetaWorldEnv('reach-v3', 0, image_size=32, cameras=('corner',)) as env:",
        "    env.reset()",
        "from mujoco import egl",
        "from OpenGL import EGL",
        "atexit.register(EGL.eglTerminate, egl.EGL_DISPLAY)  # as robosuite's EGL context does, later",
    ])  # fmt: skip
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "MUJOCO_GL": "egl"})  # fmt: skip
    assert run.returncode == 0 and "Exception ignored" not in run.stderr and "EGLError" not in run.stderr, run.stderr


@pytest.mark.parametrize("broken", ["{", "[1, 2]"])
def test_a_damaged_demo_record_is_one_line(tmp_path, broken):
    """vla0_demos.json was read with a bare json.loads: a torn one was a JSONDecodeError traceback."""
    path = tmp_path / mw.DEMOS_META_FILE
    path.parent.mkdir(parents=True)
    path.write_text(broken)
    with pytest.raises(UserError, match=f"^{path} (is not readable JSON|must hold a JSON object).*the dataset folder is damaged$"):
        mw.load_demos_meta(tmp_path)
