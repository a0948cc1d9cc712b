"""Bad input is one clear line (UserError) naming the problem: images, tokenizers, checkpoints,
configs, prompts, ensembling. Each table row is an input and the message it must give."""

import copy
import json
import shutil

import numpy as np
import pytest
import torch
from conftest import make_policy_config, random_sample
from PIL import Image

from vla0.errors import UserError
from vla0.recipe.images import ImageConfig, _to_tensor, prepare_images

# -- images ------------------------------------------------------------------------------
GOOD_IMAGES = {
    "uint8 HWC numpy": np.full((8, 10, 3), 127, np.uint8),
    "uint8 HWC torch": torch.full((8, 10, 3), 127, dtype=torch.uint8),
    "uint8 CHW torch": torch.full((3, 8, 10), 127, dtype=torch.uint8),
    "PIL RGB": Image.fromarray(np.full((8, 10, 3), 127, np.uint8)),
    "float32 CHW torch in [0, 1] (LeRobot)": torch.full((3, 8, 10), 127 / 255),
    "float32 HWC numpy in [0, 1]": np.full((8, 10, 3), 127 / 255, np.float32),
    "float64 CHW numpy in [0, 1]": np.full((3, 8, 10), 127 / 255),
}


@pytest.mark.parametrize("img", GOOD_IMAGES.values(), ids=GOOD_IMAGES.keys())
def test_accepted_images_keep_their_brightness(img):
    t = _to_tensor(img, "cam")
    assert t.dtype == torch.uint8 and t.shape == (3, 8, 10)
    assert t.float().mean().item() == 127  # the old code made 0-255 floats 255 (almost white)
    assert _to_tensor(np.full((8, 10, 3), 1.0004, np.float32), "cam").float().mean().item() == 255  # tolerance


BAD_IMAGES = [
    ("float32 holding 0-255", np.full((8, 8, 3), 127.0, np.float32), r"float images must hold values in \[0, 1\], got 127"),
    ("int64 0-255", np.full((8, 8, 3), 127, np.int64), "must be uint8 .0-255. or float .0-1., got int64"),
    ("torch int64", torch.full((3, 8, 8), 127, dtype=torch.int64), "got int64"),
    ("uint16", np.zeros((8, 8, 3), np.uint16), "got int64"),  # numpy uint16 has no torch twin
    ("bool", np.zeros((8, 8, 3), bool), "got bool"),
    ("negative float", np.full((8, 8, 3), -0.5, np.float32), r"got -0.5\.\.-0.5"),
    ("NaN", np.full((8, 8, 3), np.nan, np.float32), "NaN or infinite"),
    ("inf", torch.full((3, 8, 8), float("inf")), "NaN or infinite"),
    ("0x0", np.zeros((0, 0, 3), np.uint8), r"empty \(shape \(0, 0, 3\)\)"),
    ("one channel", np.zeros((8, 8, 1), np.uint8), r"3 colour channels .* got shape \(8, 8, 1\)"),
    ("RGBA", np.zeros((8, 8, 4), np.uint8), "3 colour channels"),
    ("grey HxW", np.zeros((8, 8), np.uint8), r"3 dimensions .* got shape \(8, 8\)"),
    ("batched", np.zeros((1, 8, 8, 3), np.uint8), "3 dimensions"),
    ("strings", np.array([["a"]]), "not an image array"),
]


@pytest.mark.parametrize("img, message", [(i, m) for _, i, m in BAD_IMAGES], ids=[n for n, _, _ in BAD_IMAGES])
def test_bad_images_are_one_line_naming_the_camera(img, message):
    cfg = ImageConfig(cameras=["wrist"], size=8, tile=False)
    with pytest.raises(UserError, match=message) as e:
        prepare_images({"wrist": img}, cfg, train=False)
    assert str(e.value).startswith("camera 'wrist': ") and "\n" not in str(e.value)


def test_lerobot_float_frame_and_uint8_frame_give_the_same_image():
    rng = np.random.default_rng(0)
    u8 = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    as_float = torch.from_numpy(u8).permute(2, 0, 1).float() / 255  # what LeRobot hands a policy
    cfg = ImageConfig(cameras=["c"], size=16, crop_scale=1.0, tile=False)
    a, b = prepare_images({"c": u8}, cfg, False), prepare_images({"c": as_float}, cfg, False)
    assert np.array_equal(np.asarray(a[0]), np.asarray(b[0]))


