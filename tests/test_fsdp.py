"""Training as it runs on GPUs, checked on the CPU: real FSDP (torch's FSDP1 on gloo, through
Accelerate's own ``prepare``; ``tests/fsdp_cpu.py`` keeps the plugin Accelerate drops on the CPU),
the plugin vla0 builds (inspected with CUDA reported available), the process-group timeout, the
validation copy's device and dtype, and weights loaded straight onto the device."""

import json
import os
import subprocess
import sys
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import torch
from conftest import make_policy_config, random_sample
from fsdp_cpu import make_accelerator
from lerobot_utils import make_dataset

from vla0.train.loop import TrainConfig, _make_accelerator
from vla0.train.lora import add_lora

HERE = Path(__file__).parent
ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}


class Recorded:
    """Stands in for ``accelerate.Accelerator`` (which would need a GPU here): keeps its arguments."""

    num_processes = 1

    def __init__(self, **kwargs):
        self.kwargs = kwargs


def _accelerator_arguments(cfg: TrainConfig, bf16: bool = True) -> dict:
    """What ``_make_accelerator`` passes to Accelerate on a GPU machine (CUDA reported available;
    ``bf16``: whether the GPU computes bf16 natively)."""

    def is_bf16_supported(including_emulation=True):
        assert including_emulation is False, "an emulated bf16 (V100, T4) must not count"
        return bf16

    with mock.patch.object(torch.cuda, "is_available", return_value=True), \
            mock.patch.object(torch.cuda, "is_bf16_supported", is_bf16_supported), \
            mock.patch("accelerate.Accelerator", Recorded):  # fmt: skip
        return _make_accelerator(cfg).kwargs


def test_the_fsdp_plugin_keeps_the_original_parameters_and_float32_buffers():
    from accelerate.utils import InitProcessGroupKwargs

    kwargs = _accelerator_arguments(TrainConfig(fsdp=True, mixed_precision="bf16"))
    plugin = kwargs["fsdp_plugin"]
    assert plugin.fsdp_version == 1 and plugin.use_orig_params is True  # the optimizer's tensors are the model's
    assert plugin.auto_wrap_policy is not None and plugin.state_dict_type.name == "FULL_STATE_DICT"
    assert plugin.backward_prefetch.name == "BACKWARD_PRE"  # Accelerate's own default is None: no prefetch
    plugin.set_mixed_precision(kwargs["mixed_precision"])  # what AcceleratorState does with the plugin
    policy = plugin.mixed_precision_policy
    assert policy.param_dtype == torch.bfloat16  # the blocks compute in bf16 ...
    assert policy.buffer_dtype == torch.float32  # ... but RoPE's inv_freq stays float32, as in inference
    assert policy.reduce_dtype == torch.float32
    # the other ranks wait while the main process writes a checkpoint: longer than NCCL's 10 minutes
    (timeout,) = [h.timeout for h in kwargs["kwargs_handlers"] if isinstance(h, InitProcessGroupKwargs)]
    assert timeout.total_seconds() >= 3600


def test_lora_under_fsdp_on_one_process_is_refused_before_the_model_loads():
    from vla0.errors import UserError

    with pytest.raises(UserError, match="needs two or more processes"):
        _accelerator_arguments(TrainConfig(fsdp=True, lora_rank=4))


def test_gradient_accumulation_under_fsdp_reduces_every_micro_batch():
    """FSDP's no_sync keeps whole unsharded gradients on every rank until the last micro-batch."""
    fsdp = _accelerator_arguments(TrainConfig(fsdp=True, grad_accum=4))["gradient_accumulation_plugin"]
    ddp = _accelerator_arguments(TrainConfig(grad_accum=4))["gradient_accumulation_plugin"]
    assert (fsdp.num_steps, fsdp.sync_each_batch) == (4, True)
    assert (ddp.num_steps, ddp.sync_each_batch) == (4, False)  # DDP's no_sync costs nothing: kept


