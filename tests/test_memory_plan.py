"""The memory plan of a training launch (``vla0.train.memory``), on the CPU: its parts are bytes per
parameter times the published Qwen2.5-VL-3B's counts (``vla0.testing.shapes``), its activation
constants are what autograd saves in the real-width layers, a launch that cannot fit is refused
naming a flag that does, and the loop builds what the plan assumes (fused AdamW, DDP buckets that
are the gradients) on a CUDA machine."""

from __future__ import annotations

import dataclasses
import re
import types
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import torch

from vla0.errors import UserError
from vla0.testing.shapes import PUBLISHED_PARAMETERS, TEXT, VISION, expected_parameters, qwen25_vl_3b_config
from vla0.train import memory
from vla0.train.config import TrainConfig, libero_run
from vla0.train.memory import CARDS, GIB, plan

N = PUBLISHED_PARAMETERS
CARD_80 = CARDS["80 GB"]
DOCS = Path(__file__).resolve().parents[1] / "docs" / "training.md"


@pytest.fixture(scope="module")
def facts():
    return memory.model_facts(qwen25_vl_3b_config())  # the 3B on the meta device: no weights


@pytest.fixture(scope="module")
def libero(facts):
    """The libero preset's sample and its launch on 8 GPUs (bf16), as ``check_launch`` builds them."""
    cfg = libero_run()
    return memory.sample_of(cfg.policy, facts), memory.setup_of(cfg.train, 8, "bf16")


def test_the_3b_is_counted_on_the_meta_device_by_dtype_and_trainable(facts):
    assert facts.params == {(torch.float32, True): N}  # float32 as vla0 loads it, all of it trained
    parts = expected_parameters()
    layer = (parts["text_layers"] - TEXT["hidden_size"]) // TEXT["num_hidden_layers"]
    assert facts.block == layer == 77_076_992  # the largest block FSDP wraps: a decoder layer
    blocks = TEXT["num_hidden_layers"] * layer + VISION["depth"] * 19_702_200
    assert facts.outside_blocks == N - blocks  # embedding, patch embedding, merger, final norm
    h, i = TEXT["hidden_size"], TEXT["intermediate_size"]
    kv = TEXT["num_key_value_heads"] * h // TEXT["num_attention_heads"]
    per_layer = (h + h) + 2 * (h + kv) + (h + h) + 2 * (h + i) + (i + h)  # q, k, v, o, gate, up, down
    assert facts.lora_width == TEXT["num_hidden_layers"] * per_layer


def test_the_libero_sample_is_its_tokens_at_the_longest(libero):
    sample, setup = libero
    # 448x224 tiled: 16 x 32 patches of 14 px, merged 2x2 into 128 tokens; 8 steps x 7 dims x (4 digits
    # + separator) of action text and the end of the turn
    assert (sample.patches, sample.vision, sample.actions) == (512, 128, 8 * 7 * 5 + 2)
    assert sample.tokens == memory.PROMPT_TEXT_TOKENS + 128 + 282
    assert (setup.batch_size, setup.world, setup.fused, setup.bucket_view) == (8, 8, True, True)


def test_ddp_of_the_3b_overflowed_an_80_gb_card_at_the_step_and_fits_with_the_fixes(facts, libero):
    sample, setup = libero
    before = plan(facts, sample, dataclasses.replace(setup, fused=False, bucket_view=False))
    assert (before.weights, before.gradients, before.buckets) == (4 * N, 4 * N, 4 * N)
    assert (before.moments, before.temporaries) == (8 * N, 4 * N)  # Adam's two moments; _foreach_sqrt's copy
    at_step = before.resident + before.temporaries
    assert at_step == 24 * N + memory.RUNTIME and at_step > CARD_80  # the issue's ~84 GiB at optimizer.step
    after = plan(facts, sample, setup)
    assert (after.buckets, after.temporaries) == (0, 0)  # the buckets are the gradients; fused AdamW
    assert after.resident == 16 * N + memory.RUNTIME
    assert after.copies == 2 * N  # autocast's bf16 copy of every weight, held until the forward ends
    # the preset's batch fits an 80 GB card only with gradient checkpointing, so the preset turns it on
    assert setup.gradient_checkpointing is True and after.peak <= CARD_80
    without = plan(facts, sample, dataclasses.replace(setup, gradient_checkpointing=False))
    assert without.peak > CARD_80 and without.activations > 4 * after.activations
    one_gpu = plan(facts, sample, dataclasses.replace(setup, world=1, bucket_view=False))
    assert one_gpu.buckets == 0 and one_gpu.peak == after.peak  # one process: no DDP


