"""The tiny-model builder (both vocabularies) and the config flags of the command line."""

import json

import numpy as np
import pytest
import torch
from conftest import make_policy_config, random_sample

from vla0.errors import UserError


def test_small_vocabulary_model_keeps_qwen_tokenization_rules(tiny_model_dir):
    from transformers import AutoModelForImageTextToText, AutoProcessor

    from vla0.model.vlm import VLA0Model
    from vla0.recipe.chat import ChatFormat
    from vla0.testing.tiny import count_parameters

    out = tiny_model_dir  # TinyModelConfig(vocab_size=512)
    proc = AutoProcessor.from_pretrained(out)
    tok = proc.tokenizer
    assert len(tok) <= 512
    text = "7 0 1000 42"
    assert [tok.decode([i]) for i in tok.encode(text, add_special_tokens=False)] == list(text)
    assert tok.eos_token == "<|im_end|>" and tok.pad_token == "<|endoftext|>"
    fmt = ChatFormat.from_processor(proc)
    assert fmt.end_of_turn_id == tok.convert_tokens_to_ids("<|im_end|>")
    vlm = AutoModelForImageTextToText.from_pretrained(out)
    assert vlm.get_input_embeddings().weight.shape[0] >= len(tok)
    assert count_parameters(out) == count_parameters(vlm) < 2_000_000
    model = VLA0Model.from_pretrained(str(out), make_policy_config(out))
    batch = model.collate([model.encode(random_sample(np.random.default_rng(0)))])
    loss = model.loss(batch)
    loss.backward()
    assert torch.isfinite(loss)


def test_tiny_config_rejects_bad_sizes():
    from vla0.testing.tiny import TinyModelConfig

    with pytest.raises(UserError, match="head size"):
        TinyModelConfig(hidden_size=64, num_heads=3)
    with pytest.raises(UserError, match="vocab_size"):
        TinyModelConfig(vocab_size=100)


def test_make_tiny_model_cli(tmp_path, capsys):
    from vla0.cli import main

    assert main(["make-tiny-model", str(tmp_path / "m"), "--hidden-size", "32", "--num-layers", "1",
                 "--vocab-size", "512"]) == 0  # fmt: skip
    assert "M parameters" in capsys.readouterr().out
    cfg = json.loads((tmp_path / "m" / "config.json").read_text())
    assert cfg["text_config"]["hidden_size"] == 32 and cfg["text_config"]["num_hidden_layers"] == 1
    assert cfg["model_type"] == "qwen2_5_vl"  # the default family
    assert main(["make-tiny-model", str(tmp_path / "s"), "--family", "smolvlm", "--num-layers", "1"]) == 0
    assert "tiny SmolVLM2" in capsys.readouterr().out
    cfg = json.loads((tmp_path / "s" / "config.json").read_text())
    assert cfg["model_type"] == "smolvlm" and cfg["text_config"]["num_hidden_layers"] == 1
    with pytest.raises(SystemExit):  # argparse: not a family
        main(["make-tiny-model", str(tmp_path / "x"), "--family", "llava"])
    assert "invalid choice: 'llava'" in capsys.readouterr().err


def test_config_flags_override_presets_and_validate():
    import argparse

    from vla0.cli.flags import add_config_flags, apply_flags
    from vla0.train.config import RunConfig, libero_run

    p = argparse.ArgumentParser()
    add_config_flags(p, RunConfig)
    args = p.parse_args(["--policy.images.size", "112", "--train.lr=1e-4", "--policy.masking.enabled", "false",
                         "--train.betas", "0.9,0.95", "--train.steps", "none"])  # fmt: skip
    cfg = apply_flags(libero_run(), args)
    assert cfg.policy.images.size == 112 and cfg.train.lr == 1e-4 and cfg.policy.masking.enabled is False
    assert cfg.train.betas == [0.9, 0.95] and cfg.train.steps is None
    assert cfg.policy.action.bins == 1000 and cfg.train.epochs == 24  # untouched preset values
    with pytest.raises(UserError, match="max_fraction must be in"):
        apply_flags(libero_run(), p.parse_args(["--policy.masking.max_fraction", "1.5"]))
    with pytest.raises(UserError, match="true or false"):
        apply_flags(libero_run(), p.parse_args(["--policy.images.tile", "maybe"]))


def test_train_print_config_shows_the_paper_recipe(capsys):
    from vla0.cli import main

    assert main(["train", "--preset", "libero", "--print-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["policy"]["model"] == "Qwen/Qwen2.5-VL-3B-Instruct"
    assert cfg["policy"]["action"]["horizon"] == 8 and cfg["policy"]["action"]["bins"] == 1000
    assert cfg["policy"]["images"]["size"] == 224 and cfg["policy"]["images"]["tile"] is True
    assert cfg["policy"]["masking"]["max_fraction"] == 0.4 and cfg["train"]["lr"] == 5e-6
    assert cfg["data"]["dataset"] == "lerobot/libero"
