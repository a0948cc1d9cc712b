"""Checkpoints and the run folder as GPU runs, FSDP and several nodes see them, checked on the CPU.

A stub accelerator on the ``meta`` device stands for a GPU run: each collective asserts that its
tensor lives on ``accelerator.device`` (NCCL has no CPU tensors), and a model moved to ``meta``
stands for one that fills the card (a LoRA merge must not copy it there). FSDP's full-state
savers, which cannot run on the CPU, are replaced by what they write on one process. Two gloo
processes check the start-up refusal of ranks that do not share rank 0's run folder, the
checkpoint folder every rank must see, and the process group destroyed at exit.
"""

import copy
import errno
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import make_policy_config
from safetensors.torch import load_file

ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}


class MetaAccelerator:
    """What ``save_checkpoint`` and ``check_shared_folder`` use of an Accelerator on a GPU run:
    the device is ``meta``, so a collective handed a CPU tensor (a crash under NCCL) fails here."""

    device = torch.device("meta")
    is_main_process = True
    process_index = 0

    def __init__(self, state_dict=None, num_processes: int = 2):
        self.state_dict = state_dict
        self.num_processes = num_processes
        self.collectives = []

    def _check(self, what: str, tensor: torch.Tensor) -> None:
        assert tensor.device == self.device, f"{what} on a {tensor.device} tensor (NCCL: no backend for it)"
        self.collectives.append(what)

    def reduce(self, tensor, reduction="sum"):
        self._check("reduce", tensor)
        return torch.zeros(tensor.shape, dtype=tensor.dtype)  # every process agrees: nothing failed

    def gather(self, tensor):
        self._check("gather", tensor)
        return torch.zeros((self.num_processes, *tensor.shape[1:]), dtype=tensor.dtype)  # identical views

    def wait_for_everyone(self):
        pass

    def get_state_dict(self, module):
        return self.state_dict

    def unwrap_model(self, module):
        return module

    def save_state(self, folder):
        Path(folder).mkdir(parents=True, exist_ok=True)


def _fresh_model(model_dir):
    from vla0.model.vlm import VLA0Model

    return VLA0Model.from_pretrained(str(model_dir), make_policy_config(model_dir))


def test_checkpoint_collectives_carry_tensors_on_the_accelerator_device(tiny_model, tmp_path):
    from vla0.train.run_folder import save_checkpoint

    acc = MetaAccelerator(tiny_model.loss_module.state_dict())
    save_checkpoint(acc, tiny_model.loss_module, tiny_model, tmp_path, 1, keep_last=0, lora=False)
    assert acc.collectives == ["gather", "gather"]  # can every rank write? then: did every rank write?
    last = tmp_path / "checkpoints" / "last"
    assert last.resolve().name == "step_000001" and (last / "model.safetensors").is_file()


def test_a_gathered_state_dict_stores_the_tied_embedding_once(tiny_model, tmp_path):
    """FSDP's full state dict holds a clone under each name, so the output layer Qwen ties to its input
    embedding would be written twice (transformers dedupes by storage); loading ties them again."""
    from vla0.model.vlm import VLA0Model
    from vla0.train.run_folder import save_checkpoint

    cloned = {k: v.detach().clone() for k, v in tiny_model.loss_module.state_dict().items()}  # as FSDP gathers
    save_checkpoint(MetaAccelerator(cloned), tiny_model.loss_module, tiny_model, tmp_path, 1, keep_last=0, lora=False)
    ckpt = tmp_path / "checkpoints" / "step_000001"
    saved = load_file(str(ckpt / "model.safetensors"))
    assert "lm_head.weight" not in saved and any(k.endswith("embed_tokens.weight") for k in saved)
    loaded = VLA0Model.from_pretrained(str(ckpt), tiny_model.config)
    head, embed = loaded.vlm.get_output_embeddings().weight, loaded.vlm.get_input_embeddings().weight
    assert torch.equal(head, embed) and torch.equal(head, tiny_model.vlm.get_input_embeddings().weight)


