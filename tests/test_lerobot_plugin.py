"""The LeRobot policy plugin (packages/lerobot_policy_vla0): LeRobot finds it, it trains
through vla0's loss, acts through vla0's decoding and ensembling, saves and loads back,
`vla0 export lerobot` writes its folder, and it can act through `vla0 serve`.

docs/lerobot.md's Python example runs as written, and its commands render headless.
The slow tests run LeRobot's own commands as subprocesses: lerobot-train on a Meta-World
dataset made by vla0's demo recorder, lerobot-eval in LeRobot's Meta-World env (episodes
cut to 4 steps by the plugin's `python -m lerobot_policy_vla0.metaworld_steps --env.episode_length=4`:
LeRobot fixes them at 500), and lerobot-rollout driving a simulated SO-101-shaped arm that is a real LeRobot robot
plugin (tests/lerobot_plugins/lerobot_robot_sim_so101).
"""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

# installed beside vla0 by scripts/setup-venv.sh (packages/lerobot_policy_vla0)
from lerobot_policy_vla0 import VLA0Config
from lerobot_policy_vla0.modeling_vla0 import CHECKPOINT_DIR, VLA0Policy
from lerobot_policy_vla0.processor_vla0 import make_vla0_pre_post_processors

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "lerobot.md"
PLUGINS = Path(__file__).parent / "lerobot_plugins"
BIN = Path(sys.executable).parent
JOINT_LOW = [-100.0] * 5 + [0.0]
JOINT_HIGH = [100.0] * 6


def so101_config(model_dir, **kw) -> VLA0Config:
    """A policy for the simulated arm: two cameras, 6 joint positions in and out."""
    img = lambda: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 48, 64))  # noqa: E731
    return VLA0Config(
        base_model=str(model_dir), horizon=4, bins=100, image_size=28, device="cpu", push_to_hub=False,
        input_features={"observation.images.front": img(), "observation.images.wrist": img(),
                        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(6,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(6,))}, **kw,
    )  # fmt: skip


def so101_stats():
    return {"action": {"min": torch.tensor(JOINT_LOW), "max": torch.tensor(JOINT_HIGH)}}


def so101_batch(n: int, seed: int = 0, horizon: int = 4) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.images.front": torch.rand(n, 3, 48, 64, generator=g),
        "observation.images.wrist": torch.rand(n, 3, 48, 64, generator=g),
        "observation.state": torch.rand(n, 6, generator=g) * 100,
        "task": ["pick up the cube"] * n,
        "action": torch.rand(n, horizon, 6, generator=g) * 100,
    }


def save_policy_folder(policy: VLA0Policy, folder: Path) -> Path:
    policy.save_pretrained(folder)
    for pipeline in make_vla0_pre_post_processors(policy.config):
        pipeline.save_pretrained(folder)
    return folder


def run(cmd: list[str], env: dict | None = None, timeout: int = 600) -> subprocess.CompletedProcess:
    full_env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl",
                "OMP_NUM_THREADS": "1", **(env or {})}  # fmt: skip
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=full_env, timeout=timeout)
    assert proc.returncode == 0, f"{cmd[0]} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return proc


@pytest.fixture(scope="module")
def trained_folder(tiny_model_dir, tmp_path_factory):
    """A plugin policy overfit in-process (LeRobot batches through forward) to one joint target."""
    torch.manual_seed(0)
    policy = VLA0Policy(so101_config(tiny_model_dir, masking=False, jitter=False), dataset_stats=so101_stats())
    target = torch.tensor([40.0, -30.0, 20.0, 0.0, -10.0, 80.0])
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3, weight_decay=0.0)
    policy.train()
    for step in range(100):  # loss ~0.02; the target comes back exactly (50 steps: 90 units off)
        batch = so101_batch(2, seed=step)
        batch["action"] = target.expand(2, 4, 6).clone()
        loss, _ = policy.forward(batch)
        loss.backward()
        opt.step()
        opt.zero_grad()
    policy.eval()
    return save_policy_folder(policy, tmp_path_factory.mktemp("so101") / "policy"), target, loss.item()