@pytest.mark.parametrize("fsdp, where", [(True, "cpu"), (False, "meta")])
def test_under_fsdp_the_model_loads_on_the_cpu_and_fsdp_moves_each_block(tiny_model_dir, fsdp, where):
    """Every rank loading the float32 model onto its GPU before sharding holds the whole of it there."""
    import types

    from accelerate.utils import DistributedType

    from vla0.config import PolicyConfig
    from vla0.model.vlm import VLA0Model
    from vla0.train import loop
    from vla0.train.config import RunConfig

    class Stub:  # the main process of a launch on `meta`: whatever is placed on the device shows
        num_processes, mixed_precision, is_main_process, device = 1, "bf16", True, torch.device("meta")
        distributed_type = DistributedType.FSDP if fsdp else DistributedType.MULTI_GPU
        state = types.SimpleNamespace(fsdp_plugin=None)

        def prepare(self, x):
            return x

        def register_for_checkpointing(self, *objects):
            pass

        register_save_state_pre_hook = register_load_state_pre_hook = register_for_checkpointing

    cfg = RunConfig(policy=PolicyConfig.from_dict(make_policy_config(tiny_model_dir).to_dict()), train=TrainConfig())
    plan = loop._Plan(None, np.arange(8), np.empty(0, int), 3, str(tiny_model_dir))
    real, placed = VLA0Model.from_pretrained, []

    def load(path, config, dtype, device):
        placed.append(torch.device(device).type)
        return real(path, config, dtype=dtype)

    with mock.patch.object(VLA0Model, "from_pretrained", side_effect=load):
        loop._setup_model(cfg, Stub(), plan, None)
    assert placed == [where]


def test_auto_precision_is_bf16_only_where_the_gpu_has_it(capsys):
    assert _accelerator_arguments(TrainConfig(), bf16=True)["mixed_precision"] == "bf16"
    assert _accelerator_arguments(TrainConfig(), bf16=False)["mixed_precision"] == "fp16"  # V100, T4
    from vla0.model.devices import auto_precision

    _accelerator_arguments(TrainConfig(), bf16=False)
    said = [line for line in capsys.readouterr().err.splitlines() if "no native bf16" in line]
    assert len(said) == 1  # said once per process
    assert _accelerator_arguments(TrainConfig(mixed_precision="no"), bf16=True)["mixed_precision"] == "no"
    assert auto_precision() == auto_precision("cpu") == "no"  # this machine, the CPU: float32


def test_the_policy_takes_a_torch_device_and_runs_in_bf16_only_where_it_is_native(tiny_model, tmp_path):
    from vla0.model.vlm import VLA0Model
    from vla0.policy.local import Policy

    tiny_model.save_pretrained(tmp_path / "ckpt")
    policy = Policy.from_pretrained(tmp_path / "ckpt", device=torch.device("cpu"))
    assert policy.model.device == torch.device("cpu") and next(policy.model.vlm.parameters()).dtype == torch.float32

    asked, real = [], VLA0Model.from_pretrained

    def load_on_the_cpu(path, config, dtype=None, device=None, strict=None):  # records what a GPU would get
        asked.append((torch.device(device), dtype))
        return real(path, config, dtype=dtype, device="cpu", strict=strict)

    for bf16, expected in ((True, torch.bfloat16), (False, torch.float32)):  # V100, T4: float32, not fp16
        with mock.patch.object(torch.cuda, "is_available", return_value=True), \
                mock.patch.object(torch.cuda, "is_bf16_supported", return_value=bf16), \
                mock.patch.object(VLA0Model, "from_pretrained", load_on_the_cpu):  # fmt: skip
            Policy.from_pretrained(tmp_path / "ckpt", device=torch.device("cuda"))
        assert asked.pop() == (torch.device("cuda"), expected)


def test_load_vlm_reads_the_weights_straight_onto_the_device(tiny_model_dir):
    from transformers import AutoModelForImageTextToText

    from vla0.model.vlm import load_vlm

    seen, real = [], AutoModelForImageTextToText.from_pretrained

    def spy(*args, **kwargs):  # the model as transformers hands it over, before vla0 touches it
        out = real(*args, **kwargs)
        vlm = out[0] if isinstance(out, tuple) else out
        seen.append({p.device.type for p in vlm.parameters()} | {p.dtype for p in vlm.parameters()})
        return out

    with mock.patch.object(AutoModelForImageTextToText, "from_pretrained", spy):
        vlm, _ = load_vlm(str(tiny_model_dir), dtype=torch.bfloat16, device=torch.device("meta"))
    assert seen == [{"meta", torch.bfloat16}]  # never a full copy in host memory on the way
    assert {p.device.type for p in vlm.parameters()} == {"meta"}
    assert {b.dtype for b in vlm.buffers()} == {torch.float32}  # RoPE's inv_freq as transformers keeps it


