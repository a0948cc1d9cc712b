"""vla0 import-authors SRC --out CKPT: the authors' released LIBERO checkpoint as a vla0 checkpoint.

SRC is the release folder (model_last/, dataset_stats.pkl, config.yaml, found below it) or its
hub id (ankgoyal/vla0-libero, fetched with huggingface_hub: only those three parts). The
result loads with Policy.from_pretrained, vla0 serve and vla0 eval libero, unchanged.
"""

from __future__ import annotations

import argparse
import sys


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "import-authors",
        help="convert the authors' released LIBERO checkpoint into a vla0 checkpoint",
        description=__doc__.split("\n\n")[1].replace("\n", " "),
    )
    p.add_argument("src", metavar="SRC", help="the release folder, or its hub id (ankgoyal/vla0-libero)")
    p.add_argument("--out", required=True, help="the vla0 checkpoint folder to write (new, or empty)")
    how = p.add_mutually_exclusive_group()
    how.add_argument(
        "--copy",
        action="store_true",
        help="copy the weights (the default: reflinks where the file system can, else bytes); accepted for "
        "scripts that pass it",
    )
    how.add_argument(
        "--link",
        action="store_true",
        help="hard-link the weights (no extra disk, same file system only) and make them read-only, the "
        "release's (or hub cache's) files too: a later save into OUT would rewrite the release",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vla0.importers.authors import describe, import_release

    result = import_release(args.src, args.out, copy=args.copy, link=args.link)
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    print(describe(result))
    return 0
