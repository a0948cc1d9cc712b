"""Cross-harness agreement on an episode that succeeds: the scripted expert's actions on LIBERO's
init state 0, replayed through ``vla0 eval libero``'s runner and through vla-eval's LIBERO benchmark
(``VLA0ModelServer``), succeed in both. This is the action path end to end (delta scale, rotation frame,
gripper sign, vla-eval's float32 actions, the same seeding, init state and settle steps); the
observation path is checked pixel for pixel in tests/test_vla_eval.py, and the trained policy's
episodes in benchmarks/cross_harness.py (docs/vla-eval.md)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import vla_eval  # noqa: E402

from vla0.integrations.vla_eval import VLA0ModelServer  # noqa: E402
from vla0.recipe.ensemble import EnsembleConfig  # noqa: E402
from vla0.sim import libero  # noqa: E402
from vla0.sim.libero_policies import ExpertPolicy  # noqa: E402
from vla0.sim.replay import ReplayPolicy  # noqa: E402

SUITE, TASK = "libero_object", 0
LIBERO = "vla_eval.benchmarks.libero.benchmark:LIBEROBenchmark"


class RecordingExpert(ExpertPolicy):
    actions: list = []

    def predict_chunk(self, obs, steps=None):
        chunk = super().predict_chunk(obs)
        RecordingExpert.actions.append(libero.snap_gripper(chunk[0]))
        return chunk


class ReplayModel:
    """A fixed action sequence behind the model interface ``VLA0ModelServer`` serves (one episode)."""

    cameras: list = []

    def __init__(self, actions):
        self.replay = ReplayPolicy(actions)
        self.ensembler = type("E", (), {"config": EnsembleConfig(mode="none")})()
        self.metadata = {"action_dim": actions.shape[1]}

    def act_steps(self):
        return None

    def predict_chunks(self, observations, steps=None, previous=None):
        return [self.replay.predict_chunk(o) for o in observations]  # bare chunks: no text drafts the next


@pytest.mark.slow  # three LIBERO episodes (~1 min)
def test_an_expert_episode_succeeds_under_both_harnesses(tmp_path):
    RecordingExpert.actions = []
    summary = libero.run(RecordingExpert, [SUITE], tasks=[TASK], episodes=1, out_dir=tmp_path / "expert",
                         cameras=False, meta={"policy": "expert"}, progress=False)  # fmt: skip
    (task,) = summary["suites"][SUITE]["tasks"].values()
    assert task["successes"] == 1
    actions = np.array(RecordingExpert.actions)
    assert len(actions) == task["mean_steps"]
    # vla0's own harness, open loop: the same episode
    replay = libero.run(ReplayPolicy(actions), [SUITE], tasks=[TASK], episodes=1, out_dir=tmp_path / "replay",
                        cameras=False, meta={"policy": "replay"}, progress=False)  # fmt: skip
    (again,) = replay["suites"][SUITE]["tasks"].values()
    assert again["successes"] == 1 and again["mean_steps"] == len(actions)
    # vla-eval's LIBERO benchmark, the same task and init state, through vla0's model server
    (instruction,) = [t.instruction for t in libero.resolve_tasks([SUITE], [TASK])]
    cfg = {"benchmarks": [{"benchmark": LIBERO, "params": {"suite": SUITE, "seed": 7}, "episodes_per_task": 1,
                           "tasks": [instruction]}]}  # fmt: skip
    (result,) = vla_eval.evaluate(VLA0ModelServer(ReplayModel(actions)), cfg, docker=False, no_save=True)
    (episode,) = result["tasks"][0]["episodes"]
    assert result["num_errors"] == 0 and result["tasks"][0]["task"] == instruction
    assert episode["metrics"]["success"] is True or episode["metrics"]["success"] == 1.0, episode
    assert abs(episode["steps"] - len(actions)) <= 2, (episode["steps"], len(actions))
