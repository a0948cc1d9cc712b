"""vla0.model.families: one entry per VLM family (size rule, vision ids, body and head, tiny builder), the
lookup from real processors and models, no import cycle among the family files, and presets that
`vla0 train` fits to the family of the `--model` it is given."""

import ast
import copy
import json
from pathlib import Path

import pytest
import torch
from lerobot_utils import make_dataset

from vla0.cli import main
from vla0.errors import UserError

SRC = Path(__file__).resolve().parents[1] / "src" / "vla0"


@pytest.fixture(scope="module")
def qwen3_vl_dir(tmp_path_factory):
    from vla0.testing.tiny import TinyModelConfig, make_tiny_model

    return make_tiny_model(tmp_path_factory.mktemp("tiny-qwen3"), TinyModelConfig(family="qwen3_vl", vocab_size=512))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "two_cams", episodes=2, length=8)


def _load(folder):
    from vla0.model.vlm import load_vlm

    return load_vlm(str(folder))


@pytest.mark.parametrize("fixture, name, multiple, tiles, vision_ids",
                         [("tiny_model_dir", "qwen2_5_vl", 28, True, True), ("qwen3_vl_dir", "qwen3_vl", 32, True, True),
                          ("smolvlm_model_dir", "smolvlm", 16, False, False)])  # fmt: skip
def test_each_family_is_found_from_its_processor_and_model(request, fixture, name, multiple, tiles, vision_ids):
    from vla0.model.families import body_and_head, family_named, family_of, family_of_model

    vlm, processor = _load(request.getfixturevalue(fixture))
    family = family_of(processor)
    assert family is family_named(name) is family_of_model(vlm)
    assert family.images.tiles is tiles and family.has_vision_ids(processor) is vision_ids
    assert family.images.fit_size(processor, 1) == multiple and family.images.fit_size(processor, multiple) == multiple
    assert family.images.fit_size(processor, multiple + 1) == 2 * multiple
    core, body, head = body_and_head(vlm)
    assert core is vlm and body is vlm.model and head is vlm.lm_head and isinstance(head, torch.nn.Linear)
    module, function = family.tiny.split(":")
    assert callable(getattr(__import__(module, fromlist=[function]), function))


def test_an_unlisted_processor_class_gets_its_image_processors_rule_and_its_templates_vision_ids(tiny_model_dir):
    from transformers import AutoProcessor

    from vla0.model.families import PIXEL_BUDGET, family_of, pin_image_size

    processor = AutoProcessor.from_pretrained(tiny_model_dir)

    class OtherVLProcessor(type(processor)):  # another family built on Qwen2-VL's image processor
        pass

    other = copy.copy(processor)
    other.__class__ = OtherVLProcessor
    family = family_of(other)
    assert family.images is PIXEL_BUDGET and family.vision_ids is None and family.tiny is None
    assert family.has_vision_ids(other)  # its template has add_vision_id
    other.chat_template = other.chat_template.replace("add_vision_id", "no_such_flag")
    assert not family.has_vision_ids(other)
    pin_image_size(other, 56, 112)  # the Qwen2-VL rule: the pixel budget
    size = other.image_processor.size
    assert (size["shortest_edge"], size["longest_edge"]) == (56 * 112, 56 * 112)
    assert family_of(other.tokenizer) is None  # not a vision-language processor
    with pytest.raises(UserError, match="has no image processor: vla0 needs a vision-language processor"):
        pin_image_size(other.tokenizer, 56, 56)


