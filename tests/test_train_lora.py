"""LoRA goes on the language model's Linear layers, found in the model itself (any VLM family):
never on the vision tower, never on the output head."""

import pytest
import torch

from vla0.testing.tiny import TinyModelConfig, make_tiny_model
from vla0.train.lora import add_lora, lora_targets


@pytest.mark.parametrize("family", ["qwen2_5_vl", "smolvlm", "qwen3_vl"])
def test_lora_targets_are_the_language_models_linear_layers(family, tmp_path, tiny_model_dir):
    from vla0.model.vlm import load_vlm

    folder = tiny_model_dir if family == "qwen2_5_vl" else make_tiny_model(
        tmp_path / family, TinyModelConfig(family=family, vocab_size=512))  # fmt: skip
    vlm, _ = load_vlm(str(folder))
    decoder, head = vlm.get_decoder(), vlm.get_output_embeddings()
    linears = {n for n, m in vlm.named_modules() if isinstance(m, torch.nn.Linear)}
    targets = lora_targets(vlm)
    in_decoder = {n for n, m in vlm.named_modules() if isinstance(m, torch.nn.Linear)
                  and any(m is d for d in decoder.modules())}  # fmt: skip
    assert set(targets) == in_decoder and len(targets) >= 7  # q k v o gate up down per layer, at least
    head_name = next(n for n, m in vlm.named_modules() if m is head)
    assert head_name not in targets
    vision = linears - in_decoder - {head_name}
    assert vision, "the tiny model has a vision tower with Linear layers"  # so the exclusion is tested
    peft_vlm = add_lora(vlm, 2)
    trainable = [n for n, p in peft_vlm.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    lora_layers = {n.split(".lora_")[0].removeprefix("base_model.model.") for n in trainable}
    assert lora_layers == set(targets)  # every target got adapters, nothing else did
