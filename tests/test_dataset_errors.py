"""Every mistake in a dataset argument or a damaged dataset gets one line naming the problem.

A table of (how the input is broken -> the expected message), checked through
``open_dataset`` (fast), and two through the ``vla0 train`` command line (exit 2, the
message, no traceback)."""

import json
import shutil
import subprocess
import sys

import pytest
from lerobot_utils import make_dataset

from vla0.errors import UserError
from vla0.train.dataset import DataConfig, open_dataset


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    root = tmp_path_factory.mktemp("errors") / "good"
    return make_dataset(root, episodes=2, length=5, cameras=("observation.images.front",), side=16)


def _truncate(rel):
    def damage(root):
        f = root / rel
        data = f.read_bytes()
        f.write_bytes(data[: len(data) // 2])

    return damage


def _set_info(**changes):
    def damage(root):
        info = json.loads((root / "meta" / "info.json").read_text())
        info.update(changes)
        (root / "meta" / "info.json").write_text(json.dumps(info))

    return damage


def _remove_data(root):
    shutil.rmtree(root / "data")


DATA_FILE = "data/chunk-000/file-000.parquet"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"

# (case, damage applied to a copy of a good dataset, expected message as a regex)
DAMAGED = [
    ("truncated data parquet", _truncate(DATA_FILE), rf"{DATA_FILE} is not a readable parquet file \(ArrowInvalid"),
    ("truncated episodes parquet", _truncate(EPISODES_FILE), rf"{EPISODES_FILE} is not a readable parquet file"),
    ("truncated tasks parquet", _truncate("meta/tasks.parquet"), r"meta/tasks\.parquet is not a readable parquet"),
    ("truncated info.json", _truncate("meta/info.json"), r"meta/info\.json is not valid JSON \(.*line \d+"),
    ("info.json not an object", lambda r: (r / "meta" / "info.json").write_text("[1, 2]"),
     r"meta/info\.json is not a LeRobot info file"),
    ("truncated stats.json", _truncate("meta/stats.json"), r"meta/stats\.json is not valid JSON"),
    ("no data files", _remove_data, r"has no data files \(data/\*\*/\*\.parquet\)"),
    ("format v2.0", _set_info(codebase_version="v2.0"),
     r"format v2\.0; vla0 reads v3\.0\. Convert it with lerobot's converter .*`lerobot/libero`"),
    ("info.json without features", lambda r: _drop_info_key(r, "features"),
     r"cannot open the LeRobot dataset \(folder .*\): \w+: .*features.*vla0 --debug"),
]  # fmt: skip


def _drop_info_key(root, key):
    info = json.loads((root / "meta" / "info.json").read_text())
    del info[key]
    (root / "meta" / "info.json").write_text(json.dumps(info))


@pytest.mark.parametrize("case, damage, message", DAMAGED, ids=[c for c, _, _ in DAMAGED])
def test_damaged_dataset_gets_one_line(good, tmp_path, case, damage, message):
    root = shutil.copytree(good, tmp_path / "ds")
    damage(root)
    with pytest.raises(UserError, match=message) as e:
        open_dataset(DataConfig(dataset=str(root)), None, horizon=2)
    assert "\n" not in str(e.value)


def test_mistyped_relative_folder_says_no_such_folder_first(good, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # runs/nope exists nowhere; as a hub id it cannot be fetched (offline)
    with pytest.raises(UserError) as e:
        open_dataset(DataConfig(dataset="runs/nope"), None, horizon=2)
    text = str(e.value)
    assert text.startswith("dataset 'runs/nope' not found: no such folder (and as a hub id it could not be fetched: ")
    assert "\n" not in text


def test_unfinished_demo_datasets_are_named_as_such(good, tmp_path):
    # `vla0 demos` builds OUT.partial and marks its record complete: false until it renames it to OUT
    (tmp_path / "demos.partial" / "dataset").mkdir(parents=True)
    with pytest.raises(UserError, match=r"dataset .*demos is not finished: `vla0 demos` was recording it in .*demos\.partial"):
        open_dataset(DataConfig(dataset=str(tmp_path / "demos")), None, horizon=2)
    root = shutil.copytree(good, tmp_path / "ds")
    (root / "meta" / "vla0_demos.json").write_text(json.dumps({"complete": False, "tasks": {}}))
    with pytest.raises(UserError, match=r"is unfinished \(complete: false in .*vla0_demos\.json\); rerun"):
        open_dataset(DataConfig(dataset=str(root)), None, horizon=2)


@pytest.mark.parametrize("version", ["v2.0", "v2.1"])
def test_lerobot_refusing_old_data_gives_the_conversion_message(good, tmp_path, version):
    # The path of a hub download, where no local check ran first: lerobot's own refusal (for v2.0 a
    # NotImplementedError asking to contact its maintainers) becomes the conversion advice.
    from vla0.train.dataset import load_lerobot

    root = shutil.copytree(good, tmp_path / "ds")
    _set_info(codebase_version=version)(root)
    with pytest.raises(UserError, match=r"older than v3\.0; vla0 reads v3\.0\. Convert it with lerobot's converter"):
        load_lerobot("someone/old-data", root, "someone/old-data", video_backend="pyav")


# (bad DataConfig fields -> message), rejected on construction, before any dataset or model is read
BAD_FIELDS = [
    ({"num_workers": -1}, r"--data\.num-workers must be >= 0, got -1"),
    ({"val_episodes": -2}, r"--data\.val-episodes must be >= 0, got -2"),
    ({"video_backend": "ffmpeg"}, r"--data\.video-backend must be one of pyav, torchcodec; got 'ffmpeg'"),
    ({"keys": "physical-intelligence/libero"}, r"--data\.keys must be one of auto, lerobot, lerobot/libero; got"),
]


@pytest.mark.parametrize("fields, message", BAD_FIELDS)
def test_bad_data_fields_are_refused_on_construction(fields, message):
    with pytest.raises(UserError, match=message):
        DataConfig(dataset="x", **fields)


def _train_args(data, model, out, *extra):
    return ["train", "--preset", "debug", "--dataset", str(data), "--model", str(model), "--out", str(out),
            "--steps", "1", "--train.tensorboard", "false", *extra]  # fmt: skip


def _train(data, model, out, *extra):
    return subprocess.run([sys.executable, "-m", "vla0.cli", *_train_args(data, model, out, *extra)],
                          capture_output=True, text=True, cwd=out.parent)  # fmt: skip


def test_cli_names_the_damaged_file(good, tiny_model_dir, tmp_path, capsys):
    from vla0.cli import main

    root = shutil.copytree(good, tmp_path / "ds")
    _truncate(DATA_FILE)(root)
    assert main(_train_args(root, tiny_model_dir, tmp_path / "run")) == 2
    err = capsys.readouterr().err
    assert f"vla0 train: error: {root / DATA_FILE} is not a readable parquet file" in err
    assert "Traceback" not in err


@pytest.mark.slow  # a second process start; the check itself is the fast test above
def test_cli_refuses_negative_workers_before_the_model_loads(good, tiny_model_dir, tmp_path):
    r = _train(good, tiny_model_dir, tmp_path / "run", "--data.num-workers", "-1")
    assert r.returncode == 2, r.stderr[-2000:]
    assert r.stderr.strip().splitlines()[-1] == "vla0 train: error: --data.num-workers must be >= 0, got -1"
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "run").exists()  # refused before the run folder or the model was touched
