"""The 0.1 names (vla0 0.1's flat layout, and three modules of another floor) import until vla0 0.3,
give the objects of the modules they name, and say where and until when with a DeprecationWarning;
the public names warn nothing."""

import subprocess
import sys

import pytest

OLD = [  # (the import a 0.1 script has, the module its name now lives in)
    ("from vla0.codec import ActionCodec", "vla0.recipe.codec"),
    ("from vla0.server import PolicyServer", "vla0.serve.server"),
    ("from vla0.policy_base import EpisodeStream", "vla0.policy.stream"),
    ("from vla0.tiny import make_tiny_model", "vla0.testing.tiny"),
    ("from vla0.commands.evaluate import add_parser", "vla0.cli.evaluate"),
    ("from vla0.model import VLA0Model", "vla0.model.vlm"),
    ("from vla0.train import RunConfig", "vla0.train.loop"),
    ("from vla0.policy import ZeroPolicy", "vla0.policy.local"),
    # modules of another floor, to keep the folders in layers (docs/extending.md)
    ("from vla0.policy.ensemble import EnsembleConfig", "vla0.recipe.ensemble"),
    ("from vla0.recipe.encoder import SampleEncoder", "vla0.model.encoder"),
    ("from vla0.policy.loading import load_checkpoint", "vla0.cli.loading"),
    ("from vla0.ensemble import ActionEnsembler", "vla0.recipe.ensemble"),
]


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-W", "always::DeprecationWarning", "-c", code],
                          capture_output=True, text=True, timeout=120)  # fmt: skip


@pytest.mark.parametrize("line, new", OLD, ids=[o[0].split(" import ")[0][5:] for o in OLD])
def test_an_old_module_name_imports_the_new_object_and_says_where_it_went(line, new):
    name = line.split(" import ")[1]
    done = _run(f"{line}\nimport {new} as new\nassert {name} is new.{name}, 'not the same object'\nprint('ok')")
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr
    warnings = [w for w in done.stderr.splitlines() if "DeprecationWarning" in w]
    assert any(f"is now {new}" in w for w in warnings), done.stderr  # (vla0.commands warns for itself too)
    assert all(w.endswith("; the old name goes in vla0 0.3") for w in warnings), warnings
    assert warnings and all(w.startswith("<string>:1:") for w in warnings), warnings  # the user's line


def test_the_public_names_import_without_a_warning_and_the_client_without_torch():
    done = _run("import sys\nfrom vla0.client import PolicyClient\nassert 'torch' not in sys.modules\n"
                "from vla0.policy import Policy\nprint(Policy.__module__)")  # fmt: skip
    assert done.returncode == 0 and done.stdout.strip() == "vla0.policy.local", done.stderr
    assert "Warning" not in done.stderr, done.stderr


def test_a_name_that_never_existed_is_still_an_error():
    done = _run("from vla0.model import NoSuchThing")
    assert done.returncode == 1 and "ImportError: cannot import name 'NoSuchThing'" in done.stderr, done.stderr
    done = _run("import vla0.nosuchmodule")
    assert done.returncode == 1 and "No module named 'vla0.nosuchmodule'" in done.stderr, done.stderr


def test_the_old_names_go_in_the_release_their_warning_names():
    import tomllib
    from pathlib import Path

    import vla0
    from vla0 import moved

    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    assert vla0.__version__ == project["version"] == "0.2.0"
    release = tuple(int(part) for part in vla0.__version__.split(".")[:2])
    # a release at or past REMOVED_IN ships without vla0/moved.py's names: delete them, not this line
    assert release < tuple(int(part) for part in moved.REMOVED_IN.split(".")), (vla0.__version__, moved.REMOVED_IN)
