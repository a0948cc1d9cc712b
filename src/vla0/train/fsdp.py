"""FSDP for training: the plugin vla0 shards with, and the optimizer over the sharded parameters.

What Accelerate's defaults get wrong for vla0:

- FSDP1 with ``use_orig_params=False`` replaces the parameters by views of one flat parameter
  per wrapped block. An optimizer built on the original parameters then steps tensors the model
  no longer reads: the loss stays flat and an unsharded copy stays in memory. With LoRA it fails
  at ``prepare`` ("Must flatten tensors with uniform requires_grad"). vla0 keeps the original
  parameters (``use_orig_params=True``) and builds the optimizer after the model is prepared.
- Accelerate's bf16 policy also casts the buffers to bf16, RoPE's ``inv_freq`` among them, while
  inference keeps them in float32: positions would differ between training and serving.
- ``save_state`` writes the full weights into ``training_state/`` (``pytorch_model_fsdp.bin``)
  before any hook can stop it, though the checkpoint's root holds them already: that is kept out
  by ``vla0.train.checkpoints.save_training_state`` / ``load_training_state``.

It knows nothing of datasets or of the training loop.
"""

from __future__ import annotations

import torch

from vla0.model.devices import precision_dtype


def fsdp_plugin(mixed_precision: str):
    """Accelerate's FSDP plugin as vla0 trains with it: FSDP1, each decoder/vision block sharded on its
    own (the model's ``_no_split_modules``), the original parameters kept, full state dicts.

    ``mixed_precision`` (bf16, fp16, no): the dtype the blocks compute in. Gradients are reduced
    and buffers kept in float32, as on one GPU.
    """
    from accelerate import FullyShardedDataParallelPlugin
    from torch.distributed.fsdp import MixedPrecision

    policy = None
    if mixed_precision != "no":
        dtype = precision_dtype(mixed_precision)
        policy = MixedPrecision(param_dtype=dtype, reduce_dtype=torch.float32, buffer_dtype=torch.float32)
    return FullyShardedDataParallelPlugin(
        fsdp_version=1,
        use_orig_params=True,
        auto_wrap_policy="transformer_based_wrap",
        state_dict_type="FULL_STATE_DICT",
        mixed_precision_policy=policy,
    )


def prepare_for_training(accelerator, module: torch.nn.Module, make_optimizer):
    """Prepare ``module`` (DDP, FSDP or as is), then ``make_optimizer(params)`` over the prepared
    module's trainable parameters -> (prepared module, prepared optimizer).

    In that order the optimizer steps the tensors the model computes with under any wrapper.
    """
    prepared = accelerator.prepare(module)
    optimizer = make_optimizer([p for p in prepared.parameters() if p.requires_grad])
    return prepared, accelerator.prepare(optimizer)