def test_any_exception_while_writing_a_checkpoint_is_one_line_naming_the_process(tiny_model, tmp_path, monkeypatch):
    """Not only a full disk: a TypeError from deep inside a save (FSDP units that cannot be copied, say)
    must reach every rank as a ``UserError``, never kill one rank alone with a traceback."""
    from accelerate import Accelerator

    import vla0.train.checkpoints as checkpoints
    from vla0.errors import UserError

    acc = Accelerator(cpu=True)  # one process: its gather returns this rank's own flag
    checkpoints.save_checkpoint(acc, tiny_model.loss_module, tiny_model, tmp_path, 1, keep_last=0, lora=False)

    def broken(*args, **kwargs):
        raise TypeError("cannot pickle 'module' object")

    monkeypatch.setattr(checkpoints, "_write_policy", broken)
    with pytest.raises(UserError) as e:
        checkpoints.save_checkpoint(acc, tiny_model.loss_module, tiny_model, tmp_path, 2, keep_last=0, lora=False)
    line = str(e.value)
    assert "\n" not in line and "process 0: TypeError: cannot pickle 'module' object" in line
    assert "the last checkpoint" in line and "step_000001 is intact" in line
    assert [p.name for p in (tmp_path / "checkpoints").iterdir() if p.name.startswith("step_")] == ["step_000001"]
    assert not (tmp_path / "checkpoints" / ".tmp-step_000002").exists()


def test_start_up_check_gathers_a_tensor_on_the_accelerator_device(tmp_path):
    from vla0.train.run_folder import SHARED_PROBE, check_shared_folder

    acc = MetaAccelerator()
    check_shared_folder(acc, tmp_path / "run")
    assert acc.collectives == ["gather"]
    assert not (tmp_path / "run" / SHARED_PROBE).exists()  # rank 0 removes its probe once all have read it
    one = MetaAccelerator(num_processes=1)
    check_shared_folder(one, tmp_path / "solo")
    assert one.collectives == [] and not (tmp_path / "solo").exists()  # one process: nothing to check


def test_a_lora_checkpoint_merges_on_the_cpu_not_on_the_models_device(tiny_model_dir, tmp_path):
    """The live model sits on ``meta`` (a card with no room for a second copy): the merged weights
    must come from the gathered state dict, copied to the CPU, and equal peft's own merge."""
    from peft import LoraConfig, get_peft_model

    from vla0.train.lora import lora_targets
    from vla0.train.run_folder import ADAPTERS, STATE_DIR, save_checkpoint

    model = _fresh_model(tiny_model_dir)
    model.vlm = get_peft_model(model.vlm, LoraConfig(r=4, lora_alpha=8, target_modules=lora_targets(model.vlm)))
    model.loss_module.vlm = model.vlm
    torch.manual_seed(0)
    with torch.no_grad():
        for name, p in model.vlm.named_parameters():
            if "lora_B" in name:
                p.normal_(0, 0.1)  # peft starts B at zero: a merge of zeros would prove nothing
    copy.deepcopy(model.vlm).merge_and_unload().save_pretrained(tmp_path / "expected")  # peft's merge, as before
    expected = load_file(str(tmp_path / "expected" / "model.safetensors"))
    state = {k: v.clone() for k, v in model.loss_module.state_dict().items()}
    before = {k: v.clone() for k, v in state.items()}
    model.loss_module.to("meta")
    model.vlm.get_base_model().tie_weights()  # .to("meta") gave each tied name a tensor of its own

    save_checkpoint(MetaAccelerator(state), model.loss_module, model, tmp_path, 3, keep_last=0, lora=True,
                    base_model=str(tiny_model_dir))  # fmt: skip
    ckpt = tmp_path / "checkpoints" / "step_000003"
    saved = load_file(str(ckpt / "model.safetensors"))
    assert saved and not any("lora" in k for k in saved)
    q = next(k for k in saved if k.endswith("self_attn.q_proj.weight") and "visual" not in k)
    assert set(saved) == set(expected)
    for key, value in saved.items():
        assert torch.equal(value, expected[key]), key
    assert not torch.equal(saved[q], load_file(str(tiny_model_dir / "model.safetensors"))[q])  # the adapters are in
    assert all(torch.equal(state[k], before[k]) for k in state)  # the merge wrote into copies only
    adapters = load_file(str(ckpt / STATE_DIR / ADAPTERS))
    assert adapters and all("lora" in k for k in adapters)


