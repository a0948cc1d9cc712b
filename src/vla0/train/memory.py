"""The memory a training launch needs on each GPU, worked out before any weight is read.

The parameters are counted on the model built from its config on the ``meta`` device (shapes,
dtypes and ``requires_grad``; no storage); the rest is arithmetic over them and over the tokens of
a sample at the configured batch:

  weights          float32, as ``vla0.train.loop`` loads them (FSDP: a 1/world shard)
  gradients        float32, of the trainable parameters (FSDP: a shard)
  DDP buckets      a second copy of the gradients, unless DDP's buckets are the gradients
                   (``gradient_as_bucket_view``, as vla0 sets it); one process has no DDP
  AdamW moments    two float32 tensors per trainable parameter (FSDP: a shard)
  AdamW temporaries  foreach AdamW's ``_foreach_sqrt`` builds one more parameter-sized tensor at the
                   step; fused AdamW (vla0's on CUDA) none
  16-bit copies    autocast keeps a bf16/fp16 copy of each float32 weight it multiplies with until the
                   forward ends (FSDP: the gathered blocks instead)
  activations      what autograd saves at the batch (below); with gradient checkpointing each layer
                   keeps only its input, and one layer's are rebuilt at a time

The peak is what stays (weights, gradients, buckets, moments) plus the largest of what comes and
goes: the step's temporaries, or the copies and activations of a forward and backward (from the
second step on, the moments are there already). ``check_launch`` is what ``vla0.train.loop`` calls
on CUDA; the rest knows nothing of the training loop.

``python -m vla0.train.memory --preset libero`` prints the table of docs/training.md.
"""

from __future__ import annotations

import argparse
import dataclasses

import torch

from vla0.errors import UserError, one_line
from vla0.recipe.codec import ActionCodec
from vla0.train.lora import lora_targets

GIB = 2**30
# Bytes autograd saves per token per layer in 16-bit compute, as multiples of the widths: counted on
# Qwen2.5-VL's decoder layer and vision block under bf16 autocast over float32 weights (torch 2.11,
# transformers 5.23, sdpa; tests/test_memory_plan.py measures them). A text layer: its float32 input
# and norms (16h), the 16-bit inputs of q/k/v/o/gate/up (12h), attention's q, k, v with k and v
# repeated to all heads as sdpa takes them with a padding mask (6h), the gated MLP (8i).
TEXT_LAYER = (34, 8)  # (x hidden, x intermediate)
VISION_BLOCK = (32, 8)  # 16-bit residual stream: its norms save less, its fused qkv one input
LOGIT_BYTES = 12  # per supervised token and vocabulary row: fp32 log-softmax, its gradient and input
PROMPT_TEXT_TOKENS = 96  # system prompt, template, instruction: 86 for LIBERO's (docs/benchmarks.md)
END_TOKENS = 2  # the supervised end of the turn
RUNTIME = GIB  # CUDA context, cuBLAS and NCCL workspaces
# Usable memory as the cards report it, for the table: H100 80 GB, A100 40 GB, RTX 4090 24 GB.
CARDS = {"24 GB": 23.6 * GIB, "40 GB": 39.4 * GIB, "80 GB": 79.6 * GIB}


@dataclasses.dataclass(frozen=True)
class ModelFacts:
    """What the plan reads from a model: its parameters by (dtype, trainable) and its widths."""

    params: dict  # (torch.dtype, requires_grad) -> number of parameters
    block: int  # parameters of the largest decoder layer or vision block (what FSDP wraps, what checkpointing redoes)
    outside_blocks: int  # parameters in none of them (embeddings, merger, final norm)
    lora_width: int  # sum of in + out features of the layers LoRA adapts: adapters = rank x this
    hidden: int
    intermediate: int
    layers: int
    vocab: int
    vision_hidden: int
    vision_intermediate: int
    vision_layers: int
    patch: int
    merge: int  # patches merged into one vision token per side

    def count(self, trainable: bool | None = None) -> int:
        return sum(n for (_, grad), n in self.params.items() if trainable is None or grad == trainable)

    def nbytes(self, trainable: bool | None = None) -> int:
        return sum(
            n * dtype.itemsize for (dtype, grad), n in self.params.items() if trainable is None or grad == trainable
        )