# -- tokenizers --------------------------------------------------------------------------
def gpt2_style_tokenizer():
    """A byte-level BPE with GPT-2's pre-tokenisation (' 345' stays one piece), trained here."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    from vla0.testing.tiny import QWEN2_VL_CHAT_TEMPLATE, QWEN_SPECIAL_TOKENS

    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    rng = np.random.default_rng(0)
    corpus = [" ".join(str(v) for v in rng.integers(0, 1001, 40)) for _ in range(300)] + ["Picture SYS S I"]
    bpe.train_from_iterator(corpus, trainers.BpeTrainer(vocab_size=600, show_progress=False,
                                                        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                                        special_tokens=QWEN_SPECIAL_TOKENS))  # fmt: skip
    tok = PreTrainedTokenizerFast(tokenizer_object=bpe, eos_token="<|im_end|>", pad_token="<|endoftext|>")
    tok.chat_template = QWEN2_VL_CHAT_TEMPLATE
    return tok


def test_tokenizer_that_merges_digits_is_refused_by_name():
    from vla0.recipe.chat import ChatFormat

    tok = gpt2_style_tokenizer()
    assert len(tok.encode(" 345", add_special_tokens=False)) < 4  # merged: the text constrained decoding cannot write
    assert all(len(tok.encode(c, add_special_tokens=False)) == 1 for c in "0123456789 ?")  # the old probe passes
    with pytest.raises(UserError, match="needs a tokenizer with single-digit pre-tokenisation, e.g. Qwen2's"):
        ChatFormat.from_processor(tok)


def test_qwen_tokenizer_passes_the_action_text_check(tokenizer):
    from vla0.recipe.chat import ChatFormat

    fmt = ChatFormat.from_processor(tokenizer)
    text = "0 12 345 1000 7"
    assert tokenizer.encode(text, add_special_tokens=False) == [fmt.char_ids[c] for c in text]


# -- checkpoints and configs -------------------------------------------------------------
@pytest.fixture(scope="module")
def checkpoint(tiny_model, tmp_path_factory):
    folder = tmp_path_factory.mktemp("ckpt") / "ckpt"
    tiny_model.save_pretrained(folder)
    return folder


def _edit_json(name, change):
    def edit(folder):
        path = folder / name
        data = json.loads(path.read_text())
        change(data)
        path.write_text(json.dumps(data))

    return edit


def _more_layers(cfg):
    cfg["text_config"]["num_hidden_layers"] = 4
    cfg["text_config"]["layer_types"] = cfg["text_config"]["layer_types"] * 2


def _wider(cfg):
    cfg["text_config"]["intermediate_size"] = 256


def _truncate(folder):
    path = folder / "model.safetensors"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _set(section, key, value):
    return _edit_json("vla0_config.json", lambda d: d[section].__setitem__(key, value))


BAD_CHECKPOINTS = [
    ("config.json 2 -> 4 layers", _edit_json("config.json", _more_layers), r"do not match its config.json: 24 weight\(s\) missing"),
    ("config.json wider MLP", _edit_json("config.json", _wider), "do not match its config.json"),
    ("config.json not JSON", lambda f: (f / "config.json").write_text("{oops"), r"config.json is not valid JSON"),
    ("config.json layers a string", _edit_json("config.json", lambda c: c["text_config"].__setitem__("num_hidden_layers", "two")),
     "config.json is not a valid model config: .*num_hidden_layers"),
    ("truncated safetensors", _truncate, r"model.safetensors is not a readable safetensors file"),
    ("empty safetensors", lambda f: (f / "model.safetensors").write_bytes(b""), "may be truncated or empty"),
    ("vla0_config.json not JSON", lambda f: (f / "vla0_config.json").write_text("nope"), "vla0_config.json is not valid JSON"),
    ("horizon a string", _set("action", "horizon", "8"), r"vla0_config.json: PolicyConfig.action.horizon must be an integer, got '8'"),
    ("tile a number", _set("images", "tile", 1), r"PolicyConfig.images.tile must be true or false, got 1"),
    ("low a string", _set("action", "low", "0"), r"action.low must be a list of a number or null"),
    ("cameras with a number", _set("images", "cameras", ["image", 3]), r"images.cameras must be a list of a string"),
    ("ensemble mode unknown", _set("ensemble", "mode", "avg"), r"vla0_config.json: ensemble mode must be one of none, v1, v2, act; got 'avg'"),
    ("action not a mapping", _edit_json("vla0_config.json", lambda d: d.__setitem__("action", [8])), "PolicyConfig.action must be a mapping"),
    ("truncated tokenizer.json", lambda f: (f / "tokenizer.json").write_text('{"model": {"vocab'), r"ckpt/tokenizer.json is not valid JSON"),
    ("binary preprocessor_config", lambda f: (f / "preprocessor_config.json").write_bytes(b"\xff\xfe"),
     r"ckpt/preprocessor_config.json is not valid JSON"),
    ("broken chat template", lambda f: (f / "chat_template.jinja").write_text("{% for %}"),
     r"ckpt/chat_template.jinja, line 1 is not a valid chat template: "),
]  # fmt: skip


@pytest.mark.parametrize("breakage, message", [(b, m) for _, b, m in BAD_CHECKPOINTS],
                         ids=[n for n, _, _ in BAD_CHECKPOINTS])  # fmt: skip
def test_broken_checkpoints_are_one_line(checkpoint, tmp_path, breakage, message):
    from vla0.policy.local import Policy

    folder = tmp_path / "ckpt"
    shutil.copytree(checkpoint, folder)
    breakage(folder)
    with pytest.raises(UserError, match=message) as e:
        Policy.from_pretrained(folder, device="cpu")
    assert "\n" not in str(e.value)


def test_the_intact_checkpoint_loads(checkpoint):
    from vla0.policy.local import Policy

    assert Policy.from_pretrained(checkpoint, device="cpu").horizon == 4


def test_config_from_dict_accepts_json_numbers_and_old_names():
    from vla0.config import PolicyConfig, libero_policy

    d = libero_policy().to_dict()
    d["images"]["crop_scale"] = 1  # an int where a float is declared is fine
    d["ensemble"] = {"action_horizon": 2}  # renamed field
    cfg = PolicyConfig.from_dict(d)
    assert cfg.images.crop_scale == 1 and cfg.ensemble.execute_steps == 2


# -- prompts, state, ensembling ----------------------------------------------------------
def test_instruction_longer_than_the_model_positions_is_refused(tiny_model):
    s = random_sample(np.random.default_rng(0), with_actions=False)
    s["instruction"] = "pick up the block " * 2223  # 40,014 characters
    with pytest.raises(UserError, match=r"instruction of 40014 characters.*exceeds the limit of 4096"):
        tiny_model.predict([s])


def test_prompt_limit_is_capped_where_the_model_has_many_positions(tiny_model):
    from vla0.model.encoder import MAX_SEQUENCE_TOKENS, SampleEncoder

    assert tiny_model.encoder.max_tokens == 4096  # the tiny model's max_position_embeddings
    enc = SampleEncoder(tiny_model.processor, tiny_model.config, max_positions=128_000)  # Qwen2.5-VL-3B's
    assert enc.max_tokens == MAX_SEQUENCE_TOKENS == 8192


def test_state_of_the_wrong_size_names_the_state(tiny_model_dir):
    from vla0.model.vlm import VLA0Model

    cfg = make_policy_config(tiny_model_dir)
    cfg.prompt.use_state, cfg.prompt.state_low, cfg.prompt.state_high = True, [-1.0] * 3, [1.0] * 3
    model = VLA0Model.from_pretrained(str(tiny_model_dir), cfg)
    s = random_sample(np.random.default_rng(0))
    with pytest.raises(UserError, match=r"obs\['state'\] has 8 values; this policy was trained with states of 3"):
        model.encode({**s, "state": np.zeros(8)})
    assert "State: " in model.encoder.prompt_text("x", np.zeros(3))


def test_execute_steps_beyond_the_horizon_is_refused(tiny_model):
    from vla0.policy.local import Policy
    from vla0.recipe.ensemble import EnsembleConfig

    with pytest.raises(UserError, match=r"execute_steps 5 is more than the 4 actions a call predicts \(horizon\)"):
        Policy(tiny_model, EnsembleConfig(execute_steps=5))
    policy = Policy(tiny_model, EnsembleConfig(execute_steps=4))
    with pytest.raises(UserError, match=r"execute_steps 6 is more than the 4 actions"):
        policy.with_ensemble(execute_steps=6)


def _own_copy(processor):
    """The session's processor with an image processor of its own (pinning changes it)."""
    p = copy.copy(processor)
    p.image_processor = copy.deepcopy(processor.image_processor)
    return p


