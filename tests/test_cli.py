"""The ``vla0`` command line: generated help, broken command modules, error lines, --debug."""

import logging
import re
import sys
import typing
from dataclasses import dataclass, field

import pytest

from vla0 import cli
from vla0.cli.flags import field_comments, type_name

FAKE_COMMANDS = '''
from vla0.errors import UserError


def _boom(args):
    try:
        raise OSError("disk says no")
    except OSError as e:
        raise UserError("cannot read the thing") from e


def _crash(args):
    raise RuntimeError("a bug")


def _interrupt(args):
    raise KeyboardInterrupt


def add_parser(sub):
    for name, func in (("boom", _boom), ("crash", _crash), ("interrupt", _interrupt)):
        sub.add_parser(name).set_defaults(func=func)
'''


@pytest.fixture
def fake_commands(tmp_path, monkeypatch):
    (tmp_path / "vla0_fake_commands.py").write_text(FAKE_COMMANDS)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(cli, "COMMANDS", [("boom", "vla0_fake_commands")])
    monkeypatch.delenv("VLA0_DEBUG", raising=False)


def _help(capsys, monkeypatch, *argv) -> str:
    monkeypatch.setenv("COLUMNS", "250")  # no wrapping inside a flag's help
    with pytest.raises(SystemExit) as e:
        cli.main([*argv, "--help"])
    assert e.value.code == 0
    return capsys.readouterr().out


def test_train_help_shows_type_default_and_comment(capsys, monkeypatch):
    text = _help(capsys, monkeypatch, "train")
    assert "<class" not in text
    assert re.search(r"--train\.lr V\s+float, default 5e-06\n", text)
    assert re.search(r"--train\.batch_size V, --train\.batch-size V\s+int, default 8: per device, per micro-batch", text)
    assert re.search(r"--train\.steps V\s+int or none, default none: optimizer steps", text)
    assert re.search(r"--policy\.images\.cameras V\s+list of str, default image,wrist_image", text)
    assert re.search(r"--data\.num_workers V, --data\.num-workers V\s+int or none, default none: DataLoader worker", text)
    assert "which a --preset may change" in text


def test_quickstart_help_has_no_class_reprs(capsys, monkeypatch):
    text = _help(capsys, monkeypatch, "quickstart")
    assert "<class" not in text
    assert re.search(r"--demos V\s+int, default 40: expert demonstrations per task", text)
    assert "--preset" not in text  # quickstart has none, so its note does not mention one


def test_top_level_description_is_whole_sentences(capsys, monkeypatch):
    text = _help(capsys, monkeypatch)
    description = text.split("\n\n")[1]
    assert description.rstrip().endswith("simulators.")
    assert "--debug" in text


@dataclass
class _Documented:
    plain: int = 1  # the first one
    spread: list[str] = field(
        default_factory=lambda: ["a", "b"],
    )  # a comment on the closing line is still this field's
    # a comment on its own line belongs to no field
    silent: float = 2.5
    maybe: bool | None = None  # three-valued

    def method(self, x: int = 3):  # not a field
        y: int = x  # not a field either
        return y


def test_field_comments_come_from_the_source():
    assert field_comments(_Documented) == {
        "plain": "the first one",
        "spread": "a comment on the closing line is still this field's",
        "maybe": "three-valued",
    }
    hints = typing.get_type_hints(_Documented)
    assert [type_name(hints[n]) for n in ("plain", "spread", "silent", "maybe")] == [
        "int", "list of str", "float", "bool or none"]  # fmt: skip


