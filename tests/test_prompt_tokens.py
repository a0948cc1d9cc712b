"""The prompt, the real Qwen2 tokenizer, and the label mask, checked exactly."""

import numpy as np
import pytest
from conftest import make_policy_config, random_sample

from vla0.recipe.chat import IGNORE, render
from vla0.recipe.prompt import build_messages, system_prompt

EXPECTED_PROMPT = (
    "Analyze the input image and predict robot actions for the next 8 timesteps. Each action has 7 dimensions. "
    "Output a single sequence of 56 integers (0-1000 each), representing the 8 timesteps sequentially. "
    "Provide only space separated numbers. Nothing else."
)


def test_system_prompt_exact():
    assert system_prompt(8, 7, 1000) == EXPECTED_PROMPT
    assert "next 4 timesteps" in system_prompt(4, 4, 100) and "16 integers (0-100 each)" in system_prompt(4, 4, 100)


def test_real_qwen2_token_ids(tokenizer):
    # Expected ids from transformers' Qwen2 tokenizer integration test (the hub's Qwen tokenizer).
    text = (
        "Transformers (formerly known as pytorch-transformers and pytorch-pretrained-bert) provides "
        "general-purpose architectures (BERT, GPT-2, RoBERTa, XLM, DistilBert, XLNet...) for Natural "
        "Language Understanding (NLU) and Natural Language Generation (NLG) with over 32+ pretrained "
        "models in 100+ languages and deep interoperability between Jax, PyTorch and TensorFlow."
    )
    expected = [8963, 388, 320, 69514, 3881, 438, 4510, 27414, 32852, 388, 323, 4510, 27414, 21334, 35722, 1455,
                529, 8, 5707, 4586, 58238, 77235, 320, 61437, 11, 479, 2828, 12, 17, 11, 11830, 61437, 64, 11, 1599,
                10994, 11, 27604, 321, 33, 529, 11, 29881, 6954, 32574, 369, 18448, 11434, 45451, 320, 45, 23236, 8,
                323, 18448, 11434, 23470, 320, 30042, 38, 8, 448, 916, 220, 18, 17, 10, 80669, 4119, 304, 220, 16,
                15, 15, 10, 15459, 323, 5538, 94130, 2897, 1948, 619, 706, 11, 5355, 51, 21584, 323, 94986, 13]  # fmt: skip
    assert tokenizer.encode(text, add_special_tokens=False) == expected
    code = '```python\ntokenizer = AutoTokenizer.from_pretrained("Qwen/Qwen-tokenizer")\ntokenizer("世界，你好！")```'
    assert tokenizer.encode(code, add_special_tokens=False) == [
        73594, 12669, 198, 85593, 284, 8979, 37434, 6387, 10442, 35722, 445, 48, 16948, 45274, 16948, 34841, 3135,
        1138, 85593, 445, 99489, 3837, 108386, 6313, 899, 73594]  # fmt: skip


def test_special_token_ids_match_qwen(tokenizer):
    ids = tokenizer.convert_tokens_to_ids(["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>",
                                           "<|image_pad|>", "<|file_sep|>"])  # fmt: skip
    assert ids == [151643, 151644, 151645, 151652, 151655, 151664]
    assert tokenizer.eos_token_id == 151645 and tokenizer.pad_token_id == 151643


def test_each_digit_and_space_is_one_token(tokenizer):
    text = "0 12 345 6789 1000"
    ids = tokenizer.encode(text, add_special_tokens=False)
    assert len(ids) == len(text)
    assert [tokenizer.decode([i]) for i in ids] == list(text)
    assert tokenizer.encode(" ", add_special_tokens=False) == [220]


def test_chat_template_renders_system_images_instruction(processor):
    msgs = build_messages("SYS", 2, "open the drawer")
    text = render(processor, msgs, generation_prompt=True, add_vision_id=True)
    assert text == (
        "<|im_start|>system\nSYS<|im_end|>\n<|im_start|>user\n"
        "Picture 1: <|vision_start|><|image_pad|><|vision_end|>"
        "Picture 2: <|vision_start|><|image_pad|><|vision_end|>open the drawer<|im_end|>\n<|im_start|>assistant\n"
    )


