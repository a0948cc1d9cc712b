"""Hostile cases: what a reviewer tried as a new user of the command line and the Python API. Each
row is an input and the one line it must give (a substring of it), where it used to give a
traceback from deep inside a library, a silently wrong result, or a folder overwritten."""

import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import random_sample
from lerobot_utils import make_dataset

from vla0.errors import UserError


@pytest.fixture(scope="module")
def checkpoint(tiny_model, tmp_path_factory):
    folder = tmp_path_factory.mktemp("hostile") / "ckpt"
    tiny_model.save_pretrained(folder)
    return folder


# -- what each row's folder holds before the command ----------------------------------------
def _a_file(d):
    (d / "afile").write_text("not a folder")


def _a_trained_checkpoint(d):
    (d / "trained").mkdir()
    (d / "trained" / "vla0_config.json").write_text('{"trained": true}')


def _truncated_weights(d):
    path = d / "ckpt" / "model.safetensors"
    path.write_bytes(path.read_bytes()[:-10])


def _another_model_type(d):  # a Qwen2.5-VL's weights, its config.json edited to another VLM family
    path = d / "ckpt" / "config.json"
    path.write_text(path.read_text().replace('"model_type": "qwen2_5_vl"', '"model_type": "qwen2_vl"', 1))


MW = ["eval", "metaworld", "--policy", "zero", "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "1",
      "--image-size", "16"]  # fmt: skip


def _metaworld_run(d, name="s0", *flags):
    from vla0.cli import main

    assert main([*MW, "--out", str(d / name), *flags]) == 0


def _two_shards_of_other_seed_starts(d):
    _metaworld_run(d, "s0")
    _metaworld_run(d, "s1", "--seed-start", "20000")


def _nothing_at(*names):
    def check(d):
        for name in names:
            assert not (d / name).exists(), f"{name} was created by a refused command"

    return check


def _kept_checkpoint(d):
    assert [p.name for p in (d / "trained").iterdir()] == ["vla0_config.json"]
    assert (d / "trained" / "vla0_config.json").read_text() == '{"trained": true}'


def _row(name, argv, line, setup=None, after=None):
    return pytest.param(argv, line, setup, after, id=name)


