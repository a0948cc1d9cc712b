"""`vla0 train` flags, checked before any model or dataset is loaded: bad values are one line,
and `--resume` takes the run's own configuration (only the budget and cadence may change)."""

import dataclasses
import json

import pytest

from vla0.cli import main


def _run(argv, capsys):
    code = main(["train", *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--train.lr", "-1"], "--train.lr must be > 0, got -1"),
        (["--train.lr", "0"], "--train.lr must be > 0, got 0"),
        (["--train.keep-last", "-1"], "--train.keep-last must be >= 0, got -1"),
        (["--steps", "5", "--epochs", "2"], "give --steps or --epochs, not both"),
        (["--train.steps", "5", "--train.epochs", "2"], "give --steps or --epochs, not both"),
        (["--train.warmup-steps", "-3"], "--train.warmup-steps must be >= 0, got -3"),
        (["--train.val-samples", "0"], "--train.val-samples must be >= 1, got 0"),
        (["--train.val-every", "-1"], "--train.val-every must be >= 0"),
        (["--train.lora-rank", "-4"], "--train.lora-rank must be >= 0"),
        (["--train.betas", "0.9"], "--train.betas must be two numbers in [0, 1)"),
        (["--train.fsdp", "true"], "--train.fsdp true needs GPUs"),
    ],
)
def test_bad_train_flags_are_one_line_before_anything_loads(argv, message, capsys, tmp_path):
    # The dataset and model do not exist: a flag not refused up front would fail on those instead.
    code, _, err = _run(["--dataset", str(tmp_path / "no-data"), "--model", str(tmp_path / "no-model"),
                         "--out", str(tmp_path / "run"), *argv], capsys)  # fmt: skip
    assert code == 2, err
    assert err.startswith("vla0 train: error: ") and message in err and err.count("\n") == 1
    assert "Traceback" not in err


def test_steps_or_epochs_replaces_the_presets_budget(capsys, tmp_path):
    code, out, _ = _run(["--preset", "libero", "--steps", "7", "--print-config"], capsys)
    assert code == 0 and json.loads(out)["train"]["steps"] == 7 and json.loads(out)["train"]["epochs"] is None
    code, out, _ = _run(["--preset", "libero", "--train.steps", "7", "--print-config"], capsys)
    assert code == 0 and json.loads(out)["train"]["epochs"] is None
    code, out, _ = _run(["--epochs", "2", "--print-config"], capsys)  # debug preset: steps 20
    assert code == 0 and json.loads(out)["train"]["epochs"] == 2 and json.loads(out)["train"]["steps"] is None


@pytest.fixture
def run_folder(tmp_path, capsys):
    """A run folder as `vla0 train` leaves it: run_config.json with the fields train resolves."""
    out = tmp_path / "run"
    code, text, _ = _run(["--dataset", "data/four_d", "--model", "models/tiny", "--out", str(out), "--steps", "6",
                          "--batch-size", "2", "--train.log-every", "1", "--print-config"], capsys)  # fmt: skip
    assert code == 0
    cfg = json.loads(text)
    cfg["policy"]["images"]["cameras"] = ["observation.images.front"]
    cfg["policy"]["images"]["camera_shape"] = [32, 32]
    cfg["policy"]["action"]["low"], cfg["policy"]["action"]["high"] = [0.0] * 4, [1.0] * 4
    out.mkdir()
    (out / "run_config.json").write_text(json.dumps(cfg))
    return out, cfg


def test_resume_alone_takes_the_runs_configuration(run_folder, capsys):
    out, saved = run_folder
    code, text, err = _run(["--out", str(out), "--resume", "--print-config"], capsys)
    assert code == 0, err
    assert json.loads(text) == saved
    # budget and cadence may change
    code, text, err = _run(["--out", str(out), "--resume", "--steps", "40", "--train.log-every", "5",
                            "--save-every", "3", "--train.keep-last", "1", "--print-config"], capsys)  # fmt: skip
    assert code == 0, err
    got = json.loads(text)
    assert (got["train"]["steps"], got["train"]["log_every"], got["train"]["save_every"]) == (40, 5, 3)
    assert {k: v for k, v in got["policy"].items()} == saved["policy"] and got["data"] == saved["data"]
    # the same flags as the original command are no change; neither is a preset whose values match
    code, _, err = _run(["--out", str(out), "--resume", "--preset", "debug", "--dataset", "data/four_d",
                         "--model", "models/tiny", "--batch-size", "2", "--print-config"], capsys)  # fmt: skip
    assert code == 0, err


@pytest.mark.parametrize(
    "argv, fields",
    [
        (["--dataset", "data/five_d"], ["data.dataset ('data/four_d' -> 'data/five_d')"]),
        (["--batch-size", "4", "--train.lr", "0.1"], ["train.batch_size (2 -> 4)", "train.lr (0.001 -> 0.1)"]),
        (["--policy.action.horizon", "8"], ["policy.action.horizon (4 -> 8)"]),
        (["--cameras", "observation.images.wrist"], ["policy.images.cameras"]),
        (["--preset", "libero"], ["policy.model", "train.batch_size (2 -> 8)", "policy.action.bins (100 -> 1000)"]),
        (["--preset", "debug"], ["train.batch_size (2 -> 4)"]),  # the run was trained with --batch-size 2
    ],
)
def test_resume_refuses_flags_that_change_the_run(run_folder, capsys, argv, fields):
    out, _ = run_folder
    code, _, err = _run(["--out", str(out), "--resume", *argv, "--print-config"], capsys)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "--resume continues" in err
    for f in fields:
        assert f in err


def test_resume_without_a_run_config_is_refused(tmp_path, capsys):
    """A folder without run_config.json is a mistyped --out, not a new run (nor a "no dataset given")."""
    code, text, err = _run(["--out", str(tmp_path / "new"), "--resume", "--batch-size", "3", "--print-config"], capsys)
    assert code == 2 and text == "" and err.count("\n") == 1
    new = tmp_path / "new"
    assert f"--resume: {new} holds no run to continue ({new / 'run_config.json'} does not exist)" in err


@pytest.mark.parametrize("bins", ["1", "9", "0", "-5", "100001"])
def test_bins_that_cannot_be_meant_are_refused_naming_the_papers_range(bins, capsys, tmp_path):
    code, _, err = _run(["--dataset", str(tmp_path / "no-data"), "--out", str(tmp_path / "run"),
                         "--policy.action.bins", bins], capsys)  # fmt: skip
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert "action bins B must be 10..100000" in err and f"got {bins}" in err
    assert "B = 1000" in err and "250 and 4000" in err


@pytest.mark.parametrize("bins", [10, 100, 250, 4000, 100000])
def test_bins_in_range_are_taken(bins, capsys):
    code, text, err = _run(["--policy.action.bins", str(bins), "--print-config"], capsys)
    assert code == 0, err
    assert json.loads(text)["policy"]["action"]["bins"] == bins


def test_run_config_round_trips():
    from vla0.config import from_dict
    from vla0.train.config import RunConfig, libero_run

    cfg = libero_run()
    assert from_dict(RunConfig, json.loads(json.dumps(dataclasses.asdict(cfg)))) == cfg
