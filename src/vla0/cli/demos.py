"""``vla0 demos <simulator>``: record expert demonstrations as a LeRobot dataset.

  vla0 demos metaworld --tasks reach-v3,button-press-topdown-v3 --episodes 50 --out data/mw
  vla0 demos libero --suite libero_spatial --tasks 0,3 --episodes 50 --out data/spatial

Each simulator is a sub-command; the work is done in ``vla0.sim.<simulator>_demos``. The dataset
is built in ``OUT.partial/`` and moved to ``OUT`` when it is finished: after a kill or an
error, run the same command again (Meta-World starts over; LIBERO goes on from its last
checkpoint, every few episodes); a finished ``OUT`` is left as it is.
"""

from __future__ import annotations


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("demos", help="record expert demonstrations as a LeRobot dataset",
                                   description=__doc__.split("\n")[0].replace("``", ""))
    simulators = parser.add_subparsers(dest="simulator", required=True, metavar="SIMULATOR")
    add_metaworld_parser(simulators)
    add_libero_parser(simulators)


def add_metaworld_parser(simulators) -> None:
    from vla0.sim import metaworld as mw

    p = simulators.add_parser("metaworld", help="Meta-World v3 scripted experts",
                              description="Successful episodes of Meta-World's scripted experts; failed seeds are "
                              "skipped and listed in meta/vla0_demos.json with the kept seeds.")
    p.add_argument("--tasks", required=True, help="comma-separated Meta-World v3 tasks, e.g. reach-v3,push-v3")
    p.add_argument("--episodes", type=int, required=True, help="successful episodes per task")
    p.add_argument("--out", required=True, help="dataset folder to create (must not exist or be empty; built in OUT.partial until finished)")
    p.add_argument("--seed-start", type=int, default=mw.DEMO_SEED_START,
                   help=f"first seed (default %(default)s); seeds from {mw.EVAL_SEED_START} up are kept for evaluation")
    p.add_argument("--image-size", type=int, default=mw.DEFAULT_IMAGE_SIZE,
                   help="square image side in pixels (default %(default)s)")
    p.add_argument("--cameras", default=",".join(mw.DEFAULT_CAMERAS),
                   help="comma-separated camera names (default %(default)s)")
    p.add_argument("--max-steps", type=int, default=mw.DEFAULT_MAX_STEPS,
                   help="steps before an episode counts as failed (default %(default)s)")
    p.add_argument("--max-tries", type=int, default=None, help="seeds tried per task (default 2 * episodes + 10)")
    p.add_argument("--video", action="store_true", help="store images as AV1 videos instead of PNG frames")
    p.add_argument("--num-envs", type=int, default=1,
                   help="simulator processes playing seeds at once; the same dataset as 1, about N times "
                        "faster on N free cores (default %(default)s)")
    p.add_argument("--repo-id", default="vla0/metaworld-demos",
                   help="dataset name recorded in its metadata (default %(default)s)")
    p.set_defaults(func=run_metaworld)


def run_metaworld(args) -> int:
    from pathlib import Path

    from vla0.sim import metaworld as mw
    from vla0.sim.metaworld_demos import generate_demos

    already = (Path(args.out) / mw.DEMOS_META_FILE).is_file()
    record = generate_demos(mw.check_tasks(args.tasks), args.episodes, args.out, seed_start=args.seed_start,
                               image_size=args.image_size, cameras=mw.camera_names(args.cameras),
                               video=args.video, max_steps=args.max_steps, max_tries=args.max_tries,
                               repo_id=args.repo_id, num_envs=args.num_envs)
    for task, entry in record["tasks"].items():
        seeds = entry["seeds"]
        print(f"{task}: {len(seeds)} episodes (seeds {seeds[0]}..{seeds[-1]}), "
              f"{len(entry['rejected_seeds'])} seeds rejected, {sum(entry['steps'])} frames")
    print(
        f"dataset already complete in {args.out} (same settings): nothing recorded"
        if already
        else f"dataset written to {args.out}"
    )
    return 0


