"""VLA-0 on another VLM family: a tiny SmolVLM2 goes through the same encoder, loss, constrained
decoding, checkpoint, policy, `vla0 train` and the Meta-World runner as Qwen2.5-VL."""

import numpy as np
import pytest
from conftest import make_policy_config, overfit_model, random_sample

from vla0.errors import UserError
from vla0.recipe.chat import IGNORE, render
from vla0.recipe.prompt import build_messages

SIZE = 64  # SmolVLM: every image a square; the tiny one has one image token per 16x16 pixels
CAMERAS = ("image", "wrist_image")


def smol_config(model_dir, **kw):
    return make_policy_config(model_dir, tile=False, size=SIZE, **kw)


def test_tiny_smolvlm_is_a_plain_transformers_model(smolvlm_model_dir):
    from transformers import AutoModelForImageTextToText, AutoProcessor

    from vla0.recipe.chat import ChatFormat
    from vla0.testing.tiny import count_parameters

    vlm, info = AutoModelForImageTextToText.from_pretrained(smolvlm_model_dir, output_loading_info=True)
    proc = AutoProcessor.from_pretrained(smolvlm_model_dir)
    assert type(vlm).__name__ == "SmolVLMForConditionalGeneration" and type(proc).__name__ == "SmolVLMProcessor"
    assert not any(info[k] for k in ("missing_keys", "unexpected_keys", "mismatched_keys"))  # lm_head is tied
    assert vlm.config.tie_word_embeddings and vlm.lm_head.weight is vlm.get_input_embeddings().weight
    assert count_parameters(smolvlm_model_dir) == count_parameters(vlm) < 1_000_000
    tok = proc.tokenizer
    text = "0 12 345 1000 7"
    assert [tok.decode([i]) for i in tok.encode(text, add_special_tokens=False)] == list(text)
    fmt = ChatFormat.from_processor(proc)
    assert fmt.end_ids == [tok.convert_tokens_to_ids("<end_of_utterance>")]
    assert tok.decode(fmt.lead_ids) == " "  # "Assistant:" then a space, then the action text
    assert proc.image_seq_len == 16


def _reference(model, sample):
    """Render prompt and whole conversation with the processor and diff them (the authors' way)."""
    from vla0.recipe.images import prepare_images

    images = prepare_images(sample["images"], model.config.images, train=False)
    text = model.codec.encode(sample["actions"])
    n = model.config.images.num_images
    full = render(model.processor, build_messages(model.encoder.system, n, sample["instruction"], None, text), False)
    prompt = render(model.processor, build_messages(model.encoder.system, n, sample["instruction"]), True)
    full_ids = model.processor(text=[full], images=[images])["input_ids"][0]
    prompt_ids = model.processor(text=[prompt], images=[images])["input_ids"][0]
    return list(full_ids), list(prompt_ids), text


def test_smolvlm_label_mask_is_exactly_action_text_plus_end_of_turn(smolvlm_model_dir):
    from vla0.model.vlm import VLA0Model

    model = VLA0Model.from_pretrained(str(smolvlm_model_dir), smol_config(smolvlm_model_dir))
    tok = model.tokenizer
    s = random_sample(np.random.default_rng(0), CAMERAS)
    feat = model.encode(s)
    full_ids, prompt_ids, text = _reference(model, s)
    ids, labels = feat["input_ids"].tolist(), feat["labels"].tolist()
    assert ids == full_ids and full_ids[: len(prompt_ids)] == prompt_ids
    eou = tok.convert_tokens_to_ids("<end_of_utterance>")
    supervised = [t for t in labels if t != IGNORE]
    assert supervised == tok.encode(text, add_special_tokens=False) + [eou]
    first = len(prompt_ids) + 1  # after the lead space
    assert labels[:first] == [IGNORE] * first and labels[first : first + len(supervised)] == supervised
    assert labels[first + len(supervised) :] == [IGNORE]  # the newline after <end_of_utterance>
    assert ids.count(tok.convert_tokens_to_ids("<image>")) == 2 * 16  # two cameras, 16 tokens each
    assert ids.count(tok.convert_tokens_to_ids("<global-img>")) == 2
    assert feat["vision"]["pixel_values"].shape == (1, 2, 3, SIZE, SIZE)


def test_smolvlm_image_size_rules_come_from_its_processor(smolvlm_model_dir):
    from vla0.model.vlm import VLA0Model

    with pytest.raises(UserError, match="resizes every image to a square.*set policy.images.tile false"):
        VLA0Model.from_pretrained(str(smolvlm_model_dir), make_policy_config(smolvlm_model_dir, tile=True, size=SIZE))
    with pytest.raises(UserError, match="image size 56 does not fit SmolVLMProcessor: it must be a multiple of 16"):
        VLA0Model.from_pretrained(str(smolvlm_model_dir), make_policy_config(smolvlm_model_dir, tile=False, size=56))
    cfg = smol_config(smolvlm_model_dir)
    cfg.prompt.add_vision_id = True
    with pytest.raises(UserError, match="has no vision ids"):
        VLA0Model.from_pretrained(str(smolvlm_model_dir), cfg)
    small = VLA0Model.from_pretrained(str(smolvlm_model_dir), make_policy_config(smolvlm_model_dir, tile=False,
                                                                                  size=32))  # fmt: skip
    ids = small.encode(random_sample(np.random.default_rng(0)))["input_ids"].tolist()
    assert ids.count(small.tokenizer.convert_tokens_to_ids("<image>")) == 2 * 4  # (32 / 16) ** 2 per image


