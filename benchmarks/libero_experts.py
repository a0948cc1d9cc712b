"""The scripted LIBERO experts on the benchmark's init states, under vla0's LIBERO protocol.

    OMP_WAIT_POLICY=PASSIVE nice .venv/bin/python benchmarks/libero_experts.py \\
        --suites libero_spatial,libero_object --episodes 50 --out runs/libero-experts

``vla0.sim.libero.run`` with ``vla0.sim.libero_policies.ExpertPolicy``: one env per task seeded once
with 7, init state i as episode i, 10 settle steps, the suite's step limit, success from the env's
``done``; the env has no renderer (``cameras=False``: the expert reads the simulator, not images;
the physics is the same). Resumable (the runner's folders, one per suite under ``--out``). Prints
one markdown row per task: success over the episodes, mean steps; a task whose BDDL goal has no
primitive (``vla0.sim.libero_expert.covered``) is listed with its goal instead.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    from vla0.sim import libero
    from vla0.sim.libero_expert import covered
    from vla0.sim.libero_policies import ExpertPolicy

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--suites", default="libero_spatial,libero_object,libero_goal,libero_10")
    p.add_argument("--tasks", default=None, help="comma list of task indices (default all)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--out", default="runs/libero-experts")
    p.add_argument("--num-envs", type=int, default=1)
    args = p.parse_args()
    print("| suite | task | instruction | success | mean steps |\n|---|---|---|---|---|", flush=True)
    for suite in args.suites.split(","):
        tasks = libero.resolve_tasks([suite], args.tasks)
        goals = {t.index: _goal(t.bddl_file) for t in tasks}
        playable = [t.index for t in tasks if covered(goals[t.index])]
        t0 = time.time()
        summary = libero.run(ExpertPolicy, [suite], tasks=playable, episodes=args.episodes,
                             out_dir=Path(args.out) / suite, cameras=False, meta={"policy": "expert"},
                             progress=False, num_envs=args.num_envs) if playable else None  # fmt: skip
        for t in tasks:
            if t.index not in playable:
                print(f"| {suite} | {t.index} | {t.instruction} | no primitive for {goals[t.index]} | - |")
                continue
            r = summary["suites"][suite]["tasks"][t.name]
            print(f"| {suite} | {t.index} | {t.instruction} | {r['successes']}/{r['episodes']} "
                  f"({100 * r['success_rate']:.0f}%) | {r['mean_steps']:.0f} |", flush=True)  # fmt: skip
        print(f"<!-- {suite}: {time.time() - t0:.0f} s -->", flush=True)


def _goal(bddl_file: str) -> list:
    from bddl.parsing import scan_tokens

    tokens = scan_tokens(filename=bddl_file)
    goal = next(g for g in tokens[1:] if isinstance(g, list) and g and g[0] == ":goal")[1]
    return goal[1:] if goal and goal[0] == "and" else [goal]


if __name__ == "__main__":
    main()
