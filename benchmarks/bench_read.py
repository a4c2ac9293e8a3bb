"""Ray Data's two Parquet readers in one of our passes (`orchestration.fanout.map_split`), on a
tiny split and on the default run's: the V2 datasource (Ray 2.61's default, which `map_split`
uses) against the V1 one. Measured in one run on this machine.

The V2 reader starts 8 footer-reading actors for every read (a Python process each, which Ray
starts two at a time on 2 CPUs); V1 reads the footers without them. The actors here cost what
the stages' actors cost to start (torch imported) and nothing per row, so a pass is its reads,
its fixed cost and the transfer of the rows. One Ray session; a first pass starts its worker
processes; then `--pairs` pairs per split, the readers alternating (V2 first in odd pairs).
Prints every pass's wall time, and per split the medians and their ratio.

    python -m benchmarks.bench_read [--pairs 3] [--scenes 2000]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_DATA_DISABLE_PROGRESS_BARS", "1")

import numpy as np
import ray
import ray.data

from orchestration import cluster
from orchestration.config import RayConfig, load
from orchestration.fanout import map_split
from orchestration.prepare import prepare
from orchestration.run import data_dir

READERS = {"V2 (Ray's default, ours)": True, "V1": False}


class Count:
    """An actor that costs what the stages' cost to start (torch imported) and nothing per row."""

    def __init__(self, threads: int) -> None:
        import torch

        torch.set_num_threads(threads)

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"rows": np.array([len(batch["hist_xy"])])}


def one_pass(split: dict, v2: bool) -> float:
    """Wall seconds of one pass over `split` with 2 actors, read by the V2 or the V1 reader."""
    ctx = ray.data.DataContext.get_current()
    ctx.use_datasource_v2 = v2  # read when the read is planned, in map_split
    t0 = time.perf_counter()
    ds = map_split(split, ["hist_xy"], Count, {}, actors=2, cpus_per_actor=0.5, batch_size=128)
    rows = sum(int(b["rows"].sum()) for b in ds.iter_batches(batch_size=None))
    if rows != split["examples"]:
        raise SystemExit(f"{rows} rows, expected {split['examples']}")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--scenes", type=int, default=2000, help="the default run's world")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-read-") as out:  # removed at the end
        splits = {}
        worlds = {"tiny": ["preset=tiny"], "default": [f"data.num_scenes={args.scenes}"]}
        for name, overrides in worlds.items():
            cfg = load([*overrides, f"output={out}/{name}"])
            splits[name] = prepare(cfg, data_dir(cfg))["splits"]["train"]
        cluster.start(RayConfig(num_cpus=2))
        one_pass(splits["tiny"], True)  # starts the session's first worker processes
        print("| split | train rows | pair | reader | wall s |")
        print("|---|---|---|---|---|")
        walls = {(s, r): [] for s in splits for r in READERS}
        for name, split in splits.items():
            for pair in range(args.pairs):
                order = list(READERS.items())
                for reader, v2 in order if pair % 2 == 0 else order[::-1]:
                    wall = one_pass(split, v2)
                    walls[name, reader].append(wall)
                    print(f"| {name} | {split['examples']} | {pair + 1} | {reader} | {wall:.2f} |")
        ray.shutdown()
    for name in splits:
        med = {r: statistics.median(walls[name, r]) for r in READERS}
        cells = ", ".join(f"{r} {m:.2f} s" for r, m in med.items())
        v2, v1 = med.values()
        print(f"{name}: median {cells}; V2 / V1 = {v2 / v1:.2f}")


if __name__ == "__main__":
    main()