def test_a_command_module_that_fails_to_import_is_an_error(monkeypatch, capsys, tmp_path):
    (tmp_path / "vla0_broken_command.py").write_text("import a_package_that_is_not_installed_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for module, cause in (("vla0.cli.not_there", "No module named 'vla0.cli.not_there'"),
                          ("vla0_broken_command", "No module named 'a_package_that_is_not_installed_xyz'")):  # fmt: skip
        monkeypatch.setattr(cli, "COMMANDS", [*cli.COMMANDS[:1], ("ghost", module)])
        assert cli.main(["--help"]) == 2
        err = capsys.readouterr().err
        assert f"vla0: error: command 'ghost' cannot be loaded: importing {module} failed with ModuleNotFoundError" in err
        assert cause in err
        assert "Traceback" not in err


def test_user_error_is_one_line_and_debug_shows_its_cause(fake_commands, capsys, monkeypatch):
    assert cli.main(["boom"]) == 2
    err = capsys.readouterr().err
    assert err == "vla0 boom: error: cannot read the thing\n"
    assert cli.main(["--debug", "boom"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "OSError: disk says no" in err
    assert err.endswith("vla0 boom: error: cannot read the thing\n")
    monkeypatch.setenv("VLA0_DEBUG", "1")
    assert cli.main(["boom"]) == 2
    assert "OSError: disk says no" in capsys.readouterr().err


@pytest.mark.parametrize("argv, line", [
    (["train", "--policy.nope", "1"], "vla0 train: error: unrecognized arguments: --policy.nope 1; see vla0 train --help"),
    (["train", "--preset", "foo"], "vla0 train: error: argument --preset: invalid choice: 'foo' (choose from 'debug', "
                                   "'libero'); see vla0 train --help"),
    (["eval", "metaworld", "--tasks", "reach-v3"], "vla0 eval metaworld: error: the following arguments are required: "
                                                   "--policy, --episodes, --out; see vla0 eval metaworld --help"),
    (["ablate", "metaworld", "--bogus"], "vla0 ablate metaworld: error: unrecognized arguments: --bogus; "
                                         "see vla0 ablate metaworld --help"),
])  # fmt: skip
def test_argparse_refusals_are_one_line_naming_the_command(capsys, argv, line):
    """argparse printed its usage text (the whole command list for an unknown flag) above the error."""
    try:
        code = cli.main(argv)
    except SystemExit as e:  # argparse's own refusals exit; an unknown flag is returned
        code = e.code
    assert code == 2 and capsys.readouterr().err == line + "\n"


def test_interrupt_and_unexpected_errors(fake_commands, capsys):
    assert cli.main(["interrupt"]) == 130
    assert capsys.readouterr().err == "vla0 interrupt: interrupted\n"
    with pytest.raises(RuntimeError, match="a bug"):  # a bug keeps its traceback
        cli.main(["crash"])


def test_torchcodec_fallback_warning_is_silenced(caplog):
    from lerobot.utils.import_utils import get_safe_default_video_backend

    from vla0.cli.quiet import quiet

    quiet()
    logger = logging.getLogger("lerobot.utils.import_utils")
    with caplog.at_level(logging.DEBUG):
        backend = get_safe_default_video_backend()  # where FFmpeg is missing: ten tracebacks, before quiet()
        logger.warning("Could not load libtorchcodec.\n'torchcodec' is installed ... Falling back to 'pyav'")
        logger.warning("some other lerobot warning")
    assert backend in ("pyav", "torchcodec")
    messages = [r.getMessage() for r in caplog.records if r.name == logger.name]
    assert not [m for m in messages if "torchcodec" in m]
    assert "some other lerobot warning" in messages  # only the known message is dropped


@pytest.mark.slow
def test_demos_stderr_has_no_torchcodec_noise(tmp_path):
    import os
    import subprocess

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}  # as a user's shell has it
    r = subprocess.run([sys.executable, "-m", "vla0.cli", "demos", "metaworld", "--tasks", "reach-v3", "--episodes",
                        "1", "--out", str(tmp_path / "d"), "--image-size", "32"],
                       capture_output=True, text=True, cwd=tmp_path, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert "torchcodec" not in r.stderr
    assert (tmp_path / "d" / "meta" / "info.json").is_file()
