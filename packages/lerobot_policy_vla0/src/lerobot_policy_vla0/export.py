"""Any vla0 checkpoint -> a LeRobot policy folder (what ``vla0 export lerobot`` runs).

The folder is LeRobot's layout with the checkpoint inside (see ``modeling_vla0``):
``config.json`` (``VLA0Config``: features, recipe, ensembling), the processor pipelines, and
``vla0/`` holding copies of the checkpoint's files (reflinks where the file system can, see
``vla0.storage.filecopy``; ``training_state/`` is left out), so that LeRobot's ``save_pretrained`` into
the folder cannot rewrite the checkpoint; ``link=True`` hard-links them and makes them read-only. With ``server_url`` the folder holds no weights:
the policy then acts through that ``vla0 serve`` server. Written into a partial folder and
renamed when complete (``.OUT.partial-PID``, one per process), so a failed or concurrent export
never leaves a half-made ``OUT`` or writes into another's.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from lerobot_policy_vla0.configuration_vla0 import VLA0Config
from lerobot_policy_vla0.modeling_vla0 import CHECKPOINT_DIR
from lerobot_policy_vla0.processor_vla0 import make_vla0_pre_post_processors
from vla0.config import PolicyConfig
from vla0.errors import UserError
from vla0.storage.filecopy import place
from vla0.storage.lock import partial_path, remove_stale_partials


def export_checkpoint(checkpoint: str | Path, out: str | Path, *, server_url: str | None = None,
                      server_token: str | None = None, device: str | None = None, link: bool = False) -> Path:  # fmt: skip
    """Write the LeRobot policy folder ``out`` for ``checkpoint``; return ``out``. ``link``: hard links
    (no extra disk), read-only in both folders, instead of copies."""
    src, out = Path(checkpoint).expanduser(), Path(out).expanduser()
    if not src.is_dir():
        raise UserError(f"checkpoint folder {src} does not exist")
    policy = PolicyConfig.load(src)  # a UserError for anything that is not a vla0 checkpoint
    if policy.action.low is None:
        raise UserError(f"{src}/vla0_config.json has no action statistics: it is not a trained checkpoint")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"{out} already exists and is not empty; choose a new --out")
    if device is None:
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        config = VLA0Config.from_policy_config(policy, server_url=server_url, server_token=server_token,
                                               device=device, push_to_hub=False)  # fmt: skip
    except ValueError as e:
        raise UserError(f"cannot describe {src} as a LeRobot policy: {e}") from e
    remove_stale_partials(out)
    work = partial_path(out)
    try:
        work.mkdir(parents=True)
        config._save_pretrained(work)
        pre, post = make_vla0_pre_post_processors(config)
        pre.save_pretrained(work)
        post.save_pretrained(work)
        if not server_url:
            (work / CHECKPOINT_DIR).mkdir()
            for f in sorted(src.iterdir()):
                if f.is_file():  # weights, processor, vla0_config.json; not training_state/
                    place(f, work / CHECKPOINT_DIR / f.name, link=link)
        try:
            if out.exists():
                out.rmdir()  # empty (checked above)
            work.rename(out)
        except OSError:  # another export finished OUT meanwhile
            raise UserError(f"{out} was written by another export meanwhile; choose a new --out") from None
    finally:
        shutil.rmtree(work, ignore_errors=True)  # gone already when the rename succeeded
    return out
