"""Wayformer training speed and size per preset, measured in one run.

Run from the repository root: `python -m benchmarks.bench_wayformer [--batch 16]`.

For every preset in the registry, on the synthetic preset's sizes (H 11, T 80, A 32, P 96 x 16,
G 8), 2 threads: parameter count, forward FLOPs per example and relative to the paper's teacher
(the paper's rel-FLOPs), and examples/s of one training step (forward, ground-truth loss,
backward) by wall clock and by process CPU time, with the matmul GFLOP/s that implies
(a training step taken as 3x the forward FLOPs).
"""

from __future__ import annotations

import argparse

import torch

from benchmarks.timing import timed
from losses.groundtruth import groundtruth_loss
from models.flops import forward_flops
from models.presets import PRESETS
from models.wayformer import Wayformer
from scenes.random_examples import random_batch
from scenes.schema import SceneSizes
from scenes.stats import compute

SIZES = SceneSizes(11, 80, 32, 96, 16, 8)
LARGE = {"paper_teacher", "paper_student"}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--large-batch", type=int, default=4, help="batch for the paper presets")
    parser.add_argument("--steps", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(0)
    print(f"sizes {SIZES}, 2 threads, training step = forward + GT loss + backward")
    print(
        f"{'preset':>14} {'params':>10} {'fwd MFLOP/ex':>13} {'rel-FLOPs':>10} {'batch':>6} "
        f"{'ex/s wall':>10} {'ex/s cpu':>9} {'GFLOP/s':>8}"
    )
    ref = None
    stats = compute([random_batch(SIZES, 256)], dt=0.1)  # scales of the benchmark's own data
    for name, cfg in PRESETS.items():
        model = Wayformer(cfg, SIZES, stats).train()
        b = args.large_batch if name in LARGE else args.batch
        batch = random_batch(SIZES, b)
        flops = forward_flops(model, batch)
        ref = flops if name == "paper_teacher" else ref

        def step(model=model, batch=batch) -> None:
            model.zero_grad(set_to_none=True)
            groundtruth_loss(model(batch), batch["fut_xy"], batch["fut_valid"]).backward()

        wall, cpu, _ = timed(step, args.steps)
        params = sum(p.numel() for p in model.parameters())
        print(
            f"{name:>14} {params:>10,} {flops / 1e6:>13.1f} {flops / ref:>9.3f}x {b:>6} "
            f"{b / wall:>10.1f} {b / cpu:>9.1f} {3 * flops * b / wall / 1e9:>8.1f}"
        )


if __name__ == "__main__":
    main()
