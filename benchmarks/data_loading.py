"""Reading training frames: lerobot's delta_timestamps query against vla0's FutureActions.

A training sample is frame t with the actions t .. t+H-1. Lerobot's ``delta_timestamps``
query reads those H rows whole (datasets' column indexing formats every column), so for a
dataset that stores images it also decodes every camera image of the H - 1 rows ahead.
``vla0.train.dataset.FutureActions`` reads frame t alone and takes the actions from the action
column held in memory. Both are timed in one run, interleaved frame by frame on the same
random frames, after checking that they return identical tensors.

    vla0 demos metaworld --tasks button-press-topdown-v3,drawer-open-v3 --episodes 40 \\
        --out runs/qs-demos --image-size 112 --cameras corner,topview
    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/data_loading.py runs/qs-demos --frames 300
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset", help="a LeRobot dataset folder (e.g. the quickstart's demos)")
    ap.add_argument("--horizon", type=int, default=4)
    ap.add_argument("--frames", type=int, default=300, help="random frames to read with each")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from vla0.train.dataset import DataConfig, load_lerobot, open_dataset, open_frames

    _, info = open_dataset(DataConfig(dataset=args.dataset, allow_constant_dims=True), None, horizon=args.horizon)
    ours = open_frames(info, args.horizon)
    delta = {info.action_key: [k / info.fps for k in range(args.horizon)]}
    theirs = load_lerobot(info.repo_id, info.root, delta_timestamps=delta, video_backend="pyav", return_uint8=True)
    frames = np.random.default_rng(0).integers(0, len(ours), args.frames)
    spent = {"lerobot delta_timestamps": 0.0, "vla0 FutureActions": 0.0}
    for i in frames:
        t0 = time.perf_counter()
        a = theirs[int(i)]
        t1 = time.perf_counter()
        b = ours[int(i)]
        t2 = time.perf_counter()
        spent["lerobot delta_timestamps"] += t1 - t0
        spent["vla0 FutureActions"] += t2 - t1
        for key, value in b.items():
            same = torch.equal(value, a[key]) if isinstance(value, torch.Tensor) else value == a[key]
            assert same, f"frame {i}: {key} differs"
    print(f"{args.dataset}: {len(ours)} frames, {len(info.cameras)} camera(s), H = {args.horizon}; "
          f"{args.frames} random frames, identical tensors from both")  # fmt: skip
    print("| reader | ms per frame |\n|---|---|")
    for name, s in spent.items():
        print(f"| {name} | {1000 * s / args.frames:.1f} |")


if __name__ == "__main__":
    main()