TRAIN = ["train", "--preset", "debug", "--print-config"]  # the config is built and checked, nothing trains
CLI = [
    # silent wrong results
    _row("metaworld task given twice", [*MW[:5], "reach-v3,reach-v3", *MW[6:], "--out", "{d}/e"],
         "Meta-World task(s) reach-v3 given twice: name each task once", after=_nothing_at("e")),
    _row("lr inf", [*TRAIN, "--train.lr", "inf"], "--train.lr must be a finite number, got inf"),
    _row("make-tiny-model into a trained checkpoint", ["make-tiny-model", "{d}/trained"],
         "trained is not empty: make-tiny-model writes only into a new or empty folder", _a_trained_checkpoint,
         _kept_checkpoint),
    _row("merge shards of other seed starts", ["eval", "merge", "{d}/s0", "{d}/s1", "--out", "{d}/all"],
         "was run with other settings than {d}/s0: seed_start was 10000, now 20000", _two_shards_of_other_seed_starts,
         _nothing_at("all")),
    _row("resume with another seed start", [*MW, "--out", "{d}/s0", "--seed-start", "20000"],
         "holds episodes made by another run: seed_start was 10000, now 20000", _metaworld_run),
    # tracebacks where one line belongs
    _row("negative seed start", [*MW, "--seed-start", "-5", "--out", "{d}/e"],
         "--seed-start: Meta-World seeds are 0..4294967295, got -5", after=_nothing_at("e")),
    _row("negative image size with video", [*MW[:-2], "--image-size", "-5", "--video", "--out", "{d}/e"],
         "--image-size must be a whole number of pixels >= 16, got -5", after=_nothing_at("e")),
    _row("weight decay nan", [*TRAIN, "--train.weight-decay", "nan"], "--train.weight-decay must be a finite number, got nan"),
    _row("epochs nan", [*TRAIN, "--epochs", "nan"], "--train.epochs must be a finite number, got nan"),
    _row("epochs inf", [*TRAIN, "--epochs", "inf"], "--train.epochs must be a finite number, got inf"),
    _row("hue beyond torchvision's", [*TRAIN, "--policy.images.hue", "0.9"], "images.hue (the jitter's hue shift"),
    _row("negative brightness", [*TRAIN, "--policy.images.brightness", "-1"],
         "images.brightness must be in [0, 1] (the jitter's factor is drawn from [1 - x, 1 + x]), got -1.0"),
    _row("act_k nan", [*TRAIN, "--policy.ensemble.act-k", "nan"], "act_k must be a finite number >= 0"),
    _row("make-tiny-model onto a file", ["make-tiny-model", "{d}/afile"],
         "afile is a file, not a folder: give a new folder for the tiny model", _a_file),
    # confusing
    _row("libero tasks ','", ["eval", "libero", "--policy", "zero", "--suites", "libero_goal", "--tasks", ",",
                              "--out", "{d}/l"], "--tasks ',' names no task", after=_nothing_at("l")),
    _row("libero demos tasks ','", ["demos", "libero", "--suite", "libero_goal", "--tasks", ",", "--episodes", "1",
                                    "--out", "{d}/dl"], "--tasks ',' names no task", after=_nothing_at("dl", "dl.partial")),
    _row("cuda without a GPU", ["eval", "libero", "--policy", "{d}/ckpt", "--suites", "libero_goal", "--tasks", "0",
                                "--device", "cuda", "--out", "{d}/l"],
         "--device cuda: no CUDA GPU is available here (give --device cpu)", after=_nothing_at("l")),
    _row("image size 0", [*MW[:-2], "--image-size", "0", "--out", "{d}/e"],
         "--image-size must be a whole number of pixels >= 16, got 0", after=_nothing_at("e")),
    _row("execute steps beyond the horizon", [*TRAIN, "--policy.ensemble.execute-steps", "9"],
         "ensemble.execute_steps 9 is more than the 4 actions a call predicts (action.horizon)"),
    _row("demos on the evaluation seeds", ["demos", "metaworld", "--tasks", "reach-v3", "--episodes", "1",
                                           "--seed-start", "10000", "--image-size", "16", "--out", "{d}/demos"],
         "--seed-start must be in 0..9999 for 1 episodes: seeds from 10000 up are the evaluation's",
         after=_nothing_at("demos", "demos.partial")),
    _row("export of truncated weights", ["export", "lerobot", "{d}/ckpt", "--out", "{d}/lr"],
         "model.safetensors is not a readable safetensors file", _truncated_weights, _nothing_at("lr")),
    _row("model_type of another family", ["eval", "libero", "--policy", "{d}/ckpt", "--suites", "libero_goal",
                                          "--tasks", "0", "--out", "{d}/l"],
         "model_type 'qwen2_vl' is transformers' Qwen2VLForConditionalGeneration, but its weights were saved from "
         "Qwen2_5_VLForConditionalGeneration", _another_model_type),
]  # fmt: skip