# -- in-process ---------------------------------------------------------------------------
def test_lerobot_finds_the_plugin():
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    assert "vla0" in PreTrainedConfig.get_known_choices()
    assert get_policy_class("vla0") is VLA0Policy
    cfg = VLA0Config()
    assert cfg.action_delta_indices == list(range(cfg.horizon))
    assert cfg.observation_delta_indices is None
    assert {m.value for m in cfg.normalization_mapping.values()} == {"IDENTITY"}
    assert cfg.get_optimizer_preset().lr == 5e-6 and cfg.get_optimizer_preset().grad_clip_norm == float("inf")


@pytest.mark.parametrize("changes, message", [
    ({"horizon": 0}, "horizon must be >= 1"),
    ({"execute_steps": 9}, "execute_steps 9 > policy.horizon 8"),
    ({"ensemble_mode": "mean"}, "ensemble mode must be one of"),
    ({"server_token": "t"}, "server_token is set but policy.server_url is not"),
])  # fmt: skip
def test_config_errors(changes, message):
    with pytest.raises(ValueError, match=message):
        VLA0Config(device="cpu", **changes)


def test_forward_is_vla0s_loss(tiny_model_dir):
    torch.manual_seed(0)
    policy = VLA0Policy(so101_config(tiny_model_dir, masking=False, jitter=False), dataset_stats=so101_stats())
    batch = so101_batch(2)
    loss, _ = policy.forward(batch)
    assert loss.ndim == 0 and torch.isfinite(loss) and loss.requires_grad
    # the same samples through vla0's own encoder and loss
    model = policy.model
    feats = []
    for i in range(2):
        sample = {"images": {"front": batch["observation.images.front"][i], "wrist": batch["observation.images.wrist"][i]},
                  "instruction": "pick up the cube", "actions": batch["action"][i].double().numpy()}  # fmt: skip
        feats.append(model.encode(sample, train=False))
    policy.eval()  # eval: no crop jitter, so both paths see the same pixels
    assert policy.forward(batch)[0].item() == pytest.approx(model.loss(model.collate(feats)).item(), rel=1e-5)


def test_constant_action_dimension(tiny_model_dir):
    stats = {"action": {"min": torch.tensor(JOINT_LOW[:5] + [1.0]), "max": torch.tensor(JOINT_HIGH[:5] + [1.0])}}
    with pytest.raises(ValueError, match=r"dimension\(s\) \[5\] are constant.*allow_constant_dims=true"):
        VLA0Policy(so101_config(tiny_model_dir), dataset_stats=stats)
    policy = VLA0Policy(so101_config(tiny_model_dir, allow_constant_dims=True), dataset_stats=stats)
    assert policy.model.codec.low[5] == 0.0 and policy.model.codec.high[5] == 2.0


def test_acting_saving_and_loading(trained_folder):
    folder, target, _ = trained_folder
    policy = VLA0Policy.from_pretrained(folder)
    batch = so101_batch(2, seed=99)
    chunk = policy.predict_action_chunk(batch)
    assert chunk.shape == (2, 4, 6) and chunk.dtype == torch.float32
    # the overfit target comes back (one bin is 2 units of the 0..200 joint range)
    assert torch.allclose(chunk, target.expand(2, 4, 6), atol=4.0), chunk
    # the folder's vla0/ is a vla0 checkpoint: vla0's own Policy gives the same chunk
    from vla0.policy.local import Policy

    local = Policy.from_pretrained(folder / CHECKPOINT_DIR, device="cpu")
    obs = {"images": {"front": batch["observation.images.front"][0], "wrist": batch["observation.images.wrist"][0]},
           "instruction": "pick up the cube"}  # fmt: skip
    np.testing.assert_allclose(local.predict_chunk(obs), chunk[0].numpy(), atol=1e-4)
    # select_action: one ensembler per sample, one generate call for the batch
    chunks = policy.local.chunks
    first = policy.select_action(batch)
    assert first.shape == (2, 6) and policy.local.chunks == chunks + 2
    policy.reset()
    assert torch.equal(policy.select_action(batch), first)  # a new episode starts from the same state