class _FsdpStub:
    """The main process of an FSDP run on a GPU: ``device`` is meta so that nothing can silently
    run on the CPU; the gathered state dict is the model's own."""

    def __init__(self):
        from accelerate.utils import DistributedType

        self.distributed_type, self.device, self.mixed_precision = DistributedType.FSDP, torch.device("meta"), "bf16"
        self.is_main_process = True

    def get_state_dict(self, module):
        return module.state_dict()


@pytest.mark.filterwarnings("ignore:for vlm:UserWarning")  # loading weights into meta tensors is a no-op
@pytest.mark.parametrize("launcher", ["FSDP", "MULTI_GPU", "NO"])
@pytest.mark.parametrize("precision, dtype", [("bf16", torch.bfloat16), ("no", torch.float32), ("fp16", torch.float32)])
def test_every_launcher_validates_a_copy_on_the_device_in_one_dtype(tiny_model_dir, monkeypatch, tmp_path, launcher,
                                                                    precision, dtype):  # fmt: skip
    """FSDP, DDP and one GPU validate alike: a copy from the (gathered) state dict, on the main
    process's device, in the training dtype (fp16: float32, where fp16 overflows), recorded."""
    from accelerate.utils import DistributedType

    import vla0.train.loop
    from vla0.model.vlm import VLA0Model

    model = VLA0Model.from_pretrained(str(tiny_model_dir), make_policy_config(tiny_model_dir))
    copies = []
    monkeypatch.setattr(vla0.train.loop, "validate", lambda copy, *args: copies.append(copy) or {})
    acc = _FsdpStub()
    acc.distributed_type, acc.mixed_precision = DistributedType[launcher], precision
    vla0.train.loop._validate(acc, model.loss_module, model, str(tiny_model_dir), TrainConfig(), None, None, None,
                              tmp_path)  # fmt: skip
    (copy,) = copies
    assert copy is not model and copy.device == torch.device("meta")
    assert {p.dtype for p in copy.vlm.parameters()} == {dtype}
    record = json.loads((tmp_path / "validation.json").read_text())
    assert record == {"dtype": str(dtype).removeprefix("torch."), "device": "meta", "weights": "copy"}


@pytest.fixture
def gloo_group(monkeypatch):
    """A one-process gloo group for real FSDP in this process (Accelerate's process-wide state is
    reset before and after: other tests in this process build plain CPU accelerators)."""
    import torch.distributed as dist
    from accelerate.state import AcceleratorState, GradientState

    def reset():
        AcceleratorState._reset_state(reset_partial_state=True)
        GradientState._reset_state()

    monkeypatch.setenv("MASTER_ADDR", "127.0.0.1")
    monkeypatch.setenv("MASTER_PORT", str(_free_port()))
    reset()
    dist.init_process_group("gloo", rank=0, world_size=1)
    try:
        yield
    finally:
        reset()
        dist.destroy_process_group()


def test_under_fsdp_bf16_the_rope_buffers_stay_float32(gloo_group, tiny_model_dir):
    from vla0.model.vlm import VLA0Model

    accelerator = make_accelerator(TrainConfig(fsdp=True, mixed_precision="bf16"))
    model = VLA0Model.from_pretrained(str(tiny_model_dir), make_policy_config(tiny_model_dir))
    module = accelerator.prepare(model.loss_module)
    batch = model.collate([model.encode(random_sample(np.random.default_rng(0), horizon=4, dims=7))])
    with torch.no_grad():
        loss = module(**batch)  # FSDP casts parameters and buffers as its policy says at the first forward
    assert torch.isfinite(loss)
    inv_freq = {name: b.dtype for name, b in module.named_buffers() if name.endswith("inv_freq")}
    assert inv_freq and set(inv_freq.values()) == {torch.float32}  # as inference keeps them