def _imports(path: Path) -> set[str]:
    """Every vla0 module a file imports, at its top or inside a function (lazy imports count)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("vla0"):
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("vla0")}
    return out


def test_no_family_file_imports_a_file_that_imports_it_back():
    files = {".".join(("vla0", *p.relative_to(SRC).with_suffix("").parts)): p for p in SRC.rglob("*.py")}
    graph = {name: {m for m in _imports(p) if m in files} for name, p in files.items()}

    def reaches(start, goal, seen=()):
        return any(n == goal or (n not in seen and reaches(n, goal, (*seen, n))) for n in graph[start])

    for name in ("vla0.model.families", "vla0.testing.tiny", "vla0.testing.tiny_common", "vla0.testing.tiny_smolvlm",
                 "vla0.testing.tiny_qwen3_vl", "vla0.model.decode_device"):  # fmt: skip
        assert not reaches(name, name), f"{name} is in an import cycle"
    assert graph["vla0.model.families"] == {"vla0.errors"}  # the table knows no model code: everything may import it
    assert "vla0.testing.tiny" not in graph["vla0.testing.tiny_smolvlm"] | graph["vla0.testing.tiny_qwen3_vl"] | graph["vla0.testing.tiny_common"]


def _print_config(argv, capsys):
    code = main(["train", *argv, "--print-config"])
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)["policy"], err


def test_presets_fit_the_family_of_the_model(tiny_model_dir, qwen3_vl_dir, smolvlm_model_dir, capsys):
    from vla0.train.config import debug_run, libero_run

    policy, err = _print_config(["--model", str(tiny_model_dir)], capsys)  # Qwen2.5-VL: the preset as it is
    assert (policy["images"]["tile"], policy["images"]["size"]) == (True, 56) and err == ""
    assert policy == {**debug_run().policy.to_dict(), "model": str(tiny_model_dir)}
    policy, err = _print_config(["--preset", "libero", "--model", str(tiny_model_dir)], capsys)
    assert policy == {**libero_run().policy.to_dict(), "model": str(tiny_model_dir)} and err == ""
    policy, err = _print_config(["--model", str(qwen3_vl_dir)], capsys)  # 56 is no multiple of 32
    assert (policy["images"]["tile"], policy["images"]["size"]) == (True, 64)
    assert err == "preset debug for a qwen3_vl model: policy.images.size 64 (the family's rules)\n"
    policy, err = _print_config(["--preset", "libero", "--model", str(smolvlm_model_dir)], capsys)
    images, prompt = policy["images"], policy["prompt"]
    assert (images["tile"], images["size"], prompt["add_vision_id"]) == (False, 224, False)
    assert err == ("preset libero for a smolvlm model: policy.images.tile false, policy.prompt.add_vision_id false "
                   "(the family's rules)\n")  # fmt: skip
    # what the user sets is kept as given (checked when the model loads); the rest is still fitted
    policy, err = _print_config(["--model", str(smolvlm_model_dir), "--policy.images.size", "56"], capsys)
    assert (policy["images"]["tile"], policy["images"]["size"]) == (False, 56)
    assert err == "preset debug for a smolvlm model: policy.images.tile false (the family's rules)\n"
    policy, err = _print_config(["--model", str(smolvlm_model_dir), "--policy.images.tile", "true",
                                 "--policy.images.size", "32"], capsys)  # fmt: skip
    assert (policy["images"]["tile"], policy["images"]["size"]) == (True, 32) and err == ""
    # a model that cannot be read here: the preset as it is (loading it says why)
    policy, err = _print_config(["--model", "./no/such/model"], capsys)
    assert (policy["images"]["tile"], policy["images"]["size"]) == (True, 56) and err == ""


def _train(data, model, out, *extra):
    return ["train", "--preset", "debug", "--dataset", str(data), "--model", str(model), "--out", str(out),
            "--steps", "2", "--batch-size", "2", "--save-every", "2", "--train.log-every", "1", "--train.threads", "1",
            "--train.tensorboard", "false", *extra]  # fmt: skip


def test_debug_preset_trains_smolvlm_and_says_what_it_chose(data, smolvlm_model_dir, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(_train(data, smolvlm_model_dir, out)) == 0
    err = capsys.readouterr().err
    line = "preset debug for a smolvlm model: policy.images.tile false, policy.images.size 64 (the family's rules)"
    assert line in err
    saved = json.loads((out / "run_config.json").read_text())["policy"]
    assert (saved["images"]["tile"], saved["images"]["size"]) == (False, 64)
    ckpt = json.loads((out / "checkpoints" / "last" / "vla0_config.json").read_text())
    assert (ckpt["images"]["tile"], ckpt["images"]["size"]) == (False, 64)
    # the same preset and model on --resume: the fitted values are no change
    assert main(["train", "--out", str(out), "--resume", "--preset", "debug", "--model", str(smolvlm_model_dir),
                 "--dataset", str(data), "--batch-size", "2", "--print-config"]) == 0  # fmt: skip
    assert json.loads(capsys.readouterr().out)["policy"]["images"]["size"] == 64


@pytest.mark.parametrize("extra, message", [
    (("--policy.images.tile", "true"), "cannot be pinned: set policy.images.tile false"),
    (("--policy.images.size", "56"), "image size 56 does not fit SmolVLMProcessor: it must be a multiple of 16"),
])  # fmt: skip
def test_an_explicit_value_the_family_cannot_take_is_one_line(data, smolvlm_model_dir, tmp_path, capsys, extra,
                                                              message):  # fmt: skip
    assert main(_train(data, smolvlm_model_dir, tmp_path / "run", *extra)) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("vla0 train: error: ")]
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in err
