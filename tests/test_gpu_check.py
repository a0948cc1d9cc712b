"""benchmarks/gpu_check.py runs on the CPU as CI runs it (`--device cpu`, the tiny model), so that
the command kept for a GPU day cannot rot: torchrun training with a checkpoint and a resume, the
FSDP command line, both gradient-checkpointing steps and the three decodings all run; what needs
CUDA is skipped and says why."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


@pytest.mark.slow
def test_gpu_check_on_the_cpu(tmp_path):
    out = tmp_path / "gpu_check.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--device", "cpu", "--json", str(out)], capture_output=True,
                          text=True, timeout=900)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    record = json.loads(out.read_text())
    checks = record["checks"]
    assert record["device"] == "cpu" and record["machine"].startswith("CPU")
    resume = checks["torchrun_resume"]
    assert resume["ok"] and len(resume["losses"]) == 4  # 2 steps, a checkpoint, 2 more after --resume
    assert "needs CUDA" in checks["fsdp"]["skipped"] and checks["fsdp"]["ok"]  # its command line parsed
    memory = checks["memory"]
    assert memory["ok"] and memory["losses"][0] == pytest.approx(memory["losses"][1], rel=1e-2)
    assert "needs CUDA" in memory["skipped_figures"] and "peak_gib_with_checkpointing" not in memory
    decoding = checks["decoding"]
    assert decoding["ok"] and "need CUDA" in decoding["skipped_figures"]
    for name in ("greedy", "speculative", "one-step"):
        assert decoding[name]["ms_per_chunk"] > 0 and decoding[name]["generated_tokens_per_chunk"] > 0
    assert decoding["one-step"]["generated_tokens_per_chunk"] < decoding["greedy"]["generated_tokens_per_chunk"]
    table = proc.stdout[proc.stdout.index("| check |") :]
    assert table.count("\n| ") == 4 and "FAILED" not in table  # a row per check
    assert "| 2. FSDP on one process | skipped | " in table and "not measured: syncs per chunk need CUDA" in table


def test_gpu_check_status_and_cuda_refusal(monkeypatch):
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    gpu_check = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "gpu_check", gpu_check)  # its dataclass looks its module up
    spec.loader.exec_module(gpu_check)
    assert gpu_check.status({"ok": True}) == "passed"
    assert gpu_check.status({"skipped": "needs CUDA", "ok": True}) == "skipped"
    assert gpu_check.status({"skipped": "needs CUDA"}) == "skipped"
    assert gpu_check.status({"skipped": "needs CUDA", "ok": False}) == "FAILED"  # a skipped check that broke
    assert gpu_check.status({"ok": False, "why": "x"}) == "FAILED"
    failed = gpu_check.run_check(lambda: 1 / 0)
    assert failed["ok"] is False and failed["why"].startswith("ZeroDivisionError")
    monkeypatch.setattr(gpu_check.torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit, match="sees no CUDA device here; run with --device cpu"):
        gpu_check.main(["--device", "cuda"])
