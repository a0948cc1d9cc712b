"""What a run folder must be before `vla0 train` loads anything, and what a resume needs to
continue a run exactly: `--out` naming a file is one line (train and `export lerobot`), `--resume`
on a folder without a run is an error (a mistyped `--out`), and a checkpoint is only continued by
as many processes as wrote it (the count is recorded in run_config.json). The rules of what a resume may
change are the library's: `train(cfg, resume=True)` from Python refuses a changed config with the command's line."""

import dataclasses
import json
import os
import subprocess
import sys

import pytest
from conftest import make_policy_config
from lerobot_utils import make_dataset

from vla0.cli import main
from vla0.errors import UserError

ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "runchk", episodes=2, length=8, dims=3)


@pytest.fixture
def no_weights(monkeypatch):
    """Loading a model (or building the tiny base model) fails the test: every refusal here comes first."""
    import vla0.testing.tiny
    from vla0.model.vlm import VLA0Model

    def refuse(*args, **kwargs):
        raise AssertionError("weights were loaded before the refusal")

    monkeypatch.setattr(VLA0Model, "from_pretrained", refuse)
    monkeypatch.setattr(vla0.testing.tiny, "make_tiny_model", refuse)


def _train(argv, capsys):
    code = main(["train", *argv])
    return code, capsys.readouterr().err


def _train_flags(dataset, model, out, steps=2):
    return ["--dataset", str(dataset), "--model", str(model), "--out", str(out), "--steps", str(steps),
            "--batch-size", "2", "--save-every", "2", "--train.log-every", "1", "--train.threads", "1",
            "--train.tensorboard", "false"]  # fmt: skip


