"""benchmarks/gpu_check.py runs on the CPU as CI runs it (`--device cpu`, the tiny model), so that
the command kept for a GPU day cannot rot: the three decodings, a validation pass, both memory
steps, torchrun training with a checkpoint and a resume and the FSDP command line all run; what
needs CUDA is skipped and says why. The quick tests run chosen checks in process: `--checks`, the
JSON written after every check (a run killed later keeps it), the syncs-per-forward arithmetic."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


@pytest.fixture
def gpu_check(monkeypatch):
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "gpu_check", module)  # its dataclass looks its module up
    spec.loader.exec_module(module)
    threads = torch.get_num_threads()
    yield module
    torch.set_num_threads(threads)  # main sets one thread on the CPU


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A --work folder whose tiny model (work/base-train) the in-process tests share."""
    return tmp_path_factory.mktemp("gpu-check-work")


def cpu_args(work, *more) -> list[str]:
    return ["--device", "cpu", "--work", str(work), *map(str, more)]


@pytest.mark.slow
def test_gpu_check_on_the_cpu(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--device", "cpu", "--out", str(tmp_path)], capture_output=True,
                          text=True, timeout=900)  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    record = json.loads((tmp_path / "gpu_check.json").read_text())
    checks = record["checks"]
    assert record["device"] == "cpu" and record["machine"].startswith("CPU") and record["pending"] == []
    assert list(checks) == ["decoding", "syncs", "validation", "memory_bf16", "memory_train", "torchrun_resume", "fsdp"]
    assert all(c["seconds"] >= 0 for c in checks.values()) and (tmp_path / "train-2.log").is_file()
    decoding = checks["decoding"]
    for name in ("greedy", "speculative", "one-step"):
        assert decoding[name]["ms_per_chunk"] > 0 and decoding[name]["generated_tokens_per_chunk"] > 0
    assert decoding["one-step"]["generated_tokens_per_chunk"] < decoding["greedy"]["generated_tokens_per_chunk"]
    assert "needs CUDA" in checks["syncs"]["skipped"]
    validation = checks["validation"]
    assert validation["ok"] and validation["samples"] == 4 and validation["validate_s"] > 0
    memory = checks["memory_bf16"]
    assert memory["ok"] and memory["losses"][0] == pytest.approx(memory["losses"][1], rel=1e-2)
    assert "needs CUDA" in memory["skipped_figures"] and "peak_gib_with_checkpointing" not in memory
    train = checks["memory_train"]
    assert train["ok"] and train["weights"] == "float32" and len(train["losses"]) == 2
    assert train["losses"][1] != train["losses"][0]  # AdamW's step moved the weights
    resume = checks["torchrun_resume"]
    assert resume["ok"] and len(resume["losses"]) == 4  # 2 steps, a checkpoint, 2 more after --resume
    assert "needs CUDA" in checks["fsdp"]["skipped"] and checks["fsdp"]["ok"]  # its command line parsed
    table = proc.stdout[proc.stdout.index("| check |") :]
    assert table.count("\n| ") == 7 and "FAILED" not in table  # a row per check
    assert "| fsdp: FSDP on one process | skipped | " in table
    assert "needs CUDA (torch.cuda.set_sync_debug_mode)" in table


def test_checks_runs_only_the_chosen_ones_in_their_order(gpu_check, work, tmp_path, monkeypatch, capsys):
    ran = []
    for name in ("syncs", "validation", "memory_bf16", "torchrun_resume", "fsdp"):
        monkeypatch.setattr(gpu_check, f"check_{name}", lambda *a, name=name: ran.append(name) or {"ok": True})
    rc = gpu_check.main(cpu_args(work, "--checks", "memory_train, decoding", "--out", tmp_path / "out"))
    assert rc == 0 and ran == []
    record = json.loads((tmp_path / "out" / "gpu_check.json").read_text())
    assert list(record["checks"]) == ["decoding", "memory_train"] and record["pending"] == []  # in the checks' order
    assert all(c["ok"] and c["seconds"] > 0 for c in record["checks"].values()) and record["model_build_s"] >= 0
    train = record["checks"]["memory_train"]  # the plan is arithmetic: there on the CPU too, beside no measurement
    assert train["optimizer"] == "AdamW (foreach)" and "peak_gib_with_checkpointing" not in train
    assert 0 < train["planned_gib_with_checkpointing"] <= train["planned_gib_without_checkpointing"]
    table = capsys.readouterr().out.split("| check |")[1]
    assert table.count("\n| ") == 2 and "| decoding: " in table and "| memory_train: " in table


