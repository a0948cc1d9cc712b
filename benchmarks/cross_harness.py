"""One checkpoint, two LIBERO harnesses: ``vla0 eval libero`` and vla-eval's ``LIBEROBenchmark`` through
``vla0 serve --protocol vla-eval``, on the same tasks and init states, episode by episode.

    OMP_WAIT_POLICY=PASSIVE MUJOCO_GL=egl .venv/bin/python benchmarks/cross_harness.py \\
        --policy quickstart-libero/train/checkpoints/last --suite libero_object --tasks 0,3 --episodes 10

Both harnesses build one ``OffScreenRenderEnv`` per task seeded once with 7, play init state i as
episode i after 10 settle steps, stop at the suite's step limit or at ``done``, and show the policy
the same upright 256x256 pixels (docs/vla-eval.md, "Where the two harnesses' LIBERO protocols
differ"); decoding is greedy, so every episode must end the same way in both. Both render as the
protocol does, or with ``--fast-render`` both without MSAA, shadows and reflections (for a policy
trained on such frames, as the LIBERO quickstart's is): vla0's runner by its own flag, vla-eval's
benchmark, which runs in this process, by LIBERO's ``OffScreenRenderEnv.reset`` wrapped to call
``vla0.sim.libero_env.fast_render`` after every reset. Prints one markdown row per episode and the
totals; exits 1 when an episode differs.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

LIBERO = "vla_eval.benchmarks.libero.benchmark:LIBEROBenchmark"


def fast_render_everywhere() -> None:
    """Every LIBERO env of this process renders fast after each reset (vla-eval's benchmark's too)."""
    from vla0.sim.libero_env import fast_render, import_libero

    import_libero()
    from libero.libero.envs import OffScreenRenderEnv

    reset = OffScreenRenderEnv.reset

    def fast_reset(self):
        obs = reset(self)
        fast_render(self)
        return obs

    OffScreenRenderEnv.reset = fast_reset


def vla0_side(policy: str, suite: str, tasks: list[int], episodes: int, out: Path, decode: str, fast: bool) -> dict:
    from vla0.policy.local import Policy
    from vla0.sim import libero

    libero.run(Policy.from_pretrained(policy, device="cpu", decode=decode), [suite], tasks=tasks, episodes=episodes,
               out_dir=out, progress=False, fast_render=fast)  # fmt: skip
    by_name = {t.name: t.index for t in libero.resolve_tasks([suite], tasks)}
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    return {(by_name[r["task"]], r["episode"]): (bool(r["success"]), int(r["steps"])) for r in rows}


def vla_eval_side(policy: str, suite: str, tasks: list[int], episodes: int, decode: str) -> dict:
    import vla_eval

    from vla0.sim import libero

    names = {t.index: t.instruction for t in libero.resolve_tasks([suite], tasks)}  # vla-eval's task names
    cmd = [sys.executable, "-m", "vla0.cli", "serve", "--policy", policy, "--protocol", "vla-eval", "--port", "0",
           "--device", "cpu", "--decode", decode]  # fmt: skip
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:
            found = re.search(r"to vla-eval on (ws://127\.0\.0\.1:\d+)", line)
            if found:
                break
        else:
            raise SystemExit(f"vla0 serve exited with {proc.wait()}")
        cfg = {"benchmarks": [{"benchmark": LIBERO, "params": {"suite": suite, "seed": 7, "send_wrist_image": True},
                               "episodes_per_task": episodes, "tasks": [names[i] for i in tasks]}]}  # fmt: skip
        (result,) = vla_eval.run(cfg, server_url=found.group(1), docker=False, no_save=True)
    finally:
        proc.terminate()
        proc.wait()
    index = {v: k for k, v in names.items()}
    out = {}
    for task in result["tasks"]:
        for ep, e in enumerate(task["episodes"]):
            out[(index[task["task"]], e.get("episode_id", ep))] = (bool(e["metrics"].get("success")), int(e.get("steps", -1)))
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policy", required=True)
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--tasks", default="0,3")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--decode", default="greedy")
    p.add_argument("--fast-render", action="store_true", help="both harnesses render without MSAA, shadows, reflections")
    args = p.parse_args()
    if args.fast_render:
        fast_render_everywhere()
    tasks = [int(t) for t in args.tasks.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.time()
        ours = vla0_side(args.policy, args.suite, tasks, args.episodes, Path(tmp) / "vla0", args.decode,
                         args.fast_render)  # fmt: skip
        t1 = time.time()
        theirs = vla_eval_side(args.policy, args.suite, tasks, args.episodes, args.decode)
        t2 = time.time()
    print("| task | init state | vla0 eval libero | vla-eval | same |\n|---|---|---|---|---|")
    same = 0
    for key in sorted(ours):
        a, b = ours[key], theirs.get(key)
        ok = b is not None and a[0] == b[0]
        same += ok
        show = lambda r: "-" if r is None else f"{'success' if r[0] else 'fail'} ({r[1]} steps)"
        print(f"| {key[0]} | {key[1]} | {show(a)} | {show(b)} | {'yes' if ok else 'NO'} |")
    wins = lambda d: sum(v[0] for v in d.values())
    print(f"\nvla0: {wins(ours)}/{len(ours)} successes in {t1 - t0:.0f} s; vla-eval: {wins(theirs)}/{len(theirs)} "
          f"in {t2 - t1:.0f} s; the same outcome in {same}/{len(ours)} episodes")  # fmt: skip
    return 0 if same == len(ours) else 1


if __name__ == "__main__":
    sys.exit(main())