def test_select_action_ensembles_like_vla0(trained_folder):
    """Per sample, the plugin's actions are exactly vla0's Policy.act on the same observations."""
    from vla0.policy.local import Policy

    folder, _, _ = trained_folder
    policy = VLA0Policy.from_pretrained(folder, config=VLA0Config.from_pretrained(folder, cli_overrides=[
        "--ensemble_mode=v2", "--execute_steps=2"]))  # fmt: skip
    assert policy.config.ensemble_mode == "v2" and policy.model.config.ensemble.execute_steps == 2
    local = Policy.from_pretrained(folder / CHECKPOINT_DIR, device="cpu").with_ensemble(mode="v2", execute_steps=2)
    policy.reset()
    local.reset()
    for step in range(4):
        batch = so101_batch(1, seed=step)
        obs = {"images": {"front": batch["observation.images.front"][0], "wrist": batch["observation.images.wrist"][0]},
               "instruction": "pick up the cube"}  # fmt: skip
        np.testing.assert_allclose(policy.select_action(batch)[0].numpy(), local.act(obs), atol=1e-4)


def test_instruction_override(trained_folder):
    """--policy.instruction replaces the batch's task text (LeRobot's envs send their own wording)."""
    from vla0.policy.local import Policy

    folder = trained_folder[0]
    policy = VLA0Policy.from_pretrained(folder, config=VLA0Config.from_pretrained(folder, cli_overrides=[
        "--instruction=open the drawer"]))  # fmt: skip
    local = Policy.from_pretrained(folder / CHECKPOINT_DIR, device="cpu")
    batch = so101_batch(1, seed=3)
    images = {"front": batch["observation.images.front"][0], "wrist": batch["observation.images.wrist"][0]}
    chunk = policy.predict_action_chunk(batch)[0].numpy()
    np.testing.assert_allclose(
        chunk, local.predict_chunk({"images": images, "instruction": "open the drawer"}), atol=1e-4
    )


def test_missing_camera_names_the_rename_map(trained_folder):
    policy = VLA0Policy.from_pretrained(trained_folder[0])
    batch = so101_batch(1)
    batch["observation.image"] = batch.pop("observation.images.front")
    with pytest.raises(ValueError, match=r"'observation.images.front' is not in the observation.*--rename_map"):
        policy.select_action(batch)


