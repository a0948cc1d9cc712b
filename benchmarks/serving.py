"""The cost of serving: the same policy called locally and through ``vla0 serve`` on one machine.

    OMP_WAIT_POLICY=PASSIVE nice .venv/bin/python benchmarks/serving.py [--calls 4] [--threads 1]

A tiny random-weight model (vocabulary 512) in the paper's LIBERO shapes: two 256 px camera
frames sent per request, cropped to 224 and tiled, H = 8, D = 7, B = 1000. Every ``act``
calls the model (ensembling v1, one step executed per call), and the random model writes its
whole 281-token budget, so each model call costs the same. Reported: the time per ``act``
locally and through the server (one client), and the throughput (acts per second over all
clients) with 1, 4 and 16 concurrent clients, the server started with ``--max-batch 1``
(no batching) and ``--max-batch 16``. The server is the real command in a subprocess;
clients are ``vla0.serve.client.PolicyClient`` in threads of this process.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

from vla0.serve.wire import pack, unpack  # noqa: E402

CAMERAS = ("image", "wrist_image")
SIDE = 256  # camera frames as LIBERO renders them


def make_checkpoint(folder: Path) -> Path:
    from vla0.config import ActionConfig, PolicyConfig
    from vla0.model.vlm import VLA0Model
    from vla0.recipe.images import ImageConfig
    from vla0.testing.tiny import TinyModelConfig, make_tiny_model

    base = make_tiny_model(folder / "tiny", TinyModelConfig(vocab_size=512))
    config = PolicyConfig(model=str(base), action=ActionConfig(8, 1000, [-1.0] * 7, [1.0] * 7),
                          images=ImageConfig(cameras=list(CAMERAS), size=224))  # fmt: skip
    VLA0Model.from_pretrained(str(base), config).save_pretrained(folder / "ckpt")
    return folder / "ckpt"


def observation(rng) -> dict:
    return {"images": {c: rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8) for c in CAMERAS},
            "instruction": "put the black bowl on the plate"}  # fmt: skip


def timed_acts(policy, obs: list[dict]) -> list[float]:
    times = []
    for o in obs:
        t0 = time.perf_counter()
        policy.act(o)
        times.append(time.perf_counter() - t0)
    return times


class Server:
    """``vla0 serve`` in a subprocess, on a free port."""

    def __init__(self, checkpoint: Path, max_batch: int, threads: int):
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "OMP_WAIT_POLICY": "PASSIVE"}
        vla0 = Path(sys.executable).with_name("vla0")
        self.proc = subprocess.Popen([str(vla0), "serve", "--policy", str(checkpoint), "--port", "0",
                                      "--max-batch", str(max_batch)],
                                     stderr=subprocess.PIPE, text=True, env=env)  # fmt: skip
        for line in self.proc.stderr:
            found = re.search(r"on (ws://[\d.]+:\d+)", line)
            if found:
                self.url = found.group(1)
                break
        else:
            raise RuntimeError(f"vla0 serve exited with {self.proc.wait()}")
        threading.Thread(target=self.proc.stderr.read, daemon=True).start()  # keep its pipe drained

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)


def wire_round_trip(url: str, obs: dict, repeats: int = 100) -> float:
    """Median seconds to send one observation, have the server decode it, and get a reply, without
    the model: a ``metadata`` request carrying the observation (the server decodes, then ignores it)."""
    from websockets.sync.client import connect

    message = pack({"kind": "metadata", "obs": obs})
    times = []
    with connect(url, compression=None, proxy=None, max_size=None) as ws:
        ws.recv()  # the metadata sent on connect
        for _ in range(repeats):
            t0 = time.perf_counter()
            ws.send(message)
            ws.recv()
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def throughput(url: str, clients: int, calls: int, rng) -> tuple[float, float]:
    """(acts per second over all clients, median seconds per act)."""
    from vla0.serve.client import PolicyClient

    conns = [PolicyClient(url, timeout=600) for _ in range(clients)]
    streams = [[observation(rng) for _ in range(calls)] for _ in range(clients)]
    times: list[list[float]] = [[] for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)

    def run(i):
        conns[i].reset()  # a new episode
        barrier.wait()
        times[i] = timed_acts(conns[i], streams[i])

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    barrier.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    for c in conns:
        c.close()
    return clients * calls / wall, statistics.median(x for ts in times for x in ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calls", type=int, default=4, help="act calls per client (default 4)")
    ap.add_argument("--latency-calls", type=int, default=10, help="act calls for the one-client latency (default 10)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads, locally and in the server (default 1)")
    args = ap.parse_args()
    import torch

    from vla0.policy.local import Policy
    from vla0.serve.client import PolicyClient

    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    checkpoint = make_checkpoint(Path(tempfile.mkdtemp(prefix="vla0-serving-")))
    local = Policy.from_pretrained(checkpoint, device="cpu")
    obs = [observation(rng) for _ in range(args.latency_calls + 1)]
    timed_acts(local, obs[:1])  # warm-up
    t0 = time.perf_counter()
    local.predict_chunks([observation(rng) for _ in range(16)])
    local_batch16 = 16 / (time.perf_counter() - t0)
    message = pack({"kind": "act", "obs": obs[0]})
    t0 = time.perf_counter()
    for _ in range(100):
        unpack(pack({"kind": "act", "obs": obs[0]}))
    codec = (time.perf_counter() - t0) / 100

    rows = []
    for max_batch in (1, 16):
        server = Server(checkpoint, max_batch, args.threads)
        try:
            with PolicyClient(server.url, timeout=600) as client:
                timed_acts(client, obs[:1])  # warm-up
                if max_batch == 1:  # local and served in turn, so that other load on the machine hits both alike
                    local.reset()
                    client.reset()
                    pairs = [(timed_acts(local, [o]), timed_acts(client, [o])) for o in obs[1:]]
                    local_act = statistics.median(a[0] for a, _ in pairs)
                    served_act = statistics.median(b[0] for _, b in pairs)
                    transit = wire_round_trip(server.url, obs[0])
            for clients in (1, 4, 16):
                rate, median = throughput(server.url, clients, args.calls, rng)
                rows.append((max_batch, clients, rate, median))
                print(f"max-batch {max_batch:2d}, {clients:2d} clients: {rate:.2f} acts/s, median act {median * 1e3:.0f} ms",
                      flush=True)  # fmt: skip
        finally:
            server.close()

    print(f"\nper act, one client ({args.latency_calls} calls, median; {args.threads} torch thread(s))\n")
    print("| | ms per act |\n|---|---|")
    print(f"| local `Policy.act` | {local_act * 1e3:.0f} |")
    print(f"| through `vla0 serve` (`PolicyClient.act`) | {served_act * 1e3:.0f} |")
    print(f"| overhead | {(served_act - local_act) * 1e3:+.0f} ({100 * (served_act / local_act - 1):+.1f}%) |")
    print(f"| the codec alone: pack + unpack of one observation ({len(message)} bytes) | {codec * 1e3:.2f} |")
    print(f"| the wire alone: send one observation, the server decodes it, reply (no model) | {transit * 1e3:.2f} |")
    print(f"\nthroughput, acts per second over all clients ({args.calls} acts per client)\n")
    print("| clients | --max-batch 1 | --max-batch 16 | median act, batched |\n|---|---|---|---|")
    by = {(b, c): (r, m) for b, c, r, m in rows}
    for clients in (1, 4, 16):
        (r1, _), (r16, m16) = by[(1, clients)], by[(16, clients)]
        print(f"| {clients} | {r1:.2f} | {r16:.2f} | {m16 * 1e3:.0f} ms |")
    print(f"\nlocal, one call of `predict_chunks` on 16 observations: {local_batch16:.2f} chunks/s "
          f"(local `act`, one at a time: {1 / local_act:.2f})")  # fmt: skip


if __name__ == "__main__":
    main()