def _one_line(code, err, *parts):
    assert code == 2, err
    assert err.startswith("vla0 train: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    for part in parts:
        assert part in err, err


# -- item 22: --out naming a file ------------------------------------------------------
@pytest.mark.parametrize("resume", [False, True], ids=["new", "resume"])
def test_out_naming_a_file_is_one_line_before_anything_loads(dataset, tiny_model_dir, tmp_path, capsys,
                                                             no_weights, resume):  # fmt: skip
    afile = tmp_path / "afile"
    afile.write_text("notes")
    code, err = _train([*_train_flags(dataset, tiny_model_dir, afile), *(["--resume"] if resume else [])], capsys)
    _one_line(code, err, f"--out {afile} is a file, not a folder")
    code, err = _train(_train_flags(dataset, tiny_model_dir, afile / "run"), capsys)
    _one_line(code, err, f"--out {afile / 'run'} is below {afile}, which is a file, not a folder")
    assert afile.read_text() == "notes"


def test_export_lerobot_to_a_file_names_the_file(tmp_path, capsys):
    ckpt, afile = tmp_path / "ckpt", tmp_path / "afile"
    ckpt.mkdir()
    make_policy_config("tiny-model", horizon=2, dims=3, bins=20).save(ckpt)
    afile.write_text("notes")
    assert main(["export", "lerobot", str(ckpt), "--out", str(afile)]) == 2
    err = capsys.readouterr().err
    assert err == f"vla0 export: error: --out {afile} is a file, not a folder: give a new folder for the LeRobot policy\n"  # fmt: skip
    assert afile.read_text() == "notes"


# -- item 21: --resume on a folder with no run -------------------------------------------
@pytest.mark.parametrize("with_dataset", [False, True], ids=["alone", "with-dataset"])
def test_resume_on_a_folder_with_no_run_is_an_error(dataset, tiny_model_dir, tmp_path, capsys, no_weights,
                                                    with_dataset):  # fmt: skip
    typo = tmp_path / "runs" / "libreo"
    argv = _train_flags(dataset, tiny_model_dir, typo) if with_dataset else ["--out", str(typo)]
    code, err = _train([*argv, "--resume"], capsys)
    _one_line(code, err, f"--resume: {typo} holds no run to continue", "check --out", "drop --resume")
    assert "no dataset given" not in err and not typo.exists()  # nothing was created or trained


def test_resume_point_refuses_a_folder_without_a_run(tmp_path):
    """The Python API (`train(cfg, resume=True)`) takes the same check, in `_train`, before the dataset."""
    from vla0.train.loop import resume_point

    with pytest.raises(UserError, match="holds no run to continue"):
        resume_point(tmp_path / "typo", resume=True, processes=1)
    assert resume_point(tmp_path / "typo", resume=False, processes=1) is None  # a new run


# -- item 8: the process count -------------------------------------------------------------
def test_resume_under_another_process_count_is_refused_naming_both(dataset, tiny_model_dir, tmp_path, capsys,
                                                                   no_weights):  # fmt: skip
    out = tmp_path / "run"
    out.mkdir()
    code = main(["train", *_train_flags(dataset, tiny_model_dir, out), "--print-config"])
    cfg = json.loads(capsys.readouterr().out)
    assert code == 0
    state = out / "checkpoints" / "step_000002" / "training_state"
    state.mkdir(parents=True)
    (state / "trainer_state.json").write_text(json.dumps({"step": 2}))
    (out / "run_config.json").write_text(json.dumps({**cfg, "processes": 2}))  # written by a 2-process launch
    # the real launch: accelerate's process count (1 here) against the run's
    code, err = _train(["--out", str(out), "--resume", "--steps", "4"], capsys)
    _one_line(code, err, "trained on 2 process(es), this launch has 1", "resume it with 2 process(es)")


def test_a_run_records_its_process_count_and_resumes_on_the_same(dataset, tiny_model_dir, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", *_train_flags(dataset, tiny_model_dir, out, steps=2)]) == 0
    assert json.loads((out / "run_config.json").read_text())["processes"] == 1
    assert main(["train", "--out", str(out), "--resume", "--steps", "4"]) == 0
    assert "resumed from" in capsys.readouterr().out
    assert json.loads((out / "run_config.json").read_text())["processes"] == 1
    assert (out / "checkpoints" / "last").resolve().name == "step_000004"


@pytest.mark.slow  # two gloo processes, then one (~60-100 s on 2 shared cores)
def test_a_two_process_run_is_not_resumed_by_one(dataset, tiny_model_dir, tmp_path):
    import socket

    out = tmp_path / "ddp"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    two = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
           "--master-port", str(port), "-m", "vla0.cli", "train", *_train_flags(dataset, tiny_model_dir, out)]  # fmt: skip
    r = subprocess.run(two, env=ENV, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    one = [sys.executable, "-m", "vla0.cli", "train", "--out", str(out), "--resume", "--steps", "4"]
    r = subprocess.run(one, env=ENV, capture_output=True, text=True, timeout=600)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert "trained on 2 process(es), this launch has 1" in r.stderr
    assert (out / "checkpoints" / "last").resolve().name == "step_000002"  # untouched
    assert json.loads((out / "run_config.json").read_text())["processes"] == 2


@pytest.mark.parametrize("case", ["file", "typo"])
def test_the_python_api_refuses_before_the_lock_makes_a_folder(dataset, tiny_model_dir, tmp_path, no_weights, case):
    """``vla0.train.loop.train`` itself, not only the command: a file as the run folder, or ``resume=True`` on a
    mistyped folder, is one UserError, and the lock never creates the folder."""
    from vla0.train.dataset import DataConfig
    from vla0.train.loop import RunConfig, TrainConfig, train

    out = tmp_path / ("afile" if case == "file" else "typo")
    if case == "file":
        out.write_text("notes")
    cfg = RunConfig(policy=make_policy_config(tiny_model_dir), data=DataConfig(dataset=str(dataset)),
                    train=TrainConfig(out=str(out), steps=2, batch_size=2, tensorboard=False))  # fmt: skip
    with pytest.raises(UserError, match="is a file, not a folder" if case == "file" else "holds no run to continue"):
        train(cfg, resume=case == "typo")
    assert out.read_text() == "notes" if case == "file" else not out.exists()


# -- issue 35, item 4: the resume rules are the library's ---------------------------------------
@pytest.fixture
def resumable(dataset, tiny_model_dir, tmp_path, capsys):
    """A run folder as a 1-process run killed after step 2 leaves it: run_config.json and a checkpoint's
    trainer state (no weights: nothing here gets as far as loading them)."""
    out = tmp_path / "run"
    out.mkdir()
    assert main(["train", *_train_flags(dataset, tiny_model_dir, out), "--print-config"]) == 0
    saved = json.loads(capsys.readouterr().out)
    state = out / "checkpoints" / "step_000002" / "training_state"
    state.mkdir(parents=True)
    (state / "trainer_state.json").write_text(json.dumps({"step": 2}))
    (out / "run_config.json").write_text(json.dumps({**saved, "processes": 1}))
    return out, saved


def _python_config(saved: dict, **train):
    """The run's configuration as a Python caller builds it, with ``train`` fields changed (and checked)."""
    from vla0.config import from_dict
    from vla0.train.config import RunConfig

    cfg = from_dict(RunConfig, json.loads(json.dumps(saved)))
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **train))