def test_export_lerobot(trained_folder, tmp_path, capsys):
    from vla0.cli import main

    ckpt = trained_folder[0] / CHECKPOINT_DIR
    out = tmp_path / "exported"
    assert main(["export", "lerobot", str(ckpt), "--out", str(out), "--device", "cpu"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "policy_postprocessor.json",
                                                     "policy_preprocessor.json", CHECKPOINT_DIR]  # fmt: skip
    config = VLA0Config.from_pretrained(out)
    assert list(config.image_features) == ["observation.images.front", "observation.images.wrist"]
    assert config.action_feature.shape == (6,) and config.horizon == 4 and config.image_size == 28
    batch = so101_batch(1, seed=5)
    exported = VLA0Policy.from_pretrained(out).predict_action_chunk(batch)
    assert torch.equal(exported, VLA0Policy.from_pretrained(trained_folder[0]).predict_action_chunk(batch))
    # bad input: one line each
    cases = [
        ([str(tmp_path / "nowhere"), "--out", str(tmp_path / "a")], "checkpoint folder .*nowhere does not exist"),
        ([str(trained_folder[0]), "--out", str(tmp_path / "b")], "is not a vla0 checkpoint: vla0_config.json is missing"),
        ([str(ckpt), "--out", str(out)], "already exists and is not empty"),
        ([str(ckpt), "--out", str(tmp_path / "c"), "--server-token", "t"], "--server-token needs --server-url"),
    ]  # fmt: skip
    for args, message in cases:
        capsys.readouterr()
        assert main(["export", "lerobot", *args]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("vla0 export: error: ") and len(err.splitlines()) == 1, err
        assert __import__("re").search(message, err), err


def test_acts_through_vla0_serve(trained_folder, tmp_path):
    """With server_url the plugin holds no model; its actions are the local plugin's."""
    from vla0.cli import main
    from vla0.policy.local import Policy
    from vla0.serve.server import PolicyServer, ServerThread

    folder = trained_folder[0]
    served = Policy.from_pretrained(folder / CHECKPOINT_DIR, device="cpu")
    with ServerThread(PolicyServer(served, token="s3cret")) as server:
        out = tmp_path / "client"
        assert main(["export", "lerobot", str(folder / CHECKPOINT_DIR), "--out", str(out), "--server-url",
                     server.url, "--server-token", "s3cret", "--device", "cpu"]) == 0  # fmt: skip
        assert not (out / CHECKPOINT_DIR).exists()  # no weights on the robot side
        remote = VLA0Policy.from_pretrained(out)
        local = VLA0Policy.from_pretrained(folder)
        assert remote.model is None and sum(p.numel() for p in remote.parameters()) == 0
        for step in range(3):
            batch = so101_batch(1, seed=step)
            np.testing.assert_allclose(
                remote.select_action(batch).numpy(), local.select_action(batch).numpy(), atol=1e-5
            )
        remote.reset()
        local.reset()
        batch = so101_batch(1, seed=7)
        np.testing.assert_allclose(remote.select_action(batch).numpy(), local.select_action(batch).numpy(), atol=1e-5)
        np.testing.assert_allclose(remote.predict_action_chunk(batch).numpy(),
                                   local.predict_action_chunk(batch).numpy(), atol=1e-5)  # fmt: skip


# -- docs/lerobot.md --------------------------------------------------------------------------------
def doc_blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", DOC.read_text(), flags=re.S)


def test_the_docs_python_example_runs_and_needs_its_import(trained_folder, tmp_path):
    """As written, in a fresh interpreter (nothing imported the plugin yet), on a policy folder."""
    (example,) = [b for b in doc_blocks("python") if 'get_policy_class("vla0")' in b]
    (tmp_path / "policies").mkdir()
    (tmp_path / "policies" / "x").symlink_to(trained_folder[0])
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", example], cwd=tmp_path, capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().splitlines()[-1] == "(1, 6)"
    # without the import the doc names, LeRobot does not know the policy type
    without = "\n".join(line for line in example.splitlines() if not line.startswith("import lerobot_policy_vla0"))
    done = subprocess.run([sys.executable, "-c", without], cwd=tmp_path, capture_output=True, text=True, env=env)
    assert done.returncode != 0 and "Unknown policy name 'vla0'" in done.stderr


def test_the_docs_meta_world_commands_render_headless():
    """Every lerobot-eval command of the page sets MUJOCO_GL (else mujoco.FatalError: gladLoadGL error)."""
    commands = [b for b in doc_blocks("bash") if "--env.type=metaworld" in b]
    for block in commands:
        assert block.startswith("MUJOCO_GL=egl "), block
    assert len(commands) >= 2 and any(
        "-m lerobot_policy_vla0.metaworld_steps --env.episode_length=" in b for b in commands
    )


def test_metaworld_steps_brings_episode_length_to_lerobots_env(monkeypatch):
    from lerobot_policy_vla0 import metaworld_steps

    assert metaworld_steps.episode_length(["--env.type=metaworld", "--env.episode_length=4"]) == 4
    assert metaworld_steps.episode_length(["--env.episode_length", "12", "--eval.n_episodes=2"]) == 12
    assert metaworld_steps.episode_length(["--env.type=metaworld"]) is None
    for bad in ("0", "ten", "-3"):
        with pytest.raises(SystemExit, match="--env.episode_length must be a whole number of steps >= 1"):
            metaworld_steps.episode_length([f"--env.episode_length={bad}"])
    monkeypatch.setenv(metaworld_steps.STEPS_VARIABLE, "4")
    env = metaworld_steps.MetaworldEnv(task="button-press-topdown-v3", obs_type="pixels_agent_pos")
    assert env._max_episode_steps == 4 and env.task_description  # LeRobot's env, its episodes cut
    monkeypatch.delenv(metaworld_steps.STEPS_VARIABLE)
    assert metaworld_steps.MetaworldEnv(task="button-press-topdown-v3")._max_episode_steps == 500


@pytest.mark.slow
def test_metaworld_steps_reaches_the_async_env_processes():
    """--eval.use_async_envs=true: LeRobot builds the envs in fresh processes (forkserver)."""
    code = (
        "import gymnasium as gym\n"
        "import lerobot.envs.metaworld as metaworld\n"
        "from lerobot_policy_vla0 import metaworld_steps\n"
        "metaworld_steps.cut_episodes(7)\n"
        "envs = metaworld.create_metaworld_envs('button-press-topdown-v3', 2, {'obs_type': 'pixels_agent_pos'},\n"
        "                                       gym.vector.AsyncVectorEnv)\n"
        "(env,) = envs['button-press-topdown-v3'].values()\n"
        "env.reset(seed=0)\n"
        "print('steps', env.call('_max_episode_steps'))\n"
        "env.close()\n"
    )
    done = run([sys.executable, "-c", code])
    assert "steps (7, 7)" in done.stdout, done.stdout[-2000:]


# -- LeRobot's commands, as subprocesses ----------------------------------------------------------
@pytest.fixture(scope="module")
def metaworld_demos(tmp_path_factory):
    """`vla0 demos metaworld` with LeRobot's corner2 view (vla0's corner4), 2 episodes at 64 px."""
    from vla0.sim.metaworld_demos import generate_demos

    out = tmp_path_factory.mktemp("mw") / "demos"
    generate_demos(["button-press-topdown-v3"], 2, out, image_size=64, cameras=["corner4"], progress=False)
    return out


@pytest.mark.slow
def test_lerobot_train_then_eval_in_metaworld(metaworld_demos, tiny_model_dir, tmp_path):
    out = tmp_path / "train"
    run([BIN / "lerobot-train", "--policy.type=vla0", f"--policy.base_model={tiny_model_dir}", "--policy.horizon=4",
         "--policy.bins=100", "--policy.image_size=28", "--policy.allow_constant_dims=true", "--policy.device=cpu",
         "--policy.push_to_hub=false", "--dataset.repo_id=local/demos", f"--dataset.root={metaworld_demos}",
         "--steps=3", "--batch_size=2", "--save_freq=3", "--log_freq=1", "--num_workers=0", f"--output_dir={out}"])  # fmt: skip
    folder = out / "checkpoints" / "last" / "pretrained_model"
    policy = VLA0Policy.from_pretrained(folder)  # loads back
    assert policy.config.cameras == ["observation.images.corner4"] and policy.model.codec.action_dim == 4
    from safetensors.torch import load_file

    from vla0.policy.local import Policy

    saved = load_file(folder / CHECKPOINT_DIR / "model.safetensors")
    base = load_file(Path(tiny_model_dir) / "model.safetensors")
    assert any(not torch.equal(saved[k], base[k]) for k in saved)  # LeRobot's loop trained it through forward
    # and vla0 itself loads the same weights from the folder's vla0/
    mine, vla0s = policy.vlm.state_dict(), Policy.from_pretrained(folder / CHECKPOINT_DIR).model.vlm.state_dict()
    assert mine.keys() == vla0s.keys() and all(torch.equal(mine[k], vla0s[k]) for k in mine)

    # LeRobot's Meta-World env names its one camera observation.image: map it to the policy's
    evaluation = tmp_path / "eval"
    done = run([sys.executable, "-m", "lerobot_policy_vla0.metaworld_steps", "--env.episode_length=4", f"--policy.path={folder}",
         "--env.type=metaworld", "--env.task=button-press-topdown-v3", "--eval.n_episodes=2", "--eval.batch_size=2",
         "--eval.use_async_envs=false", "--policy.device=cpu", "--policy.execute_steps=2", f"--output_dir={evaluation}",
         '--rename_map={"observation.image": "observation.images.corner4"}'])  # fmt: skip
    info = json.loads((evaluation / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2
    assert len(info["per_task"][0]["metrics"]["successes"]) == 2
    assert "Running rollout with at most 4 steps" in done.stderr  # --env.episode_length reached the env


@pytest.mark.slow
def test_lerobot_rollout_drives_a_simulated_so101(trained_folder, tmp_path):
    folder = trained_folder[0]
    log = tmp_path / "actions.jsonl"
    run([BIN / "lerobot-rollout", "--strategy.type=base", f"--policy.path={folder}", "--robot.type=sim_so101",
         f"--robot.log_file={log}", "--task=pick up the cube", "--duration=10", "--fps=5", "--device=cpu",  # wall clock: a loaded machine gave 1 action in 3 s
         "--play_sounds=false", "--return_to_initial_position=false"], env={"PYTHONPATH": str(PLUGINS)})  # fmt: skip
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(lines) >= 2
    # the first absolute joint target is exactly vla0's own action for the arm's first observation
    sys.path.insert(0, str(PLUGINS))
    from lerobot_robot_sim_so101 import SimSO101, SimSO101Config

    from vla0.policy.local import Policy

    first = SimSO101(SimSO101Config()).get_observation()
    obs = {"images": {cam: first[cam] for cam in ("front", "wrist")}, "instruction": "pick up the cube"}
    expected = Policy.from_pretrained(folder / CHECKPOINT_DIR, device="cpu").act(obs)
    np.testing.assert_allclose(lines[0]["target"], expected, atol=1e-3)
    # every target lies in the trained joint range, and each moved the arm toward it (at most 10 a step)
    targets = np.array([line["target"] for line in lines])
    assert (targets >= np.array(JOINT_LOW) - 1e-6).all() and (targets <= np.array(JOINT_HIGH) + 1e-6).all()
    joints = np.array([[0, 0, 0, 0, 0, 50.0]] + [line["joints"] for line in lines])
    step = np.clip(targets - joints[:-1], -10, 10)
    np.testing.assert_allclose(joints[1:], joints[:-1] + step, atol=1e-6)
    assert np.abs(step).sum() > 0


@pytest.mark.slow
def test_lerobot_record_on_the_simulated_so101_feeds_the_plugin(tiny_model_dir, tmp_path):
    """docs/real-robot.md's recording step on the simulated arm, then one training batch of it."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import dataset_to_policy_features

    root = tmp_path / "so101_sim"
    run([BIN / "lerobot-record", "--robot.type=sim_so101", "--teleop.type=sim_so101_leader",
         "--dataset.repo_id=local/so101_sim", f"--dataset.root={root}", "--dataset.single_task=pick up the cube",
         "--dataset.num_episodes=1", "--dataset.episode_time_s=2", "--dataset.reset_time_s=0", "--dataset.fps=10",
         "--dataset.push_to_hub=false", "--dataset.video=false", "--play_sounds=false"],
        env={"PYTHONPATH": str(PLUGINS)})  # fmt: skip
    meta = json.loads((root / "meta" / "info.json").read_text())
    names = [f"{j}.pos" for j in ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")]
    assert meta["features"]["action"]["names"] == names and meta["features"]["observation.state"]["names"] == names
    assert {"observation.images.front", "observation.images.wrist"} <= set(meta["features"])
    ds = LeRobotDataset("local/so101_sim", root=root, delta_timestamps={"action": [i / 10 for i in range(4)]})
    features = dataset_to_policy_features(ds.meta.features)
    config = so101_config(tiny_model_dir)
    config.input_features = {k: v for k, v in features.items() if k != "action"}
    config.output_features = {"action": features["action"]}
    policy = VLA0Policy(config, dataset_stats=ds.meta.stats)
    batch = torch.utils.data.default_collate([ds[0], ds[len(ds) - 1]])
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)
    np.testing.assert_allclose(policy.model.codec.low, ds.meta.stats["action"]["min"], rtol=1e-6)
