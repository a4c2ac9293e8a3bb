"""Where a Ray Train run's fixed cost goes on this machine: CPU seconds per Ray process over one
`fit` of a training function that only sleeps, for a plain `TorchTrainer` and for ours
(`orchestration.trainers.ShardTrainer`, which starts no Ray Data `DatasetManager`), in one run.

    python -m benchmarks.bench_trainer_overhead [--sleep 8]

A warm-up fit first starts what Ray makes once per session (the autoscaling coordinator), so
both measured fits pay only what every trainer pays. The CPU seconds are read from /proc
(Linux) for every process of the Ray instance, before and after each fit. The wall time is
split at the moment the function starts: before it, the controller, the worker group and the
train context start; after it, the report and the teardown.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_DATA_DISABLE_PROGRESS_BARS", "1")

import ray
import ray.train
from ray.train.torch import TorchTrainer

from benchmarks.ray_cpu import cpu_during
from orchestration import cluster
from orchestration.config import RayConfig
from orchestration.trainers import ShardTrainer


def _sleep(config: dict) -> None:
    with open(config["stamp"], "w") as f:  # when the function started, for the driver
        f.write(repr(time.time()))
    time.sleep(config["sleep"])
    ray.train.report({"done": 1})


def measure(
    trainer_cls: type, seconds: float, storage: str
) -> tuple[float, float, dict[str, float]]:
    """Wall seconds of one fit, of it before its function started, and the CPU seconds it cost
    per process kind."""
    stamp = os.path.join(storage, f"started-{time.time_ns()}")
    trainer = trainer_cls(
        _sleep,
        train_loop_config={"sleep": seconds, "stamp": stamp},
        scaling_config=ray.train.ScalingConfig(num_workers=1, resources_per_worker={"CPU": 1}),
        run_config=ray.train.RunConfig(name=f"overhead-{time.time_ns()}", storage_path=storage),
    )
    start = time.time()
    wall, _, cpu = cpu_during(trainer.fit, settle=2.0)  # 2 s more: the teardown
    with open(stamp) as f:
        return wall, float(f.read()) - start, cpu


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sleep", type=float, default=8.0)
    args = ap.parse_args()
    cluster.start(RayConfig(num_cpus=2))
    with tempfile.TemporaryDirectory(prefix="bench-overhead-") as storage:  # removed at the end
        measure(ShardTrainer, args.sleep, storage)  # warm-up
        runs = {name: measure(cls, args.sleep, storage) for name, cls in
                (("TorchTrainer", TorchTrainer), ("ours", ShardTrainer))}  # fmt: skip
    kinds = sorted(
        {k for *_, cpu in runs.values() for k in cpu}, key=lambda k: -runs["ours"][2].get(k, 0)
    )
    print(
        f"one fit whose function sleeps {args.sleep:g} s, 1 worker, 2 CPUs; CPU seconds by process"
    )
    print("| process | TorchTrainer | ours |")
    print("|---|---|---|")
    for kind in kinds:
        cells = [f"{runs[n][2].get(kind, 0.0):.2f}" for n in runs]
        print(f"| {kind} | {' | '.join(cells)} |")
    totals = {n: sum(cpu.values()) for n, (*_, cpu) in runs.items()}
    print(f"| **total CPU s** | {totals['TorchTrainer']:.2f} | {totals['ours']:.2f} |")
    print(f"| **fit wall s** | {runs['TorchTrainer'][0]:.1f} | {runs['ours'][0]:.1f} |")
    before = {n: start for n, (_, start, _) in runs.items()}
    after = {n: wall - before[n] - args.sleep for n, (wall, *_) in runs.items()}
    for label, part in (("before the function", before), ("after the function", after)):
        print(f"| **fit wall s {label}** | {part['TorchTrainer']:.1f} | {part['ours']:.1f} |")
    outside = {n: wall - args.sleep for n, (wall, *_) in runs.items()}
    print(
        f"ours / TorchTrainer: CPU {totals['ours'] / totals['TorchTrainer']:.2f}, "
        f"wall outside the sleep {outside['ours'] / outside['TorchTrainer']:.2f}"
    )
    ray.shutdown()


if __name__ == "__main__":
    main()