@pytest.mark.parametrize(
    "change, flags",
    [({"lr": 0.1}, ["--train.lr", "0.1"]), ({"batch_size": 4}, ["--batch-size", "4"]),
     ({"lr": 0.1, "grad_accum": 2, "steps": 8}, ["--train.lr", "0.1", "--train.grad-accum", "2", "--steps", "8"])],
    ids=["lr", "batch-size", "lr-and-grad-accum"],
)  # fmt: skip
def test_the_python_api_refuses_a_changed_config_with_the_commands_line(resumable, capsys, no_weights, change, flags):
    from vla0.train.loop import train

    out, saved = resumable
    before = (out / "run_config.json").read_text()
    code, err = _train(["--out", str(out), "--resume", *flags], capsys)
    _one_line(code, err, f"--resume continues {out} with its own configuration", "only the budget and cadence")
    with pytest.raises(UserError) as refused:
        train(_python_config(saved, **change), resume=True)
    assert f"vla0 train: error: {refused.value}\n" == err  # the same line, word for word
    assert (out / "run_config.json").read_text() == before  # refused before anything is written


def test_the_python_api_resumes_with_the_runs_config_and_the_new_budget(resumable, no_weights):
    """A change in RESUME_MAY_CHANGE (steps, log_every) is taken; a field train resolves, left empty by the
    caller (policy.model), is no change: the run's own value is trained with."""
    from vla0.train.loop import train
    from vla0.train.resume import RESUME_MAY_CHANGE

    out, saved = resumable
    assert {"train.steps", "train.log_every"} <= RESUME_MAY_CHANGE and "train.lr" not in RESUME_MAY_CHANGE
    cfg = _python_config(saved, steps=6, log_every=3)
    cfg.policy.model = ""
    with pytest.raises(AssertionError, match="weights were loaded"):  # past every check: the weights are next
        train(cfg, resume=True)
    written = json.loads((out / "run_config.json").read_text())
    assert (written["train"]["steps"], written["train"]["log_every"]) == (6, 3)
    assert written["train"]["lr"] == saved["train"]["lr"] and written["policy"]["model"] == saved["policy"]["model"]
    assert cfg.policy.model == ""  # the caller's config is left as it was


def test_the_resume_rules_are_importable_from_the_command_too(tmp_path):
    import vla0.cli.train
    import vla0.train.resume
    from vla0.train.config import RunConfig, TrainConfig

    assert vla0.cli.train.RESUME_MAY_CHANGE is vla0.train.resume.RESUME_MAY_CHANGE
    assert vla0.cli.train.RESOLVED_BY_TRAIN is vla0.train.resume.RESOLVED_BY_TRAIN
    cfg = RunConfig(train=TrainConfig(out=str(tmp_path / "checkpoints-only")))
    assert vla0.train.resume.resume_config(cfg) is cfg  # no run_config.json: nothing to compare with
