"""`vla0 export lerobot` puts copies of the checkpoint's files in DIR/vla0, never files shared with it.

LeRobot's ``save_pretrained`` into a policy folder rewrites ``vla0/config.json`` and the processor's
files in place (transformers truncates the file it saves to), so a hard link made the export's save
rewrite the checkpoint it came from. ``--link`` still links, read-only, and says so.
"""

import os
import stat
from pathlib import Path

import pytest
import torch
from lerobot_policy_vla0.export import export_checkpoint
from lerobot_policy_vla0.modeling_vla0 import CHECKPOINT_DIR, VLA0Policy

from vla0.cli import main


def files(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.fixture
def checkpoint(tiny_model, tmp_path) -> Path:
    tiny_model.save_pretrained(tmp_path / "ckpt")
    return tmp_path / "ckpt"


def test_a_save_into_the_export_cannot_change_the_checkpoint(checkpoint, tmp_path):
    before = files(checkpoint)
    out = export_checkpoint(checkpoint, tmp_path / "exported", device="cpu")
    policy = VLA0Policy.from_pretrained(out)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(1.0)
    policy.model.vlm.config.label = "fine-tuned"  # config.json changes too
    policy.save_pretrained(out)  # LeRobot's save, in place, into the exported folder
    assert (out / CHECKPOINT_DIR / "model.safetensors").read_bytes() != before["model.safetensors"]
    assert b"fine-tuned" in (out / CHECKPOINT_DIR / "config.json").read_bytes()
    assert files(checkpoint) == before


def test_link_hard_links_read_only_and_says_what_it_risks(checkpoint, tmp_path, capsys):
    out = tmp_path / "exported"
    assert main(["export", "lerobot", str(checkpoint), "--out", str(out), "--device", "cpu", "--link"]) == 0
    err = capsys.readouterr().err
    assert "hard links" in err and "would rewrite both" in err and "read-only" in err
    for name in files(checkpoint):
        assert os.path.samefile(out / CHECKPOINT_DIR / name, checkpoint / name)
        assert stat.S_IMODE(os.stat(checkpoint / name).st_mode) & 0o222 == 0
    assert VLA0Policy.from_pretrained(out).model is not None  # the read-only files load


def test_a_copy_of_a_read_only_file_is_writable(tmp_path):
    """A release linked once with --link is read-only; a later default import copies it into a file
    that a save can rewrite (as non-root too), and the original keeps its bytes and its mode."""
    from vla0.storage.filecopy import COPIED, LINKED, REFLINKED, place

    src = tmp_path / "blob"
    src.write_bytes(b"weights" * 1000)
    os.chmod(src, 0o444)
    assert place(src, tmp_path / "out" / "copy") in (COPIED, REFLINKED)
    copy = tmp_path / "out" / "copy"
    assert copy.read_bytes() == src.read_bytes() and stat.S_IMODE(os.stat(copy).st_mode) & stat.S_IWUSR
    copy.write_bytes(b"fine-tuned")
    assert src.read_bytes() == b"weights" * 1000 and stat.S_IMODE(os.stat(src).st_mode) == 0o444
    assert place(src, tmp_path / "out" / "link", link=True) == LINKED
    assert os.path.samefile(tmp_path / "out" / "link", src)