def add_libero_parser(simulators) -> None:
    from vla0.sim import libero_demos as ld

    p = simulators.add_parser(
        "libero",
        help="LIBERO scripted experts (vla0.sim.libero_expert)",
        description="Successful episodes of vla0's scripted LIBERO experts, placed by seeded "
        "resets from the tasks' BDDL regions, in the features of LeRobot's LIBERO datasets "
        "(--data.keys lerobot/libero); failed seeds, and seeds that place the objects as an "
        "evaluation init state, are skipped and listed in meta/vla0_demos.json.",
    )
    p.add_argument("--suite", required=True, help="one LIBERO suite, e.g. libero_spatial")
    p.add_argument("--tasks", default=None, help="comma list of task indices (0-9) or task names; default all")
    p.add_argument("--episodes", type=int, required=True, help="successful episodes per task")
    p.add_argument("--out", required=True, help="dataset folder to create (must not exist or be empty; built in OUT.partial until finished)")
    p.add_argument("--seed-start", type=int, default=ld.DEMO_SEED_START,
                   help="first seed of each task (default %(default)s): env.seed(s); env.reset() places the objects")
    p.add_argument(
        "--image-size",
        type=int,
        default=ld.DEFAULT_IMAGE_SIZE,
        help="square image side in pixels (default %(default)s, the protocol's render; smaller sizes "
        "are resized from it)",
    )
    p.add_argument("--max-steps", type=int, default=None,
                   help="steps before an episode counts as failed (default: the suite's step limit, 220-520)")
    p.add_argument("--max-tries", type=int, default=None, help="seeds tried per task (default 2 * episodes + 10)")
    p.add_argument("--video", action="store_true", help="store images as AV1 videos instead of PNG frames")
    p.add_argument("--fast-render", action="store_true",
                   help="no MSAA, shadows, reflections (~2.5x faster steps; images differ slightly from the protocol's)")
    p.add_argument("--num-envs", type=int, default=1,
                   help="simulator processes playing seeds at once; the same dataset as 1, about N times "
                        "faster on N free cores (default %(default)s)")
    p.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="std of a Gaussian push on each executed action's translation, the expert's own action "
        "recorded (DART: demos of coming back to the path; default %(default)s, none)",
    )
    p.add_argument("--repo-id", default=ld.REPO_ID, help="dataset name recorded in its metadata (default %(default)s)")
    p.set_defaults(func=run_libero)


def run_libero(args) -> int:
    from pathlib import Path

    from vla0.cli.eval_flags import check_named_tasks
    from vla0.sim import metaworld as mw
    from vla0.sim.libero_demos import demo_tasks, generate_demos

    check_named_tasks(args.tasks, demo_tasks(args.suite, args.tasks))
    already = (Path(args.out) / mw.DEMOS_META_FILE).is_file()
    record = generate_demos(
        args.suite,
        args.tasks,
        args.episodes,
        args.out,
        seed_start=args.seed_start,
        image_size=args.image_size,
        video=args.video,
        max_steps=args.max_steps,
        max_tries=args.max_tries,
        fast_render=args.fast_render,
        repo_id=args.repo_id,
        num_envs=args.num_envs,
        noise=args.noise,
    )
    for name, entry in record["tasks"].items():
        seeds = entry["seeds"]
        print(
            f"{entry['suite']}[{entry['task_index']}] {name}: {len(seeds)} episodes (seeds {seeds[0]}..{seeds[-1]}), "
            f"{len(entry['rejected_seeds'])} seeds rejected, {len(entry['eval_state_seeds'])} at evaluation init "
            f"states, {sum(entry['steps'])} frames"
        )
    print(
        f"dataset already complete in {args.out} (same settings): nothing recorded"
        if already
        else f"dataset written to {args.out}"
    )
    return 0
