"""The FSDP skip in ``vla0.train.checkpoints``: Accelerate's ``save_state`` / ``load_state`` would write
(and read back) the full weights under FSDP whatever the hooks say, so vla0 replaces
``accelerate.accelerator.save_fsdp_model`` / ``load_fsdp_model`` for the call. ``check_fsdp_skip``
refuses in one line an Accelerate where that would no longer take effect; the installed one passes,
and pyproject.toml pins the releases it was checked on."""

import textwrap
import tomllib
import types
from pathlib import Path

import pytest

from vla0.errors import UserError
from vla0.train.checkpoints import ACCELERATE_RANGE, check_fsdp_skip, keep_weights_out_of_state

ROOT = Path(__file__).resolve().parents[1]

CALLS_BOTH = """
    def save_fsdp_model(*args): pass
    def load_fsdp_model(*args): pass

    class Accelerator:
        def save_state(self, output_dir):
            save_fsdp_model(None, self, None, output_dir, 0)

        def load_state(self, input_dir):
            load_fsdp_model(None, self, None, input_dir, 0)
"""


def _accelerate(source: str) -> types.ModuleType:
    """A stand-in for ``accelerate.accelerator`` whose functions are defined in it."""
    module = types.ModuleType("accelerate.accelerator")
    exec(textwrap.dedent(source), vars(module))
    return module


def test_the_installed_accelerate_is_one_the_skip_takes_effect_in():
    import accelerate.accelerator

    check_fsdp_skip(accelerate.accelerator)
    check_fsdp_skip(_accelerate(CALLS_BOTH))


@pytest.mark.parametrize(
    "change, moved",
    [
        (("save_fsdp_model(None, self", "fsdp_utils.save_fsdp_model(None, self"), ["save_state"]),  # not the global
        (("def load_fsdp_model(*args): pass", ""), ["load_state"]),  # nothing there to replace
        (("load_fsdp_model(None, self", "restore(None, self"), ["load_state"]),  # renamed
    ],
    ids=["attribute", "gone", "renamed"],
)
def test_an_accelerate_that_moved_the_fsdp_model_save_is_refused_in_one_line(change, moved):
    with pytest.raises(UserError) as e:
        check_fsdp_skip(_accelerate(CALLS_BOTH.replace(*change)))
    message = str(e.value)
    assert "\n" not in message
    for method in moved:
        name = {"save_state": "save_fsdp_model", "load_state": "load_fsdp_model"}[method]
        assert f"Accelerator.{method} no longer calls accelerate.accelerator.{name}" in message
    assert message.count("no longer calls") == len(moved)
    assert f"pip install 'accelerate{ACCELERATE_RANGE}'" in message and "vla0.train.checkpoints" in message


def test_a_save_state_defined_in_another_module_is_refused():
    """Replacing the name in accelerate.accelerator would not reach a save_state that reads another module's."""
    module = _accelerate(CALLS_BOTH)
    module.Accelerator = _accelerate(CALLS_BOTH).Accelerator  # its functions' globals are the other module's
    with pytest.raises(UserError, match="Accelerator.save_state no longer calls .*Accelerator.load_state"):
        check_fsdp_skip(module)


def test_an_fsdp_run_is_refused_at_start_when_the_skip_would_not_take_effect(monkeypatch):
    import accelerate.accelerator
    from accelerate.utils import DistributedType

    class FsdpAccelerator:
        distributed_type = DistributedType.FSDP
        hooks: list = []

        def register_save_state_pre_hook(self, hook):
            self.hooks.append(hook)

        register_load_state_pre_hook = register_save_state_pre_hook

    keep_weights_out_of_state(FsdpAccelerator())
    assert len(FsdpAccelerator.hooks) == 2
    monkeypatch.delattr(accelerate.accelerator, "save_fsdp_model")
    with pytest.raises(UserError, match="Accelerator.save_state no longer calls accelerate.accelerator.save_fsdp"):
        keep_weights_out_of_state(FsdpAccelerator())


def test_pyproject_pins_the_accelerate_releases_the_skip_was_checked_on():
    full = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["full"]
    assert f"accelerate{ACCELERATE_RANGE}" in full
