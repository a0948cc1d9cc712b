"""The static-shape decode path side by side: eager (dynamic cache), static-cache eager, compiled.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/static_decode.py [--chunks 5]

A tiny random Qwen2.5-VL with the real vocabulary at the paper's LIBERO shapes (two 224 px
cameras tiled, H 8, D 7, B 1000) under the grammar constraint, so every chunk is 56 numbers,
224 tokens, batch 1. Two decodes: greedy (a one-token forward per token) and speculative with a
perfect draft (the observation's own greedy text: the prefill and one verify forward). Each
method decodes the same pre-encoded observations; the first call of the compiled method
compiles (its wall time is reported apart), then every method is timed on ``--chunks``
observations: the median ms per chunk. The texts are checked equal to eager's.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--chunks", type=int, default=5)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    from torch._dynamo.utils import counters

    from vla0.config import ActionConfig, PolicyConfig
    from vla0.model.vlm import VLA0Model
    from vla0.recipe.images import ImageConfig
    from vla0.testing.tiny import TinyModelConfig, make_tiny_model

    folder = make_tiny_model(Path(tempfile.mkdtemp()) / "tiny", TinyModelConfig())
    cfg = PolicyConfig(model=str(folder), action=ActionConfig(8, 1000, [-1.0] * 7, [1.0] * 7),
                       images=ImageConfig(cameras=["image", "wrist_image"], size=224), constraint="grammar")  # fmt: skip
    model = VLA0Model.from_pretrained(str(folder), cfg, dtype=torch.float32, device="cpu")
    model.vlm.eval()
    rng = np.random.default_rng(0)
    obs = [
        {"images": {c: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for c in ("image", "wrist_image")},
         "instruction": "put the bowl on the plate"}
        for _ in range(args.chunks + 1)
    ]  # fmt: skip
    batches = [model.collate([model.encode(o)], padding_side="left") for o in obs]
    methods = {"eager (dynamic cache)": {}, "static cache, eager": {"static": True}, "compiled": {"compile": True}}
    texts: dict[tuple[str, str], list] = {}
    rows = []
    for decode in ("greedy", "speculative"):
        for name, kwargs in methods.items():
            times, out, graphs = [], [], counters["stats"]["unique_graphs"]
            for i, batch in enumerate(batches):
                drafts = None
                if decode == "speculative":
                    drafts = [model.tokenizer.decode(texts[("greedy", "eager (dynamic cache)")][i]).split()]
                start = time.perf_counter()
                ids, stats = model.decode_ids(dict(batch), drafts=drafts, **kwargs)
                times.append(1000 * (time.perf_counter() - start))
                out.append(ids[0])
            texts[(decode, name)] = out
            same = out == texts[(decode, "eager (dynamic cache)")]
            first = f"{times[0] / 1000:.1f} s" if name == "compiled" else "-"
            rows.append((decode, name, statistics.median(times[1:]), first, stats[0].forward_passes,
                         counters["stats"]["unique_graphs"] - graphs, same))  # fmt: skip
            print(rows[-1], flush=True)
    print("\n| decode | method | median ms / chunk | first call (compiles) | forwards / chunk | graphs compiled | "
          "same tokens as eager |\n|---|---|---|---|---|---|---|")  # fmt: skip
    for decode, name, ms, first, fwd, graphs, same in rows:
        print(f"| {decode} | {name} | {ms:.0f} | {first} | {fwd} | {graphs if name == 'compiled' else '-'} | {same} |")
    print(
        f"\ntorch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs, "
        f"load {os.getloadavg()[0]:.1f}"
    )


if __name__ == "__main__":
    main()
