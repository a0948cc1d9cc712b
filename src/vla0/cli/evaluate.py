"""``vla0 eval <simulator>``: run a policy on seeded episodes; write results.json and results.md.

The simulators' commands: ``vla0.cli.eval_metaworld`` (``metaworld``) and
``vla0.cli.eval_libero`` (``libero``, ``merge``).
"""

from __future__ import annotations


def add_parser(subparsers) -> None:
    from vla0.cli import eval_libero, eval_metaworld

    parser = subparsers.add_parser("eval", help="evaluate a policy in a simulator", description=__doc__.split("\n")[0].replace("``", ""))
    simulators = parser.add_subparsers(dest="simulator", required=True, metavar="SIMULATOR")
    eval_metaworld.add_metaworld_parser(simulators)
    eval_libero.add_parser(simulators)  # libero, merge
