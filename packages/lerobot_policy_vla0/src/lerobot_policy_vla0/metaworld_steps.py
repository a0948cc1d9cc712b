"""``lerobot-eval`` whose ``--env.episode_length`` reaches LeRobot's Meta-World env.

LeRobot 0.6.1 fixes every Meta-World episode at 500 steps: ``MetaworldEnv`` sets
``_max_episode_steps = 500``, which lerobot-eval's rollout loop reads, and the config's
``--env.episode_length`` is parsed but never passed on. This runs LeRobot's own lerobot-eval,
with every flag as given, on envs whose episodes last that many steps:

    MUJOCO_GL=egl python -m lerobot_policy_vla0.metaworld_steps --env.type=metaworld --env.episode_length=100 \\
        --policy.path=DIR ...        # any other lerobot-eval flag, unchanged

Without ``--env.episode_length`` it is plain lerobot-eval. Nothing of vla0's is in it.
"""

from __future__ import annotations

import os
import sys

import lerobot.envs.metaworld as metaworld

FLAG = "--env.episode_length"
# how the env processes of --eval.use_async_envs=true learn it: LeRobot starts them fresh (forkserver),
# and they build this module's env class but do not run main()
STEPS_VARIABLE = "VLA0_METAWORLD_EPISODE_STEPS"


class MetaworldEnv(metaworld.MetaworldEnv):
    """LeRobot's Meta-World env, its episodes cut at ``$VLA0_METAWORLD_EPISODE_STEPS`` steps (if set)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        steps = os.environ.get(STEPS_VARIABLE)
        if steps:
            self._max_episode_steps = int(steps)


def episode_length(argv: list[str]) -> int | None:
    """The value of ``--env.episode_length`` (``=N`` or `` N``) in lerobot-eval's arguments, if given."""
    for i, arg in enumerate(argv):
        if arg.startswith(FLAG + "="):
            value = arg.split("=", 1)[1]
        elif arg == FLAG and i + 1 < len(argv):
            value = argv[i + 1]
        else:
            continue
        if not value.isdigit() or int(value) < 1:
            raise SystemExit(f"metaworld_steps: error: {FLAG} must be a whole number of steps >= 1, got {value!r}")
        return int(value)
    return None


def cut_episodes(steps: int) -> None:
    """From now on, LeRobot's Meta-World envs (in this process and the env processes it starts) end at ``steps``."""
    os.environ[STEPS_VARIABLE] = str(steps)
    metaworld.MetaworldEnv = MetaworldEnv  # create_metaworld_envs builds every env through this name


def main(argv: list[str] | None = None) -> int | None:
    argv = list(sys.argv[1:] if argv is None else argv)
    steps = episode_length(argv)
    if steps is not None:
        cut_episodes(steps)
    from lerobot.scripts import lerobot_eval

    sys.argv = [sys.argv[0], *argv]  # lerobot-eval's parser reads sys.argv
    return lerobot_eval.main()


if __name__ == "__main__":
    # run under the module's own name, so that env processes can import the class by that name
    from lerobot_policy_vla0.metaworld_steps import main as _main

    sys.exit(_main())