def reference_supervised(model, sample):
    """What the authors' approach computes: render prompt and full conversation, diff them."""
    from vla0.recipe.images import prepare_images

    images = prepare_images(sample["images"], model.config.images, train=False)
    action_text = model.codec.encode(sample["actions"])
    n_img = model.config.images.num_images
    kw = dict(add_vision_id=model.encoder.add_vision_id)
    full = render(model.processor, build_messages(model.encoder.system, n_img, sample["instruction"], None, action_text),
                  generation_prompt=False, **kw)  # fmt: skip
    prompt = render(model.processor, build_messages(model.encoder.system, n_img, sample["instruction"]), True, **kw)
    full_ids = model.processor(text=[full], images=[images])["input_ids"][0]
    prompt_ids = model.processor(text=[prompt], images=[images])["input_ids"][0]
    full_ids, prompt_ids = list(full_ids), list(prompt_ids)
    assert full_ids[: len(prompt_ids)] == prompt_ids
    rest = full_ids[len(prompt_ids) :]
    im_end = model.tokenizer.convert_tokens_to_ids("<|im_end|>")
    return full_ids, rest[: rest.index(im_end) + 1], action_text


@pytest.mark.parametrize(
    "cameras, tile, vision_tokens",
    [(("image",), True, 4), (("image", "wrist_image"), False, 8), (("image", "wrist_image"), True, 8)],
    ids=["one-image", "two-images", "tiled"],
)
def test_label_mask_is_exactly_action_text_plus_end_of_turn(qwen_model_dir, qwen_vlm, cameras, tile, vision_tokens):
    from vla0.model.vlm import VLA0Model

    cfg = make_policy_config(qwen_model_dir, tile=tile, cameras=cameras, size=56)
    model = VLA0Model(*qwen_vlm, cfg)  # the same size each time: the processor's pinning is unchanged
    rng = np.random.default_rng(1)
    samples = [random_sample(rng, cameras), random_sample(rng, cameras)]
    samples[1]["instruction"] = "a much longer instruction so that the batch needs padding on one row"
    feats = [model.encode(s, train=False) for s in samples]
    batch = model.collate(feats, padding_side="right")
    assert batch["attention_mask"][0].sum() < batch["attention_mask"][1].sum()  # padding present
    image_pad = model.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    for row, s in enumerate(samples):
        full_ids, supervised_ref, action_text = reference_supervised(model, s)
        n = int(batch["attention_mask"][row].sum())
        ids = batch["input_ids"][row, :n].tolist()
        labels = batch["labels"][row].tolist()
        assert ids == full_ids  # the assembled sequence is the template's own rendering
        supervised = [t for t in labels if t != IGNORE]
        expected = model.tokenizer.encode(action_text, add_special_tokens=False) + [model.tokenizer.eos_token_id]
        assert supervised == expected == supervised_ref
        assert all(t == IGNORE for t in labels[n:])  # padding outside the loss
        assert ids.count(image_pad) == vision_tokens
        first = labels.index(expected[0])
        assert all(t == IGNORE for t in labels[:first])  # system, user, image tokens excluded
        assert labels[first : first + len(expected)] == expected


def test_pinned_image_size_gives_128_vision_tokens_for_the_paper_tile(tiny_model_dir):
    from vla0.model.vlm import VLA0Model

    cfg = make_policy_config(tiny_model_dir, tile=True, size=224)
    model = VLA0Model.from_pretrained(str(tiny_model_dir), cfg)
    s = random_sample(np.random.default_rng(0), side=256)
    ids = model.encode(s)["input_ids"].tolist()
    assert ids.count(model.tokenizer.convert_tokens_to_ids("<|image_pad|>")) == 128