@pytest.mark.parametrize("world", [2, 4, 8])
def test_fsdp_shards_weights_gradients_and_moments_over_the_world(facts, libero, world):
    sample, setup = libero
    ddp = plan(facts, sample, setup)
    fsdp = plan(facts, sample, dataclasses.replace(setup, world=world, fsdp=True))
    assert (fsdp.weights, fsdp.gradients, fsdp.moments) == (4 * N // world, 4 * N // world, 8 * N // world)
    assert fsdp.buckets == fsdp.temporaries == 0
    # instead of autocast's copy of all the weights: the gathered root and two blocks, one block's gradients
    assert fsdp.copies == 2 * (facts.outside_blocks + 2 * facts.block) + 6 * facts.block < ddp.copies
    assert fsdp.peak < ddp.peak
    validating = plan(facts, sample, dataclasses.replace(setup, world=world, fsdp=True, validates=True))
    assert validating.validation == 2 * N  # _validate decodes a bf16 copy on the main GPU
    for how in (dict(world=world), dict(world=1)):  # DDP and one GPU validate a copy alike
        assert plan(facts, sample, dataclasses.replace(setup, validates=True, **how)).validation == 2 * N
    fp16 = dataclasses.replace(memory.setup_of(TrainConfig(), world, "fp16", validates=True), batch_size=setup.batch_size)
    assert plan(facts, sample, fp16).validation == 4 * N  # validation_dtype: float32 where training is fp16


def test_lora_trains_only_the_adapters(facts, libero):
    sample, setup = libero
    rank = 16
    adapters = rank * facts.lora_width
    lora = plan(facts, sample, dataclasses.replace(setup, lora_rank=rank))
    assert lora.weights == 4 * N + 4 * adapters  # the float32 base (frozen) and the adapters
    assert (lora.gradients, lora.moments) == (4 * adapters, 8 * adapters)
    assert lora.buckets == lora.temporaries == 0
    full = plan(facts, sample, setup)
    assert lora.activations < full.activations  # the frozen vision tower keeps no graph
    assert lora.peak < full.peak


def test_the_activation_constants_are_what_autograd_saves_in_the_real_layers():
    """Bytes saved for backward per token of one real-width decoder layer (and per patch of one vision
    block) under bf16 autocast over float32 weights, the weights' 16-bit copies left out (counted apart),
    against ``TEXT_LAYER`` / ``VISION_BLOCK``."""
    from transformers.models.qwen2_5_vl import modeling_qwen2_5_vl as qwen

    config = qwen25_vl_3b_config(num_hidden_layers=1)
    text, vision = config.text_config, config.vision_config
    text._attn_implementation = vision._attn_implementation = "sdpa"
    torch.manual_seed(0)
    b, n = 2, 96
    layer = qwen.Qwen2_5_VLDecoderLayer(text, layer_idx=0)
    x = torch.randn(b, n, text.hidden_size, requires_grad=True) * 1.0  # the residual stream: not a leaf
    positions = torch.arange(n).expand(3, b, n)
    cos_sin = qwen.Qwen2_5_VLRotaryEmbedding(config=text)(x, positions)
    mask = torch.zeros(b, 1, n, n).masked_fill(torch.ones(n, n, dtype=torch.bool).triu(1), float("-inf"))
    saved = _saved_bytes(layer, lambda: layer(x, attention_mask=mask, position_embeddings=cos_sin))
    h, i = text.hidden_size, text.intermediate_size
    assert saved / (b * n) == pytest.approx(memory.TEXT_LAYER[0] * h + memory.TEXT_LAYER[1] * i, rel=0.05)

    block = qwen.Qwen2_5_VLVisionBlock(vision)
    p = 2 * 64  # two images of 64 patches
    x = (torch.randn(p, vision.hidden_size, requires_grad=True) * 1.0).to(torch.bfloat16)  # the conv's output
    angles = torch.randn(p, vision.hidden_size // vision.num_heads)
    cu_seqlens = torch.tensor([0, 64, 128], dtype=torch.int32)
    saved = _saved_bytes(block, lambda: block(x, cu_seqlens, position_embeddings=(angles.cos(), angles.sin())))
    vh, vi = vision.hidden_size, vision.intermediate_size
    assert saved / p == pytest.approx(memory.VISION_BLOCK[0] * vh + memory.VISION_BLOCK[1] * vi, rel=0.05)


def _saved_bytes(module, forward) -> int:
    """Bytes of the distinct storages autograd saves in ``forward()``, less the parameters and their
    16-bit copies (the tensors shaped like a parameter, or like its transpose: ``addmm`` saves that)."""
    shapes = {tuple(q.shape) for q in module.parameters()} | {tuple(q.shape)[::-1] for q in module.parameters()}
    seen: dict[int, int] = {}

    def pack(t):
        if not (t.is_leaf and t.requires_grad) and tuple(t.shape) not in shapes:
            seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t), torch.autocast("cpu", dtype=torch.bfloat16):
        out = forward()  # kept until counted: its graph holds what was saved
    del out
    return sum(seen.values())


class _Accelerator:
    """Stands in for a prepared ``accelerate.Accelerator`` on ``world`` GPUs; ``gather`` returns each rank's
    free memory (``free``, bytes)."""

    def __init__(self, world=8, free=(CARD_80,), device="cpu"):
        self.num_processes, self.mixed_precision, self.is_main_process = world, "bf16", True
        self.device, self.free = torch.device(device), free

    def gather(self, t):
        return torch.tensor([int(f) for f in self.free])

    # what _setup_model calls beyond the plan
    distributed_type = None
    state = types.SimpleNamespace(fsdp_plugin=None)

    def prepare(self, x):
        return x

    def register_for_checkpointing(self, *objects):
        pass

    def register_save_state_pre_hook(self, hook):
        pass

    def register_load_state_pre_hook(self, hook):
        pass


def _launch(train: TrainConfig, free, world=8):
    """``check_launch`` of the libero preset with ``train`` on ``world`` GPUs whose free memory is ``free``."""
    cfg = libero_run()
    cfg.train = train
    acc = _Accelerator(world, free)
    with mock.patch.object(torch.cuda, "mem_get_info", return_value=(int(min(free)), int(CARD_80))):
        return memory.check_launch(cfg, acc, cfg.policy.model, validates=False)


def _named_fits(message: str, train: TrainConfig, facts, world=8, available=CARD_80) -> list[str]:
    """The flags the refusal names, each checked to fit by the plan."""
    sample = memory.sample_of(libero_run().policy, facts)
    fixes = re.findall(r"(--[a-z.-]+(?: [^ (]+)?(?: --[a-z.-]+ [^ (]+)*) \((\d+\.\d) GiB\)", message)
    assert fixes, message
    for flags, gib in fixes:
        changed = dataclasses.replace(train)
        for flag, value in re.findall(r"--([a-z.-]+) ([^ ]+)", flags):
            name = flag.removeprefix("train.").replace("-", "_")
            setattr(changed, name, value == "true" if value in ("true", "false") else int(value))
        peak = plan(facts, sample, memory.setup_of(changed, world, "bf16")).peak
        assert peak <= available and f"{peak / GIB:.1f}" == gib
    return [flags for flags, _ in fixes]


def test_a_launch_prints_its_plan_and_one_that_cannot_fit_is_refused_naming_a_flag_that_fits(facts, capsys):
    memory_plan = _launch(TrainConfig(batch_size=8, gradient_checkpointing=True), free=(CARD_80,))
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and lines[0].startswith("memory per GPU (full fine-tune, DDP over 8 GPUs, batch 8")
    assert lines[-1].endswith("GiB free: fits") and f"peak {memory_plan.peak / GIB:.1f} GiB" in lines[-1]

    no_ckpt = TrainConfig(batch_size=8)
    with pytest.raises(UserError) as e:
        _launch(no_ckpt, free=(CARD_80,))
    message = str(e.value)
    assert "\n" not in message and "GiB per GPU" in message
    assert _named_fits(message, no_ckpt, facts)[0] == "--train.gradient-checkpointing true"


def test_the_gpu_with_the_least_free_memory_decides_for_every_rank(facts):
    # one GPU of the eight has only 40 GB free: the launch is refused (on every rank, not only that one)
    train = TrainConfig(batch_size=8, gradient_checkpointing=True)
    with pytest.raises(UserError, match="39.4 GiB free") as e:
        _launch(train, free=(CARD_80,) * 7 + (CARDS["40 GB"],))
    assert _named_fits(str(e.value), train, facts, available=CARDS["40 GB"])[0] == "--train.fsdp true"


def test_a_smaller_batch_or_lora_is_named_where_nothing_else_fits(facts):
    # one GPU, nothing to shard over: a batch that fits, with the accumulation that keeps the global batch
    train = TrainConfig(batch_size=8, gradient_checkpointing=True)
    sample = memory.sample_of(libero_run().policy, facts)
    small = plan(facts, sample, memory.setup_of(dataclasses.replace(train, batch_size=2), 1, "bf16")).peak
    with pytest.raises(UserError) as e:
        _launch(train, free=(small + GIB // 10,), world=1)
    assert _named_fits(str(e.value), train, facts, world=1, available=small + GIB // 10) == [
        "--batch-size 2 --train.grad-accum 4"
    ]
    # a 24 GB card: no full fine-tune of the 3B fits on one; LoRA with checkpointing does
    with pytest.raises(UserError) as e:
        _launch(train, free=(CARDS["24 GB"],), world=1)
    assert _named_fits(str(e.value), train, facts, world=1, available=CARDS["24 GB"]) == ["--train.lora-rank 16"]


def test_a_model_the_plan_cannot_read_is_left_to_the_loader(tmp_path, capsys):
    missing = tmp_path / "no-model"
    with mock.patch.object(torch.cuda, "mem_get_info", return_value=(1, 1)):  # nothing would fit
        assert memory.check_launch(libero_run(), _Accelerator(world=1), str(missing), validates=False) is None
    out = capsys.readouterr().out
    assert out.startswith(f"no memory plan for {missing}: ") and out.count("\n") == 1


def test_the_loop_asks_for_fused_adamw_and_bucket_views_on_cuda_and_plans_before_loading(tiny_model_dir, capsys):
    from conftest import make_policy_config

    from vla0.config import PolicyConfig
    from vla0.model.vlm import VLA0Model
    from vla0.train import loop
    from vla0.train.config import RunConfig

    class Recorded:
        num_processes = 1

        def __init__(self, **kwargs):
            self.kwargs = kwargs

    with (
        mock.patch.object(torch.cuda, "is_available", return_value=True),
        mock.patch.object(torch.cuda, "is_bf16_supported", return_value=True),
        mock.patch("accelerate.Accelerator", Recorded),
    ):
        handlers = loop._make_accelerator(TrainConfig()).kwargs["kwargs_handlers"]
    from accelerate.utils import DistributedDataParallelKwargs

    (ddp,) = [h for h in handlers if isinstance(h, DistributedDataParallelKwargs)]
    assert ddp.gradient_as_bucket_view is True

    pc = make_policy_config(tiny_model_dir)
    cfg = RunConfig(policy=PolicyConfig.from_dict(pc.to_dict()), train=TrainConfig(steps=3))
    parts = loop._Plan(None, np.arange(8), np.empty(0, int), 3, str(tiny_model_dir))
    real = VLA0Model.from_pretrained
    loaded = []

    def load(path, config, dtype, device):  # onto the CPU whatever the device: this machine has no GPU
        loaded.append(capsys.readouterr().out)  # what was printed before the weights were read
        return real(path, config, dtype=dtype)

    for device, fused in (("cuda", True), ("cpu", None)):
        with (
            mock.patch.object(VLA0Model, "from_pretrained", side_effect=load),
            mock.patch.object(torch.cuda, "mem_get_info", return_value=(int(CARD_80), int(CARD_80))),
            mock.patch("torch.optim.AdamW", wraps=torch.optim.AdamW) as adamw,
        ):
            loop._setup_model(cfg, _Accelerator(world=1, device=device), parts, None)
        assert adamw.call_args.kwargs["fused"] is fused  # the CPU keeps torch's default
    assert loaded[0].startswith("memory per GPU (full fine-tune, one GPU, batch 8") and "fits" in loaded[0]
    assert loaded[1] == ""  # on the CPU: no plan


def test_the_docs_table_is_the_modules(facts, libero):
    sample, setup = libero
    rows = memory.table(facts, sample, setup)
    text = DOCS.read_text()
    assert "\n".join(rows) in text, "regenerate with: python -m vla0.train.memory --preset libero"