def test_the_json_holds_each_finished_check_when_a_later_one_dies(gpu_check, work, tmp_path, monkeypatch):
    path = tmp_path / "record.json"  # --json: the JSON's path, kept for a release
    seen = {}

    def dies(s, model):  # as a run killed at its time limit: nothing after this point is written
        seen.update(json.loads(path.read_text()))
        raise KeyboardInterrupt

    monkeypatch.setattr(gpu_check, "check_memory_bf16", lambda s, model: 1 / 0)
    monkeypatch.setattr(gpu_check, "check_memory_train", dies)
    with pytest.raises(KeyboardInterrupt):
        gpu_check.main(cpu_args(work, "--checks", "decoding,memory_bf16,memory_train", "--json", path,
                                "--out", tmp_path / "out"))  # fmt: skip
    record = json.loads(path.read_text())
    assert record == seen and not (tmp_path / "out" / "gpu_check.json").exists()
    assert list(record["checks"]) == ["decoding", "memory_bf16"] and record["pending"] == ["memory_train"]
    assert record["checks"]["decoding"]["ok"] and record["checks"]["decoding"]["seconds"] > 0
    failed = record["checks"]["memory_bf16"]  # a check that raises is a failed row, and the run goes on
    assert failed["ok"] is False and failed["why"].startswith("ZeroDivisionError") and "traceback" in failed
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []  # written atomically


def test_an_unknown_check_is_one_line_naming_the_valid_ones(gpu_check, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert gpu_check.main(["--device", "cpu", "--checks", "decoding,bogus"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'bogus'" in err and all(name in err for name in gpu_check.NAMES)
    assert list(tmp_path.iterdir()) == []  # refused before anything ran or was written


def test_syncs_per_forward_leaves_the_prefill_out(gpu_check, work, monkeypatch):
    """With a stand-in count (2 per decode call, 1 per forward of the body), every decoding has one sync
    per forward after its prefill, and the prefill alone has 3."""
    from vla0.model.families import body_and_head

    s = gpu_check.setup_for(gpu_check.parse_args(cpu_args(work)))
    s.work = work
    model = gpu_check.in_process_model(s)
    syncs = [0]
    body_and_head(model.vlm)[1].register_forward_hook(lambda *a: syncs.__setitem__(0, syncs[0] + 1))
    decode_ids = model.decode_ids

    def counted_decode_ids(*args, **kwargs):
        syncs[0] += 2
        return decode_ids(*args, **kwargs)

    def count(fn, *args, **kwargs):
        before = syncs[0]
        fn(*args, **kwargs)
        return syncs[0] - before

    monkeypatch.setattr(model, "decode_ids", counted_decode_ids)
    monkeypatch.setattr(gpu_check, "count_syncs", count)
    s.device = "cuda"  # past the CUDA-only guard: nothing below touches torch.cuda with count replaced
    result = gpu_check.check_syncs(s, model)
    assert result["ok"] and result["prefill_syncs"] == 3
    for name in ("greedy", "speculative", "one-step"):
        assert result[name]["syncs_per_forward"] == 1.0 and result[name]["forwards_per_chunk"] > 1
    assert result["one-step"]["forwards_per_chunk"] < result["greedy"]["forwards_per_chunk"]


def test_gpu_check_status_and_cuda_refusal(gpu_check, monkeypatch):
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