def test_an_fsdp_checkpoint_stores_the_weights_once(tiny_model_dir, tmp_path, monkeypatch):
    """Under FSDP, Accelerate's save_state writes ``pytorch_model_fsdp.bin`` whatever the hooks say.
    Its FSDP gathers cannot run on the CPU: they are replaced by what they do on one process."""
    import accelerate.accelerator as accelerate_module
    from accelerate import Accelerator
    from accelerate.utils import DistributedType

    from vla0.train.run_folder import STATE_DIR, save_checkpoint

    def save_model(plugin, acc, model, folder, i=0, **kw):
        torch.save(model.state_dict(), os.path.join(folder, "pytorch_model_fsdp.bin"))

    def load_model(plugin, acc, model, folder, i=0, **kw):
        model.load_state_dict(torch.load(os.path.join(folder, "pytorch_model_fsdp.bin")))

    def save_optimizer(plugin, acc, opt, model, folder, i=0, **kw):
        torch.save(opt.state_dict(), os.path.join(folder, "optimizer.bin"))

    def load_optimizer(plugin, acc, opt, model, folder, i=0, **kw):
        opt.load_state_dict(torch.load(os.path.join(folder, "optimizer.bin")))

    for name, fn in [("save_fsdp_model", save_model), ("load_fsdp_model", load_model),
                     ("save_fsdp_optimizer", save_optimizer), ("load_fsdp_optimizer", load_optimizer)]:  # fmt: skip
        monkeypatch.setattr(accelerate_module, name, fn)
    model = _fresh_model(tiny_model_dir)
    acc = Accelerator(cpu=True)
    optimizer = torch.optim.AdamW([p for p in model.vlm.parameters() if p.requires_grad], lr=1e-3)
    module, optimizer = acc.prepare(model.loss_module, optimizer)
    acc.register_save_state_pre_hook(lambda models, weights, folder: weights.clear())  # as train does
    for p in model.vlm.parameters():
        p.grad = torch.ones_like(p)
    optimizer.step()
    monkeypatch.setattr(acc.state, "distributed_type", DistributedType.FSDP)
    monkeypatch.setattr(acc.state, "fsdp_plugin", None, raising=False)  # read only by the savers replaced above
    monkeypatch.setattr(acc, "get_state_dict", lambda m, unwrap=True: acc.unwrap_model(m).state_dict())

    save_checkpoint(acc, module, model, tmp_path, 1, keep_last=0, lora=False)
    state_dir = tmp_path / "checkpoints" / "step_000001" / STATE_DIR
    assert not [f.name for f in state_dir.iterdir() if "pytorch_model" in f.name or "model.safetensors" in f.name]
    assert (state_dir / "optimizer.bin").is_file() and (state_dir.parent / "model.safetensors").is_file()
    saved_moments = {k: v["exp_avg"].clone() for k, v in optimizer.optimizer.state_dict()["state"].items()}
    weights = {k: v.clone() for k, v in module.state_dict().items()}
    for state in optimizer.optimizer.state.values():
        state["exp_avg"].zero_()
    with torch.no_grad():
        for p in module.parameters():
            p.add_(1.0)  # resume loads the weights from the checkpoint's root, not from training_state
    from vla0.train.run_folder import load_training_state

    load_training_state(acc, state_dir)
    restored = optimizer.optimizer.state_dict()["state"]
    assert all(torch.equal(restored[k]["exp_avg"], v) for k, v in saved_moments.items())
    assert all(torch.equal(v, weights[k] + 1.0) for k, v in module.state_dict().items() if v.is_floating_point())


@pytest.mark.parametrize("code", [errno.ENOLCK, errno.ENOSYS])
def test_a_filesystem_without_locks_is_named_in_one_line_and_the_run_goes_on(tmp_path, monkeypatch, capsys, code):
    import vla0.storage.lock as lock_module

    def no_locks(fd, op):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(lock_module.fcntl, "flock", no_locks)
    lock = lock_module.FolderLock(tmp_path / "run", "vla0 train").acquire()
    lock.release()
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"warning: cannot lock {tmp_path / 'run'}")
    fs = lock_module.filesystem_of(tmp_path)
    assert fs != "unknown" and f"({fs})" in lines[0] and errno.errorcode[code] in lines[0]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _torchrun(script: str, root: Path, *args) -> dict[int, list[str]]:
    """Run ``script root *args`` on two gloo processes; each rank's lines (its ``rank{R}.log``)."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
           "--master-port", str(_free_port()), script, str(root), *map(str, args)]  # fmt: skip
    r = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return {rank: (root / f"rank{rank}.log").read_text().splitlines() for rank in (0, 1)}


NODES_SCRIPT = """
import sys
from pathlib import Path
from accelerate import Accelerator
from vla0.config import ActionConfig, PolicyConfig
from vla0.errors import UserError
from vla0.recipe.images import ImageConfig
from vla0.model.vlm import VLA0Model
from vla0.train.run_folder import SHARED_PROBE, STATE_DIR, TRAINER_STATE, check_shared_folder, save_checkpoint

acc = Accelerator(cpu=True)
rank, root = acc.process_index, Path(sys.argv[1])