def test_lora_under_fsdp_prepares_and_the_optimizer_holds_the_prepared_parameters(gloo_group, tiny_model_dir):
    from torch.distributed.fsdp import FullyShardedDataParallel as FSDP

    from vla0.model.vlm import VLA0Model

    cpu_fsdp = make_accelerator(TrainConfig(fsdp=True, mixed_precision="no"))
    model = VLA0Model.from_pretrained(str(tiny_model_dir), make_policy_config(tiny_model_dir))
    model.vlm = model.loss_module.vlm = add_lora(model.vlm, 2)
    # FSDP1 with use_orig_params=False fails here: "Must flatten tensors with uniform requires_grad"
    module = cpu_fsdp.prepare(model.loss_module)
    assert isinstance(module, FSDP)
    from vla0.train.fsdp import prepare_for_training

    module, optimizer = prepare_for_training(cpu_fsdp, module, lambda params: torch.optim.AdamW(params, lr=1e-3))
    stepped = [p for group in optimizer.param_groups for p in group["params"]]
    trainable = [p for p in module.parameters() if p.requires_grad]
    assert trainable and len(stepped) == len(trainable)
    assert all(a is b for a, b in zip(stepped, trainable))  # the very tensors FSDP computes with
    assert all("lora_" in n for n, p in module.named_parameters() if p.requires_grad)


def test_lora_under_fsdp_computes_no_gradient_of_the_frozen_base(gloo_group, tiny_model_dir):
    """With the blocks alone as units, each block's flat parameter mixes the frozen base and the
    adapters, and backward fills a gradient the size of the whole block. Wrapped by peft's policy,
    no unit mixes the two: the gradients FSDP computes and reduces are the adapters' alone."""
    from torch.distributed.fsdp import FullyShardedDataParallel as FSDP

    from vla0.model.vlm import VLA0Model
    from vla0.train.fsdp import prepare_for_training

    cpu_fsdp = make_accelerator(TrainConfig(fsdp=True, mixed_precision="no"))
    model = VLA0Model.from_pretrained(str(tiny_model_dir), make_policy_config(tiny_model_dir))
    model.vlm = model.loss_module.vlm = add_lora(model.vlm, 2)
    module, _ = prepare_for_training(cpu_fsdp, model.loss_module, lambda params: torch.optim.AdamW(params, lr=1e-3))
    units = [u for u in FSDP.fsdp_modules(module) if u._handle is not None]
    assert all(len({p.requires_grad for p in u._handle.flat_param._params}) == 1 for u in units)  # none mixed
    rng = np.random.default_rng(0)
    batch = model.collate([model.encode(random_sample(rng)) for _ in range(2)], "right")
    module(**batch).backward()
    computed = sum(u._handle.flat_param.grad.numel() for u in units if u._handle.flat_param.grad is not None)
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    assert computed == trainable