def model_facts(config) -> ModelFacts:
    """``ModelFacts`` of the float32 model ``config`` describes, built on the ``meta`` device."""
    from transformers import AutoModelForImageTextToText

    with torch.device("meta"):
        vlm = AutoModelForImageTextToText.from_config(config, dtype=torch.float32)
    params: dict = {}
    for p in vlm.parameters():  # tied weights once
        params[(p.dtype, p.requires_grad)] = params.get((p.dtype, p.requires_grad), 0) + p.numel()
    wrapped = set(getattr(vlm, "_no_split_modules", None) or ())
    blocks = [sum(p.numel() for p in m.parameters()) for m in vlm.modules() if type(m).__name__ in wrapped]
    modules = dict(vlm.named_modules())
    text, vision = config.get_text_config(), config.vision_config
    total = sum(params.values())
    return ModelFacts(
        params=params,
        block=max(blocks, default=total),
        outside_blocks=total - sum(blocks),
        lora_width=sum(modules[n].in_features + modules[n].out_features for n in lora_targets(vlm)),
        hidden=text.hidden_size,
        intermediate=text.intermediate_size,
        layers=text.num_hidden_layers,
        vocab=text.vocab_size,
        vision_hidden=vision.hidden_size,
        vision_intermediate=vision.intermediate_size,
        vision_layers=getattr(vision, "depth", None) or vision.num_hidden_layers,
        patch=vision.patch_size,
        merge=getattr(vision, "spatial_merge_size", 1),
    )


def model_config(name: str):
    """The config of the model ``name`` (hub id or folder); Qwen2.5-VL-3B's published one offline."""
    from transformers import AutoConfig

    from vla0.testing.shapes import MODEL_ID, qwen25_vl_3b_config

    if name == MODEL_ID:
        return qwen25_vl_3b_config()  # the same shapes as the hub's config.json (tests/test_real_shapes.py)
    try:
        return AutoConfig.from_pretrained(name)
    except (OSError, ValueError, KeyError) as e:
        raise UserError(f"cannot read the config of {name!r}: {one_line(e)}") from e


@dataclasses.dataclass(frozen=True)
class Sample:
    """One training sample at its longest (a batch pads to its longest sample)."""

    text: int  # prompt text tokens
    vision: int  # image tokens
    actions: int  # supervised tokens: the action text at its longest and the end of the turn
    patches: int  # vision-tower inputs behind the image tokens

    @property
    def tokens(self) -> int:
        return self.text + self.vision + self.actions


