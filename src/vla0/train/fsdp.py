"""FSDP for training: the plugin vla0 shards with, and the optimizer over the sharded parameters.

What Accelerate's defaults get wrong for vla0:

- FSDP1 with ``use_orig_params=False`` replaces the parameters by views of one flat parameter
  per wrapped block. An optimizer built on the original parameters then steps tensors the model
  no longer reads: the loss stays flat and an unsharded copy stays in memory. With LoRA it fails
  at ``prepare`` ("Must flatten tensors with uniform requires_grad"). vla0 keeps the original
  parameters (``use_orig_params=True``) and builds the optimizer after the model is prepared.
- Accelerate's bf16 policy also casts the buffers to bf16, RoPE's ``inv_freq`` among them, while
  inference keeps them in float32: positions would differ between training and serving.
- Accelerate passes ``backward_prefetch=None`` unless told, overriding torch's ``BACKWARD_PRE``: the
  next block's parameters would be gathered only after this block's gradients are reduced.
- With LoRA, a block whose one flat parameter mixes the frozen base and the adapters makes FSDP1
  compute and reduce-scatter the frozen base's weight gradients. peft's FSDP wrap policy gives each
  trainable leaf (each ``lora_A`` / ``lora_B``) a unit of its own: no unit mixes the two.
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
    and buffers kept in float32, as on one GPU. The next block is gathered while this one's
    gradients are reduced (``BACKWARD_PRE``).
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
        backward_prefetch="BACKWARD_PRE",
    )


def prepare_for_training(accelerator, module: torch.nn.Module, make_optimizer):
    """Prepare ``module`` (DDP, FSDP or as is), then ``make_optimizer(params)`` over the prepared
    module's trainable parameters -> (prepared module, prepared optimizer).

    In that order the optimizer steps the tensors the model computes with under any wrapper. Under
    FSDP a module with frozen parameters (LoRA) is wrapped by ``frozen_apart_policy``.
    """
    plugin = getattr(accelerator.state, "fsdp_plugin", None)
    if plugin is not None and is_fsdp(accelerator) and any(not p.requires_grad for p in module.parameters()):
        plugin.auto_wrap_policy = frozen_apart_policy(module)
    prepared = accelerator.prepare(module)
    optimizer = make_optimizer([p for p in prepared.parameters() if p.requires_grad])
    return prepared, accelerator.prepare(optimizer)


def frozen_apart_policy(module: torch.nn.Module):
    """peft's FSDP wrap policy: the model's blocks (``_no_split_modules``) and, apart, every leaf whose
    weight trains, so that no FSDP unit mixes frozen and trainable parameters."""
    from peft.utils.other import fsdp_auto_wrap_policy

    return fsdp_auto_wrap_policy(module)


def is_fsdp(accelerator) -> bool:
    """Whether ``accelerator`` shards with FSDP."""
    from accelerate.utils import DistributedType

    return getattr(accelerator, "distributed_type", None) == DistributedType.FSDP
