"""The README's `Policy` snippet runs as written on the checkpoint the README's `make quickstart` makes.

The snippet is taken out of README.md as it is and run in a folder where
``quickstart/train/checkpoints/last`` is a checkpoint of the quickstart's own policy config
(``vla0.experiments.quickstart.run_config``: its cameras, image size, horizon, Meta-World's action size) on
the tiny model, so a camera, a path or a shape the quickstart does not produce fails here.
"""

import contextlib
import dataclasses
import io
import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def policy_snippet() -> str:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    found = [b for b in blocks if "Policy.from_pretrained(" in b]
    assert len(found) == 1, f"README.md should hold one Policy snippet, found {len(found)}"
    return found[0]


def quickstart_checkpoint(model_dir, out: Path) -> Path:
    """The checkpoint `make quickstart` (`vla0 quickstart --out quickstart`) writes, with untrained weights."""
    from vla0.experiments.quickstart import QuickstartConfig, run_config
    from vla0.model.vlm import VLA0Model
    from vla0.sim.metaworld import ACTION_DIM

    cfg = QuickstartConfig()
    policy = run_config(cfg, model=str(model_dir), demos=out / "demos", out=out / cfg.out).policy
    stats = dataclasses.replace(policy.action, low=[-1.0] * ACTION_DIM, high=[1.0] * ACTION_DIM)  # the demos' range
    folder = out / cfg.out / "train" / "checkpoints" / "last"
    VLA0Model.from_pretrained(str(model_dir), dataclasses.replace(policy, action=stats)).save_pretrained(folder)
    return folder


def test_readme_policy_snippet_runs_on_the_quickstart_checkpoint(tiny_model_dir, tmp_path, monkeypatch):
    from vla0.experiments.quickstart import QuickstartConfig
    from vla0.sim.metaworld import ACTION_DIM, INSTRUCTIONS

    snippet = policy_snippet()
    quickstart_checkpoint(tiny_model_dir, tmp_path)
    monkeypatch.chdir(tmp_path)  # the snippet's path is relative, as after `make quickstart` in the clone
    printed = io.StringIO()
    scope = {}
    with contextlib.redirect_stdout(printed):
        exec(compile(snippet, "README.md (Policy snippet)", "exec"), scope)
    policy = scope["policy"]
    # what the snippet says it prints is what it prints
    expected = re.search(r"^print\(.*\)\s+#\s*(.+)$", snippet, re.M).group(1)
    assert printed.getvalue().strip() == expected.strip() == f"{policy.cameras} {policy.horizon} {policy.action_dim}"
    assert policy.cameras == [f"observation.images.{c}" for c in QuickstartConfig().cameras]
    assert scope["action"].shape == (ACTION_DIM,) and np.isfinite(scope["action"]).all()
    assert scope["chunk"].shape == (QuickstartConfig().horizon, ACTION_DIM)
    assert scope["obs"]["instruction"] in [INSTRUCTIONS[t] for t in QuickstartConfig().tasks]
