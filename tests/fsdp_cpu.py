"""``vla0 train`` under real FSDP on the CPU: ``python tests/fsdp_cpu.py --train.fsdp true ...``.

Accelerate applies its FSDP plugin only on GPU backends (a CPU run stays plain DDP or one process),
but torch's FSDP1 itself runs on the CPU over gloo. This script starts a one-process gloo group,
lets ``vla0.train.loop._make_accelerator`` build its accelerator as on a GPU machine (CUDA reported
available while it runs, so the ``--train.fsdp`` guard passes and the plugin is vla0's own), and
keeps the plugin that Accelerate would drop: ``prepare`` then wraps the model in FSDP, and the
run trains, validates, checkpoints and resumes through the same code a GPU run does.
"""

import os
import sys
from unittest import mock

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import accelerate  # noqa: E402
import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402
from accelerate.state import PartialState  # noqa: E402
from accelerate.utils import DistributedType  # noqa: E402

import vla0.train.loop  # noqa: E402
from vla0.cli import main  # noqa: E402


class CpuFsdpAccelerator(accelerate.Accelerator):
    """Accelerate's own Accelerator on the CPU, with the FSDP plugin it was given kept."""

    def __init__(self, *args, fsdp_plugin=None, cpu=False, **kwargs):
        assert fsdp_plugin is not None, "run with --train.fsdp true"
        super().__init__(*args, cpu=True, **kwargs)
        self.state.distributed_type = DistributedType.FSDP
        PartialState._shared_state["distributed_type"] = DistributedType.FSDP
        # FSDP computes on "cpu": a device_id of "cpu:0" (Accelerate's, under torchrun) is refused
        self.state.device = PartialState._shared_state["device"] = torch.device("cpu")
        if self.state.mixed_precision != "no":
            fsdp_plugin.set_mixed_precision(self.state.mixed_precision)
        self.state.fsdp_plugin = fsdp_plugin

    def prepare_model(self, model, *args, **kwargs):
        model = super().prepare_model(model, *args, **kwargs)
        print(f"fsdp_cpu: prepared {type(model).__name__}", flush=True)  # the test checks FSDP wrapped it
        return model


def make_accelerator(cfg, _real=vla0.train.loop._make_accelerator):
    with mock.patch.object(torch.cuda, "is_available", return_value=True), \
            mock.patch.object(accelerate, "Accelerator", CpuFsdpAccelerator):  # fmt: skip
        return _real(cfg)


if __name__ == "__main__":
    if "RANK" not in os.environ:  # one process; under torchrun, its environment
        os.environ.update(RANK="0", WORLD_SIZE="1", MASTER_ADDR="127.0.0.1")
        os.environ.setdefault("MASTER_PORT", "29517")
    dist.init_process_group("gloo")
    vla0.train.loop._make_accelerator = make_accelerator
    sys.exit(main(sys.argv[1:]))
