"""The scripted LIBERO expert's articulated primitives (``vla0.sim.libero_articulated``): which goals
it takes, the gripper frames it aims at, and (slow: the real simulator, no renderer) that it opens a
drawer, turns the stove on and opens a drawer before putting a bowl into it, under vla0's protocol."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from vla0.sim.libero_articulated import _frame  # noqa: E402
from vla0.sim.libero_expert import DOWN, covered  # noqa: E402


@pytest.mark.parametrize("goal, ok", [
    ([["open", "wooden_cabinet_1_middle_region"]], True),
    ([["turnon", "flat_stove_1"], ["on", "moka_pot_1", "flat_stove_1_cook_region"]], True),
    ([["close", "white_cabinet_1_bottom_region"], ["in", "akita_black_bowl_1", "white_cabinet_1_bottom_region"]], True),
    ([["in", "white_yellow_mug_1", "microwave_1_heating_region"], ["close", "microwave_1"]], False),  # a hinged door
    ([["open", "wooden_cabinet_1"]], False),  # a whole fixture: which drawer?
    ([["stack", "a", "b"]], False),
])  # fmt: skip
def test_covered_takes_drawers_and_knobs_not_doors(goal, ok):
    assert covered(goal) is ok


def test_frame_points_the_gripper_and_closes_the_fingers_as_asked():
    out = np.array([0.0, 1.0, 0.0])  # a drawer opening towards +y: the gripper points to -y
    m = _frame(-out, np.array([0.0, 0.0, 1.0]), DOWN)
    assert np.allclose(m.T @ m, np.eye(3)) and np.isclose(np.linalg.det(m), 1.0)
    assert np.allclose(m[:, 2], -out) and np.allclose(np.abs(m[:, 0]), [0, 0, 1])
    # of the two signs of the closing axis, the one nearer the current rotation (a 90 degree turn from DOWN)
    angle = np.degrees(np.arccos((np.trace(m @ DOWN.T) - 1) / 2))
    assert angle == pytest.approx(90.0, abs=1e-6)


@pytest.mark.slow
def test_the_expert_opens_a_drawer_and_turns_the_stove_on(tmp_path):
    from vla0.sim import libero
    from vla0.sim.libero_policies import ExpertPolicy

    # libero_goal 0 "open the middle drawer of the cabinet", 7 "turn on the stove": init state 0
    summary = libero.run(ExpertPolicy, ["libero_goal"], tasks=[0, 7], episodes=1, out_dir=tmp_path / "expert",
                         cameras=False, meta={"policy": "expert"}, progress=False)  # fmt: skip
    tasks = summary["suites"]["libero_goal"]["tasks"]
    assert len(tasks) == 2 and all(t["successes"] == 1 for t in tasks.values()), tasks


@pytest.mark.slow
def test_a_closed_drawer_is_opened_before_something_goes_in():
    from vla0.sim import libero
    from vla0.sim import libero_env as E
    from vla0.sim.libero_articulated import Drawer
    from vla0.sim.libero_expert import LiberoExpert, PickPlace

    (task,) = libero.resolve_tasks(["libero_goal"], "3")  # "open the top drawer and put the bowl inside"
    env = E.make_env(task, cameras=False)
    try:
        env.seed(7)
        env.reset()
        env.set_init_state(E.init_states(task)[0])
        expert = LiberoExpert(env)  # the goal is only (in bowl top_region): the open comes from the plan
        assert [type(p) for p in expert.primitives] == [Drawer, PickPlace]
        assert expert.primitives[0].name == "wooden_cabinet_1_top_region" and not expert.primitives[0].holds()
    finally:
        env.close()
