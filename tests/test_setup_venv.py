"""scripts/setup-venv.sh: two installs into one venv take turns; an installed venv is left alone."""

import fcntl
import hashlib
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _installed_venv(tmp_path) -> Path:
    """A venv folder the script considers up to date (python present, stamp matching)."""
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    python = venv / "bin" / "python"
    python.write_text("#!/bin/sh\necho 'python must not run for an installed venv' >&2\nexit 1\n")
    python.chmod(0o755)
    pinned = (REPO / "pyproject.toml").read_bytes() + (REPO / "scripts" / "constraints.txt").read_bytes()
    digest = hashlib.sha256(pinned).hexdigest()  # the script's stamp: the project and its pinned versions
    (venv / ".vla0-installed").write_text(f"{digest} dev\n")
    return venv


def test_second_install_waits_for_the_first(tmp_path):
    venv = _installed_venv(tmp_path)
    env = {"PATH": "/usr/bin:/bin", "VENV": str(venv), "VLA0_EXTRAS": "dev"}
    with open(venv / ".vla0-install.lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # another install is running
        p = subprocess.Popen(["bash", str(REPO / "scripts" / "setup-venv.sh")], env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)  # fmt: skip
        first = p.stdout.readline()
        assert first.startswith(f"waiting for another install into {venv}")
        assert p.poll() is None  # still waiting while the lock is held
        fcntl.flock(held, fcntl.LOCK_UN)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert "python must not run" not in err  # up to date: nothing installed


def test_installed_venv_is_a_quiet_no_op(tmp_path):
    venv = _installed_venv(tmp_path)
    r = subprocess.run(["bash", str(REPO / "scripts" / "setup-venv.sh")], capture_output=True, text=True,
                       env={"PATH": "/usr/bin:/bin", "VENV": str(venv), "VLA0_EXTRAS": "dev"})  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout == "" and r.stderr == ""