def sample_of(policy, facts: ModelFacts, cameras: int = 2, action_dim: int = 7) -> Sample:
    """The ``Sample`` of a policy config; ``cameras`` and ``action_dim`` where the dataset has not set them
    yet (a preset: LIBERO's two cameras and 7-D actions)."""
    images = policy.images
    n = len(images.cameras) or cameras
    shapes = [(images.size, images.size * n)] if images.tile else [(images.size, images.size)] * n
    side = facts.patch * facts.merge  # Qwen's processors resize to multiples of this
    patches = sum(max(1, round(h / side)) * max(1, round(w / side)) * facts.merge**2 for h, w in shapes)
    dim = policy.action.action_dim or action_dim
    action_text = ActionCodec([0.0] * dim, [1.0] * dim, policy.action.bins).max_text_tokens(policy.action.horizon)
    return Sample(PROMPT_TEXT_TOKENS, patches // facts.merge**2, action_text + END_TOKENS, patches)


@dataclasses.dataclass(frozen=True)
class Setup:
    """How a launch trains, as far as memory goes."""

    world: int = 1  # processes, one GPU each
    fsdp: bool = False
    lora_rank: int = 0
    batch_size: int = 8  # per GPU
    grad_accum: int = 1  # no memory of its own: what a smaller batch needs to keep the global batch
    gradient_checkpointing: bool = False
    compute_bytes: int = 2  # bf16/fp16 autocast; 4: float32 (mixed precision "no")
    fused: bool = True  # fused AdamW; False: foreach (torch's default on CUDA)
    bucket_view: bool = True  # DDP's gradient_as_bucket_view
    validates: bool = False  # held-out validation: a copy of the model on the main GPU, every launcher
    validation_bytes: int = 2  # that copy's bytes per parameter (vla0.train.loop.validation_dtype: fp16 -> 4)

    def describe(self) -> str:
        how = "FSDP" if self.fsdp else "DDP" if self.world > 1 else "one GPU"
        how += f" over {self.world} GPUs" if self.world > 1 else ""
        what = f"LoRA rank {self.lora_rank}" if self.lora_rank else "full fine-tune"
        ckpt = "on" if self.gradient_checkpointing else "off"
        return f"{what}, {how}, batch {self.batch_size}, gradient checkpointing {ckpt}"


@dataclasses.dataclass(frozen=True)
class MemoryPlan:
    """Bytes per GPU, by part (see the module's docstring)."""

    setup: Setup
    sample: Sample
    weights: int
    gradients: int
    buckets: int
    moments: int
    temporaries: int  # at the optimizer step
    copies: int  # 16-bit weight copies (FSDP: gathered blocks), during forward and backward
    activations: int
    validation: int  # the copy of the model validation decodes, after a step
    runtime: int = RUNTIME

    @property
    def resident(self) -> int:
        return self.weights + self.gradients + self.buckets + self.moments + self.runtime

    @property
    def peak(self) -> int:
        return self.resident + max(self.temporaries, self.copies + self.activations, self.validation)

    def lines(self, available: int | None = None) -> list[str]:
        """A few lines for the launch's log: the setup, the parts, the peak (against ``available``)."""
        g = lambda n: f"{n / GIB:.1f}"  # noqa: E731
        s = self.sample
        head = f"memory per GPU ({self.setup.describe()}, {s.tokens} tokens per sample):"
        stays = (
            f"  weights {g(self.weights)} + gradients {g(self.gradients)} + DDP buckets {g(self.buckets)} + "
            f"AdamW moments {g(self.moments)} + CUDA runtime {g(self.runtime)} GiB"
        )
        goes = (
            f"  then the largest of: AdamW step temporaries {g(self.temporaries)}, forward/backward "
            f"{g(self.copies + self.activations)} (weight copies {g(self.copies)}, activations {g(self.activations)})"
            + (f", validation copy {g(self.validation)}" if self.validation else "")
            + " GiB"
        )
        peak = f"  peak {g(self.peak)} GiB"
        if available is not None:
            peak += f" of {g(available)} GiB free: " + ("fits" if self.peak <= available else "does not fit")
        return [head, stays, goes, peak]


def activation_bytes(facts: ModelFacts, sample: Sample, setup: Setup) -> int:
    """What autograd holds at the peak of a forward and backward at the batch (an estimate: see
    ``TEXT_LAYER``): the layers', and the logits of the supervised tokens."""
    c, b = setup.compute_bytes, setup.batch_size
    tokens, patches = b * sample.tokens, b * sample.patches
    text = tokens * (TEXT_LAYER[0] * facts.hidden + TEXT_LAYER[1] * facts.intermediate) * c // 2
    vision = patches * (VISION_BLOCK[0] * facts.vision_hidden + VISION_BLOCK[1] * facts.vision_intermediate) * c // 2
    if setup.lora_rank:
        vision = 0  # a frozen vision tower records no graph
    logits = LOGIT_BYTES * facts.vocab * b * sample.actions
    if not setup.gradient_checkpointing:
        return facts.layers * text + facts.vision_layers * vision + logits
    residual = c if setup.fsdp else 4  # the text stream is float32 over float32 weights, 16-bit under FSDP's
    kept = facts.layers * tokens * residual * facts.hidden
    if vision:
        kept += facts.vision_layers * patches * c * facts.vision_hidden
    return kept + max(text, vision) + logits


def plan(facts: ModelFacts, sample: Sample, setup: Setup) -> MemoryPlan:
    """The ``MemoryPlan`` of ``setup`` training the model of ``facts`` on samples of ``sample``."""
    c, shard = setup.compute_bytes, setup.world if setup.fsdp else 1
    if setup.lora_rank:  # the base frozen in float32 (vla0 loads it so), the adapters trained in float32
        base, trainable = facts.nbytes(), 4 * setup.lora_rank * facts.lora_width
        cached = trainable + (4 * facts.outside_blocks if setup.gradient_checkpointing else base)
    else:
        base, trainable = facts.nbytes(False), facts.nbytes(True)
        cached = base + trainable  # autocast's cache keeps every trainable weight's copy until the forward ends
    weights, grads = (base + trainable) // shard, trainable // shard
    ddp = setup.world > 1 and not setup.fsdp
    buckets = grads if ddp and not setup.bucket_view else 0
    temporaries = 0 if setup.fused else grads  # _foreach_sqrt of the second moments, parameter-sized
    if setup.fsdp:  # the unsharded root and two blocks (one prefetched), one block's gradients reduced in float32
        copies = c * (facts.outside_blocks + 2 * facts.block) + (0 if setup.lora_rank else (c + 4) * facts.block)
    else:
        copies = cached // 4 * c if c < 4 else 0
    validation = setup.validation_bytes * facts.count() if setup.validates else 0
    return MemoryPlan(
        setup,
        sample,
        weights,
        grads,
        buckets,
        2 * grads,
        temporaries,
        copies,
        activation_bytes(facts, sample, setup),
        validation,
    )


def fixes(facts: ModelFacts, sample: Sample, setup: Setup, available: int) -> list[str]:
    """The flags that would make ``setup`` fit in ``available`` bytes, with their peaks: gradient
    checkpointing, FSDP or both (the training stays the same); else the largest batch that fits (with the
    accumulation that keeps the global batch); else LoRA."""
    ckpt, fsdp = "--train.gradient-checkpointing true", "--train.fsdp true"
    tries = []
    if not setup.gradient_checkpointing:
        tries.append((ckpt, dict(gradient_checkpointing=True)))
    if setup.world > 1 and not setup.fsdp:
        tries.append((fsdp, dict(fsdp=True)))
        if not setup.gradient_checkpointing:
            tries.append((f"{fsdp} {ckpt}", dict(fsdp=True, gradient_checkpointing=True)))
    for b in range(setup.batch_size - 1, 0, -1):
        accum = setup.batch_size * setup.grad_accum // b if setup.batch_size * setup.grad_accum % b == 0 else None
        flag = f"--batch-size {b}" + (f" --train.grad-accum {accum}" if accum else "")
        tries.append((flag, dict(batch_size=b)))
    if not setup.lora_rank:
        tries.append(("--train.lora-rank 16", dict(lora_rank=16)))
        if not setup.gradient_checkpointing:
            tries.append((f"--train.lora-rank 16 {ckpt}", dict(lora_rank=16, gradient_checkpointing=True)))
    found = []
    for flag, change in tries:
        if any(f in flag for f, _ in found):  # a combination whose part fits already
            continue
        peak = plan(facts, sample, dataclasses.replace(setup, **change)).peak
        if peak <= available:
            found.append((flag, peak))
            if len(found) == 2 or "batch-size" in flag:  # the first batch that fits is the largest
                break
    return [f"{flag} ({peak / GIB:.1f} GiB)" for flag, peak in found]


def refusal(memory: MemoryPlan, facts: ModelFacts, available: int) -> str:
    """The one line that stops a launch whose plan does not fit ``available`` bytes, naming what would."""
    found = fixes(facts, memory.sample, memory.setup, available)
    fix = (
        f"it fits with {' or '.join(found)}" if found else "nothing in vla0's flags fits it: use GPUs with more memory"
    )
    return (
        f"training needs about {memory.peak / GIB:.1f} GiB per GPU ({memory.setup.describe()}) and the GPU "
        f"has {available / GIB:.1f} GiB free: {fix}"
    )


def setup_of(tc, world: int, mixed_precision: str, validates: bool = False) -> Setup:
    """The ``Setup`` of a ``TrainConfig`` launched on ``world`` GPUs as ``vla0.train.loop`` builds it."""
    return Setup(
        world=world,
        fsdp=tc.fsdp,
        lora_rank=tc.lora_rank,
        batch_size=tc.batch_size,
        grad_accum=tc.grad_accum,
        gradient_checkpointing=tc.gradient_checkpointing,
        compute_bytes=4 if mixed_precision == "no" else 2,
        validates=validates,
        validation_bytes=2 if mixed_precision == "bf16" else 4,
    )


def least_free(accelerator) -> int:
    """The free memory of the GPU with the least of it, over the ranks: every rank refuses, or none."""
    free = torch.cuda.mem_get_info(accelerator.device)[0]
    if accelerator.num_processes == 1:
        return free
    return int(accelerator.gather(torch.tensor([free], device=accelerator.device)).min())


def check_launch(cfg, accelerator, model_path: str, validates: bool) -> MemoryPlan | None:
    """On CUDA, before the model loads: the launch's plan printed by the main process, and a launch
    that does not fit the GPU with the least free memory refused on every rank in one line. A model
    the plan cannot read (no config, widths it does not know) is said in one line and left to the
    loader, whose errors name what is wrong with it."""
    try:
        facts = model_facts(model_config(model_path))
        sample = sample_of(cfg.policy, facts)
    except (UserError, AttributeError, ValueError, TypeError) as e:
        if accelerator.is_main_process:
            print(f"no memory plan for {model_path}: {one_line(e)}")
        return None
    memory = plan(facts, sample, setup_of(cfg.train, accelerator.num_processes, accelerator.mixed_precision, validates))
    available = least_free(accelerator)
    if accelerator.is_main_process:
        print("\n".join(memory.lines(available)))
    if memory.peak > available:
        raise UserError(refusal(memory, facts, available))
    return memory


def table(facts: ModelFacts, sample: Sample, setup: Setup, lora_rank: int = 16) -> list[str]:
    """Markdown rows: DDP (before and after vla0's fused AdamW and bucket view), FSDP on 2, 4, 8 GPUs and
    LoRA, with gradient checkpointing off and on, against ``CARDS``."""
    before = dataclasses.replace(setup, world=8, fused=False, bucket_view=False)
    rows = [("DDP, foreach AdamW, separate buckets", before), ("DDP (or one GPU)", dataclasses.replace(setup, world=8))]
    rows += [(f"FSDP, {w} GPUs", dataclasses.replace(setup, world=w, fsdp=True)) for w in (2, 4, 8)]
    rows.append((f"LoRA rank {lora_rank}, DDP", dataclasses.replace(setup, world=8, lora_rank=lora_rank)))
    out = [
        "| setup | gradient checkpointing | peak GiB per GPU | " + " | ".join(CARDS) + " |",
        "|---|---|---|" + "---|" * len(CARDS),
    ]
    for name, s in rows:
        for ckpt in (False, True):
            peak = plan(facts, sample, dataclasses.replace(s, gradient_checkpointing=ckpt)).peak
            fits = " | ".join("fits" if peak <= cap else "no" for cap in CARDS.values())
            out.append(f"| {name} | {'on' if ckpt else 'off'} | {peak / GIB:.1f} | {fits} |")
    return out


def main(argv: list[str] | None = None) -> None:
    from vla0.train.config import RUN_PRESETS

    p = argparse.ArgumentParser(prog="python -m vla0.train.memory", description=table.__doc__)
    p.add_argument("--preset", choices=sorted(RUN_PRESETS), default="libero")
    p.add_argument("--model", help="hub id or folder (default: the preset's)")
    p.add_argument("--batch-size", type=int, help="per GPU (default: the preset's)")
    p.add_argument("--lora-rank", type=int, default=16)
    args = p.parse_args(argv)
    cfg = RUN_PRESETS[args.preset]()
    cfg.train.batch_size = args.batch_size or cfg.train.batch_size
    name = args.model or cfg.policy.model
    if not name:
        p.error(f"the {args.preset} preset names no model: give --model")
    try:
        facts = model_facts(model_config(name))
    except UserError as e:
        p.error(str(e))
    sample = sample_of(cfg.policy, facts)
    setup = dataclasses.replace(setup_of(cfg.train, 8, "bf16"), lora_rank=0)
    print(
        f"{name}: {facts.count():,} parameters; {sample.tokens} tokens per sample ({sample.text} text, "
        f"{sample.vision} vision, {sample.actions} supervised), batch {setup.batch_size}, bf16"
    )
    print("\n".join(table(facts, sample, setup, args.lora_rank)))


if __name__ == "__main__":
    main()