@pytest.mark.parametrize("argv, line, setup, after", CLI)
def test_the_cli_answers_a_hostile_input_with_one_line(checkpoint, tmp_path, monkeypatch, capsys, argv, line, setup,
                                                       after):  # fmt: skip
    from vla0.cli import main

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # the same on a machine with a GPU
    shutil.copytree(checkpoint, tmp_path / "ckpt")
    if setup is not None:
        setup(tmp_path)
    capsys.readouterr()
    assert main([a.replace("{d}", str(tmp_path)) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    line = line.replace("{d}", str(tmp_path))
    assert len(err) == 1 and ": error: " in err[0] and line in err[0], err
    if after is not None:
        after(tmp_path)


# -- the Python API ---------------------------------------------------------------------------
def _from_pretrained_on_cuda(policy, obs, folder):
    from vla0.policy import Policy

    return Policy.from_pretrained(folder, device="cuda")


def _train_config(**values):
    def build(policy, obs, folder):
        from vla0.train.config import TrainConfig

        return TrainConfig(**values)

    return build


API = [
    ("predict_chunk steps a string", lambda p, obs, _: p.predict_chunk(obs, steps="2"),
     "steps must be a whole number in 1..4 (the horizon), got '2'"),
    ("predict_chunks of no observations", lambda p, obs, _: p.predict_chunks([]),
     "predict_chunks takes a list of one or more observations, got an empty list"),
    ("with_ensemble act_k nan", lambda p, obs, _: p.with_ensemble(mode="act", act_k=float("nan")),
     "act_k must be a finite number >= 0"),
    ("from_pretrained on cuda without a GPU", _from_pretrained_on_cuda,
     "device cuda: no CUDA GPU is available here"),
    ("TrainConfig max_grad_norm inf", _train_config(max_grad_norm=float("inf")),
     "--train.max-grad-norm must be a finite number, got inf"),
]  # fmt: skip


@pytest.mark.parametrize("call, line", [a[1:] for a in API], ids=[a[0] for a in API])
def test_the_api_answers_a_hostile_input_with_one_line(tiny_model, checkpoint, monkeypatch, call, line):
    from vla0.policy import Policy

    policy = Policy(tiny_model)
    obs = random_sample(np.random.default_rng(0), with_actions=False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(UserError) as e:
        call(policy, obs, checkpoint)
    assert line in str(e.value) and "\n" not in str(e.value)


def test_an_old_module_name_runs_with_python_m():
    done = subprocess.run([sys.executable, "-m", "vla0.commands.eval_libero", "--help"], capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0 and "usage: vla0 eval" in done.stdout, done.stderr
    assert done.stderr.strip() == ("python -m vla0.commands.eval_libero: now python -m vla0.cli.eval_libero; the old "
                                   "name goes in vla0 0.3")  # fmt: skip


def test_a_non_finite_loss_stops_training_before_it_is_saved(tiny_model_dir, tmp_path, monkeypatch, capsys):
    from vla0.cli import main
    from vla0.model.vlm import SupervisedLoss

    data = make_dataset(tmp_path / "data", episodes=2, length=8)
    real, calls = SupervisedLoss.forward, []

    def forward(self, *args, **kwargs):  # the second step's loss is NaN, as after a too large lr
        calls.append(1)
        loss = real(self, *args, **kwargs)
        return loss * float("nan") if len(calls) == 2 else loss

    monkeypatch.setattr(SupervisedLoss, "forward", forward)
    out = tmp_path / "run"
    argv = ["train", "--preset", "debug", "--dataset", str(data), "--model", str(tiny_model_dir), "--out", str(out),
            "--steps", "4", "--batch-size", "2", "--save-every", "1", "--train.log-every", "1",
            "--train.tensorboard", "false"]  # fmt: skip
    capsys.readouterr()
    assert main(argv) == 2
    err = [x for x in capsys.readouterr().err.splitlines() if ": error: " in x]
    assert len(err) == 1 and "the training loss is nan at step 2: training stopped" in err[0], err
    checkpoints = out / "checkpoints"
    assert f"the last checkpoint {checkpoints / 'step_000001'}" in err[0]
    assert sorted(p.name for p in checkpoints.iterdir() if p.name.startswith("step_")) == ["step_000001"]
    assert (checkpoints / "last").resolve().name == "step_000001"
    logged = [json.loads(x)["loss"] for x in (out / "metrics.jsonl").read_text().splitlines() if '"loss"' in x]
    assert len(logged) == 1 and math.isfinite(logged[0])
