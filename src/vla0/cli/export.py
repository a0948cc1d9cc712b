"""``vla0 export lerobot CKPT --out DIR``: a vla0 checkpoint as a LeRobot policy folder.

  vla0 export lerobot runs/x/checkpoints/last --out policies/x-lerobot
  lerobot-eval --policy.path=policies/x-lerobot --env.type=metaworld ...

DIR holds LeRobot's config.json and processors and the checkpoint itself in DIR/vla0 (which
`vla0 serve` and `vla0 eval` take as it is). With --server-url the folder holds no weights:
the policy acts through that `vla0 serve` server. The work is done by the LeRobot plugin
(``lerobot_policy_vla0.export``), which the README set-up installs.
"""

from __future__ import annotations

import sys
from pathlib import Path

from vla0.errors import UserError
from vla0.storage.folders import blocking_file


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "export",
        help="write a vla0 checkpoint in another tool's layout (lerobot)",
        description=__doc__.split("\n")[0].replace("``", ""),
    )
    formats = parser.add_subparsers(dest="format", required=True, metavar="FORMAT")
    p = formats.add_parser("lerobot", help="a LeRobot policy folder (--policy.path of lerobot-eval, lerobot-rollout)")
    p.add_argument("checkpoint", help="vla0 checkpoint folder (e.g. runs/x/checkpoints/last)")
    p.add_argument("--out", required=True, help="folder to create (must not exist or be empty)")
    p.add_argument("--server-url", default=None,
                   help="act through this `vla0 serve` server (ws://HOST:PORT); the folder then holds no weights")
    p.add_argument("--server-token", default=None, help="the server's token (stored in DIR/config.json)")
    p.add_argument(
        "--link",
        action="store_true",
        help="hard-link the checkpoint's files instead of copying them (no extra disk) and make them "
        "read-only, the checkpoint's too: a later save into DIR would rewrite the checkpoint",
    )
    p.add_argument("--device", default=None, help="LeRobot's policy.device to store (default: what is available here)")
    p.set_defaults(func=run)


def check_out(out: Path, checkpoint: Path) -> None:
    """--out may be created: a new or empty folder, not inside the checkpoint, below folders only."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file, not a folder: give a new folder for the LeRobot policy")
    if out.exists() and any(out.iterdir()):
        raise UserError(f"{out} already exists and is not empty; choose a new --out")
    if checkpoint.is_dir() and out.resolve().is_relative_to(checkpoint.resolve()):
        raise UserError(f"--out {out} is inside the checkpoint {checkpoint}: choose a folder outside it")
    blocker = blocking_file(out)
    if blocker is not None:
        raise UserError(f"--out {out}: {blocker} is a file, not a folder")


def run(args) -> int:
    from vla0.cli.loading import checkpoint_folder

    if args.server_token and not args.server_url:
        raise UserError("--server-token needs --server-url")
    if args.server_url is not None:
        from vla0.serve.client import check_address, check_token

        if args.server_token is not None:
            check_token(args.server_token, "--server-token")

        if not args.server_url.startswith(("ws://", "wss://")):
            raise UserError(
                f"--server-url must start with ws:// or wss:// (a vla0 serve address), got {args.server_url!r}"
            )
        try:
            check_address(args.server_url)
        except UserError as e:
            raise UserError(f"--server-url {e}") from None
    if not Path(args.checkpoint).expanduser().exists():
        raise UserError(f"checkpoint folder {args.checkpoint} does not exist")
    checkpoint = checkpoint_folder(args.checkpoint, "the checkpoint")
    out = Path(args.out).expanduser()
    check_out(out, checkpoint)  # all before the seconds of importing LeRobot
    if args.server_url is None:  # its weights are copied: a truncated file would make a folder that cannot act
        from vla0.model.vlm import check_folder_files

        check_folder_files(checkpoint)
    try:
        from lerobot_policy_vla0.export import export_checkpoint
    except ImportError as e:
        raise UserError(f"the LeRobot plugin is not installed ({e}); install it with "
                        "`pip install --no-deps -e packages/lerobot_policy_vla0` (scripts/setup-venv.sh does)") from e
    try:
        written = export_checkpoint(
            args.checkpoint,
            args.out,
            server_url=args.server_url,
            server_token=args.server_token,
            device=args.device,
            link=args.link,
        )
    except OSError as e:  # a full disk, a folder that cannot be written: no half-made folder stays
        import shutil

        shutil.rmtree(out.with_name(out.name + ".partial"), ignore_errors=True)  # the plugin's work folder
        raise UserError(f"cannot write {out}: {e.strerror or e}") from None
    if args.link and not args.server_url:
        from vla0.storage.filecopy import LINK_RISK

        print(f"note: {written}/vla0 holds hard links to {checkpoint}: {LINK_RISK}", file=sys.stderr)
    print(f"LeRobot policy folder written to {written} (lerobot-eval / lerobot-rollout --policy.path={written})")
    return 0