def test_a_lora_checkpoint_under_fsdp_holds_the_adapters_and_the_merged_policy(gloo_group, tiny_model_dir, tmp_path):
    """FSDP1 wraps the inner blocks even in one process (NO_SHARD): the trainable names of the
    unwrapped module then hold ``_fsdp_wrapped_module.``, and a copy of its tree holds FSDP units.
    The checkpoint is made from the gathered state dict instead: the adapters by their ``lora_``
    names, the merged policy on a CPU copy of the base."""
    from peft import LoraConfig, get_peft_model
    from safetensors.torch import load_file
    from torch.distributed.fsdp import FullyShardedDataParallel as FSDP

    from vla0.model.vlm import VLA0Model
    from vla0.train.checkpoints import ADAPTERS, STATE_DIR, save_checkpoint
    from vla0.train.fsdp import prepare_for_training
    from vla0.train.lora import lora_targets

    cpu_fsdp = make_accelerator(TrainConfig(fsdp=True, mixed_precision="no"))
    model = VLA0Model.from_pretrained(str(tiny_model_dir), make_policy_config(tiny_model_dir))
    model.vlm = model.loss_module.vlm = add_lora(model.vlm, 2)
    torch.manual_seed(0)
    with torch.no_grad():
        for name, p in model.vlm.named_parameters():
            if "lora_B" in name:
                p.normal_(0, 0.1)  # peft starts B at zero: a merge of zeros would prove nothing
    reference = VLA0Model.from_pretrained(str(tiny_model_dir), make_policy_config(tiny_model_dir))
    reference.vlm = get_peft_model(reference.vlm, LoraConfig(r=2, lora_alpha=4, target_modules=lora_targets(reference.vlm)))
    reference.vlm.load_state_dict(model.vlm.state_dict())
    reference.vlm.merge_and_unload().save_pretrained(tmp_path / "expected")  # peft's own merge, no FSDP
    expected = load_file(str(tmp_path / "expected" / "model.safetensors"))
    module, _ = prepare_for_training(cpu_fsdp, model.loss_module, lambda params: torch.optim.AdamW(params, lr=1e-3))
    assert any(isinstance(m, FSDP) for m in module.modules())
    assert any("_fsdp_wrapped_module" in n for n, _ in cpu_fsdp.unwrap_model(module).named_parameters())

    save_checkpoint(cpu_fsdp, module, model, tmp_path / "run", 1, keep_last=0, lora=True, base_model=str(tiny_model_dir))
    ckpt = tmp_path / "run" / "checkpoints" / "step_000001"
    adapters = load_file(str(ckpt / STATE_DIR / ADAPTERS))
    wanted = {n.replace("_fsdp_wrapped_module.", "") for n, p in module.named_parameters() if p.requires_grad}
    assert set(adapters) == wanted and all(".lora_" in k for k in adapters)  # what load_adapters compares with
    saved = load_file(str(ckpt / "model.safetensors"))
    assert set(saved) == set(expected)
    for key, value in saved.items():
        assert torch.allclose(value, expected[key], atol=1e-6), key
    q = next(k for k in saved if k.endswith("self_attn.q_proj.weight") and "visual" not in k)
    assert not torch.equal(saved[q], load_file(str(tiny_model_dir / "model.safetensors"))[q])  # the adapters are in


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _fsdp_train(args: list[str]) -> subprocess.CompletedProcess:
    env = {**ENV, "MASTER_PORT": str(_free_port())}
    r = subprocess.run([sys.executable, str(HERE / "fsdp_cpu.py"), "train", *args], env=env, capture_output=True,
                       text=True, timeout=900)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    assert "fsdp_cpu: prepared FullyShardedDataParallel" in r.stdout  # the model really was wrapped
    return r


@pytest.mark.slow  # ~40 s: two runs in processes of their own
def test_fsdp_trains_stores_the_weights_once_and_resumes(tiny_model_dir, tmp_path):
    data = make_dataset(tmp_path / "data", episodes=3, length=12)
    out = tmp_path / "run"
    _fsdp_train(["--preset", "debug", "--dataset", str(data), "--model", str(tiny_model_dir), "--out", str(out),
                 "--steps", "4", "--batch-size", "2", "--save-every", "2", "--train.log-every", "1",
                 "--train.threads", "1", "--train.tensorboard", "false", "--train.fsdp", "true",
                 "--train.mixed-precision", "no", "--data.val-episodes", "1", "--train.val-samples", "2"])  # fmt: skip
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if "loss" in r]
    assert len(losses) == 4 and losses[-1] < losses[0] - 0.3  # the optimizer steps what the model computes with
    assert losses == sorted(losses, reverse=True)
    assert any("val/l1" in r for r in rows)  # the FSDP validation path ran
    last = (out / "checkpoints" / "last").resolve()
    state = last / "training_state"
    assert not [f.name for f in state.iterdir() if f.name.startswith(("model", "pytorch_model"))]
    weights = (last / "model.safetensors").stat().st_size
    assert sum(f.stat().st_size for f in state.rglob("*") if f.is_file()) < 3 * weights  # Adam's moments only
    r = _fsdp_train(["--out", str(out), "--resume", "--steps", "6"])
    assert "resumed from" in r.stdout
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "loss" in r] == [1, 2, 3, 4, 5, 6]