def _overfit(model_dir, cfg, steps: int, lr: float):
    return overfit_model(model_dir, cfg, steps, lr)


@pytest.fixture(scope="module")
def smol_overfit(smolvlm_model_dir):
    return _overfit(smolvlm_model_dir, smol_config(smolvlm_model_dir, horizon=2, dims=3, bins=20), 160, 5e-3)


def _check_overfit_model(overfit, tmp_path, vlm_class):
    from vla0.policy.local import Policy

    model, samples, losses = overfit
    assert losses[-1] < 0.1 * losses[0]
    obs = [{**s, "actions": None} for s in samples]
    batch = model.collate([model.encode(o) for o in obs], padding_side="left")
    rows = model.generate_ids(batch)
    assert all(set(r) <= set(model.chat.allowed_ids) for r in rows)
    results, texts = model.predict(obs)
    assert texts == [model.codec.encode(s["actions"]) for s in samples]
    assert model.generate_ids(dict(batch), use_cache=False) == rows  # KV cache changes nothing
    model.save_pretrained(tmp_path / "ckpt")
    policy = Policy.from_pretrained(tmp_path / "ckpt", device="cpu")
    assert type(policy.model.vlm).__name__ == vlm_class
    assert policy.model.predict([obs[0]])[1] == [texts[0]]
    policy.reset()
    a = policy.act(obs[0])
    assert a.shape == (3,) and np.allclose(a, results[0].actions[0])


@pytest.mark.slow  # ~10 s of training
def test_smolvlm_overfits_generates_constrained_saves_and_acts(smol_overfit, tmp_path):
    _check_overfit_model(smol_overfit, tmp_path, "SmolVLMForConditionalGeneration")


def test_qwen3_vl_label_mask_and_size_rule(qwen3_vl_model_dir):
    from vla0.model.vlm import VLA0Model

    with pytest.raises(UserError, match="multiples of 32 .patch 16 x merge 2."):
        VLA0Model.from_pretrained(str(qwen3_vl_model_dir), make_policy_config(qwen3_vl_model_dir, size=56))
    model = VLA0Model.from_pretrained(str(qwen3_vl_model_dir), make_policy_config(qwen3_vl_model_dir, size=64))
    assert type(model.vlm).__name__ == "Qwen3VLForConditionalGeneration"
    s = random_sample(np.random.default_rng(0))
    feat = model.encode(s)
    full_ids, prompt_ids, text = _reference(model, s)
    ids, labels = feat["input_ids"].tolist(), feat["labels"].tolist()
    assert ids == full_ids and full_ids[: len(prompt_ids)] == prompt_ids
    im_end = model.tokenizer.convert_tokens_to_ids("<|im_end|>")
    assert [t for t in labels if t != IGNORE] == model.tokenizer.encode(text, add_special_tokens=False) + [im_end]
    assert labels.index(im_end) - len(prompt_ids) == len(text)  # action text right after the generation prompt
    assert ids.count(model.tokenizer.convert_tokens_to_ids("<|image_pad|>")) == (64 // 32) * (128 // 32)  # tiled


@pytest.mark.slow  # ~12 s of training
def test_qwen3_vl_overfits_generates_constrained_saves_and_acts(qwen3_vl_model_dir, tmp_path):
    cfg = make_policy_config(qwen3_vl_model_dir, size=64, horizon=2, dims=3, bins=20)
    _check_overfit_model(_overfit(qwen3_vl_model_dir, cfg, 120, 5e-3), tmp_path, "Qwen3VLForConditionalGeneration")


@pytest.fixture(scope="module")
def smol_trained(smolvlm_model_dir, tmp_path_factory):
    """`vla0 train` for 2 steps on a LeRobot dataset with Meta-World's camera names and action size."""
    from lerobot_utils import make_dataset

    from vla0.cli import main

    tmp = tmp_path_factory.mktemp("smol-train")
    data = make_dataset(tmp / "data", episodes=2, length=8, cameras=("observation.images.corner",), dims=4)
    out = tmp / "run"
    argv = ["train", "--preset", "debug", "--dataset", str(data), "--model", str(smolvlm_model_dir), "--out",
            str(out), "--steps", "2", "--batch-size", "2", "--save-every", "2", "--train.log-every", "1",
            "--train.threads", "1", "--train.tensorboard", "false", "--policy.images.tile", "false",
            "--policy.images.size", str(SIZE)]  # fmt: skip
    assert main(argv) == 0
    return out / "checkpoints" / "last"


def test_vla0_train_runs_on_smolvlm(smol_trained):
    from vla0.policy.local import Policy

    policy = Policy.from_pretrained(smol_trained, device="cpu")
    assert type(policy.model.vlm).__name__ == "SmolVLMForConditionalGeneration"
    assert policy.cameras == ["observation.images.corner"] and policy.action_dim == 4
    obs = {"images": {"corner": np.zeros((32, 32, 3), np.uint8)}, "instruction": "reach the goal"}
    assert policy.predict_chunk(obs).shape == (4, 4)


@pytest.mark.slow
def test_smolvlm_checkpoint_runs_a_metaworld_episode(smol_trained, tmp_path):
    from vla0.policy.local import Policy
    from vla0.sim import metaworld

    policy = Policy.from_pretrained(smol_trained, device="cpu")
    summary = metaworld.run(policy, ["reach-v3"], 1, out_dir=tmp_path, max_steps=5, progress=False)
    assert summary["episodes"] == 1
    assert policy.chunks >= 1 and policy.failed_calls <= policy.chunks
