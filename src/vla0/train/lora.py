"""LoRA for training: which layers get adapters (the language model's ``Linear`` layers), and
wrapping a VLM in peft adapters of a given rank (peft is the optional ``vla0[lora]`` extra).
"""

from __future__ import annotations

import torch

from vla0.errors import UserError


def lora_targets(vlm) -> list[str]:
    """The full names of the ``Linear`` layers of the language model: not the vision tower, not
    the output head. Derived from the model, so any VLM family whose language model transformers
    exposes through ``get_decoder()`` works."""
    decoder = vlm.get_decoder()
    head = vlm.get_output_embeddings()
    prefix = next(name for name, m in vlm.named_modules() if m is decoder)
    names = [
        f"{prefix}.{n}" if prefix else n
        for n, m in decoder.named_modules()
        if isinstance(m, torch.nn.Linear) and m is not head
    ]
    if not names:
        raise UserError(f"found no Linear layers in the language model of {type(vlm).__name__} to put LoRA on")
    return names


def add_lora(vlm, rank: int):
    try:
        from peft import LoraConfig, get_peft_model
    except ImportError as e:
        raise UserError("LoRA needs peft: pip install 'vla0[lora]'") from e
    return get_peft_model(vlm, LoraConfig(r=rank, lora_alpha=2 * rank, target_modules=lora_targets(vlm)))