def attempt(what, fn):
    try:
        fn()
        said = "ok"
    except UserError as e:
        said = f"refused: {e}"
    with open(root / f"rank{rank}.log", "a") as f:
        f.write(f"{what}: {said}\\n")

attempt("shared", lambda: check_shared_folder(acc, root / "shared"))
attempt("local", lambda: check_shared_folder(acc, root / f"node{rank}"))  # each node its own folder
# rank 1 sees rank 0's probe (a stale cache, say) but another last checkpoint
view = root / ("view0" if rank == 0 else "view1")
if rank == 0:
    for name, step in (("view0", 4), ("view1", 2)):
        (root / name / "checkpoints" / f"step_{step:06d}" / STATE_DIR).mkdir(parents=True)
        (root / name / "checkpoints" / f"step_{step:06d}" / STATE_DIR / TRAINER_STATE).write_text("{}")
    (root / "view1" / SHARED_PROBE).symlink_to(root / "view0" / SHARED_PROBE)
acc.wait_for_everyone()
attempt("steps", lambda: check_shared_folder(acc, view))
# a checkpoint whose folder rank 1 cannot see: refused on both, no orphan folder on rank 1
cfg = PolicyConfig(model=sys.argv[2], action=ActionConfig(horizon=2, bins=10, low=[-1.0] * 2, high=[1.0] * 2),
                   images=ImageConfig(cameras=["image"], size=56))
model = VLA0Model.from_pretrained(sys.argv[2], cfg)
module = acc.prepare(model.loss_module)
real_save_state = acc.save_state

def save_state(*args, **kwargs):  # under FSDP: collectives that a rank which skipped them would hang
    with open(root / f"rank{rank}.log", "a") as f:
        f.write("save_state: called\\n")
    return real_save_state(*args, **kwargs)

acc.save_state = save_state
attempt("save", lambda: save_checkpoint(acc, module, model, root / f"ckpt{rank}", 1, keep_last=0, lora=False))
acc.wait_for_everyone()
acc.end_training()  # the process group down before exit: gloo's threads left running abort a rank at exit
"""


@pytest.mark.slow
def test_ranks_that_do_not_share_rank_0s_run_folder_are_refused(tiny_model_dir, tmp_path):
    script = tmp_path / "nodes.py"
    script.write_text(NODES_SCRIPT)
    logs = _torchrun(str(script), tmp_path, tiny_model_dir)
    said = {f"{line.split(': ', 1)[0]} rank{rank}": line.split(": ", 1)[1] for rank in logs for line in logs[rank]}
    assert said["shared rank0"] == said["shared rank1"] == "ok"
    for rank in (0, 1):
        assert said[f"local rank{rank}"].startswith("refused: process(es) [1] do not see the run folder")
        assert "--train.out on a filesystem that every node mounts" in said[f"local rank{rank}"]
        assert said[f"steps rank{rank}"].startswith("refused: the processes find different last checkpoints")
        assert "(step 2, step 4)" in said[f"steps rank{rank}"]
    assert "process 1: cannot see the folder rank 0 made" in said["save rank1"]
    assert "process(es) [1] failed to write their part" in said["save rank0"]
    assert "save_state rank0" not in said and "save_state rank1" not in said  # all agreed first: none went on
    assert not (tmp_path / "ckpt1" / "checkpoints").exists()  # rank 1 wrote no orphan of its own
    assert not list((tmp_path / "ckpt0" / "checkpoints").iterdir())  # nothing published, nothing left


EXIT_SCRIPT = """
import os
import sys
from pathlib import Path
import torch
from vla0.train.dataset import DataConfig
from vla0.errors import UserError
from vla0.train.loop import RunConfig, TrainConfig, train

root = Path(sys.argv[1])
cfg = RunConfig(data=DataConfig(dataset=sys.argv[2]), train=TrainConfig(out=str(root / "run"), steps=1))
with open(root / f"rank{os.environ['RANK']}.log", "a") as f:
    try:
        train(cfg)
    except UserError as e:
        f.write(f"refused: {e}\\n")
    f.write(f"initialized after train: {torch.distributed.is_initialized()}\\n")
"""


@pytest.mark.slow
def test_train_destroys_the_process_group_at_exit(tmp_path):
    script = tmp_path / "exit.py"
    script.write_text(EXIT_SCRIPT)
    logs = _torchrun(str(script), tmp_path, tmp_path / "no-such-dataset")
    for lines in logs.values():  # the run failed (a missing dataset): the group goes all the same
        assert len(lines) == 2 and lines[0].startswith("refused: dataset") and "not found" in lines[0], lines
        assert lines[1] == "initialized after train: False"