def test_libero_prompt_labels_the_tiled_image_picture_1(processor):
    from vla0.config import libero_policy
    from vla0.model.encoder import SampleEncoder

    cfg = libero_policy()
    cfg.action.low, cfg.action.high = [-1.0] * 7, [1.0] * 7
    text = SampleEncoder(_own_copy(processor), cfg).prompt_text("put the bowl on the plate")
    assert text.count("Picture 1: ") == 1 and "Picture 2" not in text
    assert "Picture 1: <|vision_start|><|image_pad|><|vision_end|>put the bowl" in text


def test_image_size_rule_comes_from_the_processor(processor):
    from vla0.model.encoder import SampleEncoder

    cfg = make_policy_config("unused", size=100)
    with pytest.raises(UserError, match=r"image size 100x200 does not fit Qwen2_5_VLProcessor: sides must be "
                                        r"multiples of 28 \(patch 14 x merge 2\)"):  # fmt: skip
        SampleEncoder(_own_copy(processor), cfg)


def test_pinning_sets_the_qwen_pixel_budget(processor):
    """transformers 5 keeps ``size`` as a SizeDict (not a dict): the budget must still be set."""
    from vla0.model.encoder import SampleEncoder

    p = _own_copy(processor)
    SampleEncoder(p, make_policy_config("unused", size=56))  # tiled: 56 x 112
    size = p.image_processor.size
    edges = (size["shortest_edge"], size["longest_edge"]) if isinstance(size, dict) else (size.shortest_edge,
                                                                                        size.longest_edge)  # fmt: skip
    assert edges == (56 * 112, 56 * 112)  # min = max pixels (stock: 3136 .. 1003520)
    out = p.image_processor(images=[Image.fromarray(np.zeros((56, 112, 3), np.uint8))], return_tensors="pt")
    assert out["image_grid_thw"].tolist() == [[1, 4, 8]]
