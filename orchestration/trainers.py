"""Launching many Ray Train runs at once, each resumable and tracked in MLflow.

Why threads and not a Tuner: Ray Train V2 documents both a Tune `Tuner` over a driver function
that builds a `TorchTrainer` and plain `.fit()` calls from threads. On this 2-CPU machine two
tiny trainers took 26.7 s from threads and 46.9 s through a Tuner (and one after the other 40.1 s):
the Tuner adds a trial actor and its own scheduling for nothing we use (no search, no early
stopping). Threads keep each run an ordinary `TorchTrainer` whose placement group waits for
resources, so a cluster's autoscaler sees the pending teachers and scales up.

Every run is keyed by the hash of what produced it. Its Ray run name carries that key, so a
killed pipeline that reruns the same run resumes it from its last checkpoint (Ray's behaviour
for a reused name), while a changed config can never resume someone else's run. A finished run
leaves `<output>/models/<key>.json`; a rerun reuses it without training.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import ray
import ray.train
from ray.train.torch import TorchTrainer

from orchestration import checkpoints
from orchestration.config import TrainConfig
from orchestration.tracking import Tracker
from orchestration.training import TrainJob, train_loop
from scenes.shards import read_json, write_json


@dataclass
class Trained:
    """A finished training run: where its checkpoint is and how it ended."""

    name: str
    key: str
    checkpoint: str  # path or URI of the checkpoint folder
    metrics: dict[str, float]
    run_id: str  # the MLflow run that trained it
    reused: bool = False


@dataclass
class Launch:
    """One run to launch: `job` on `datasets` (Ray Datasets, or a factory building them)."""

    name: str
    key: str
    job: TrainJob
    stage: str
    tags: dict[str, Any]
    datasets: Callable[[], dict[str, Any]] | None = None


def storage_path(output: str) -> str:
    """Ray Train's storage: absolute for a local path (workers run elsewhere), else the URI."""
    root = f"{output.rstrip('/')}/ray"
    return root if "://" in root else str(Path(root).resolve())


def parallel_slots(train: TrainConfig) -> int:
    """How many runs fit on the cluster at once (or `train.max_parallel`)."""
    if train.max_parallel:
        return train.max_parallel
    res = ray.cluster_resources()
    if train.use_gpu:
        return max(1, int(res.get("GPU", 0) // train.num_workers))
    return max(1, int(res.get("CPU", 1) // (train.num_workers * train.cpus_per_worker)))


def _fit(launch: Launch, train: TrainConfig, output: str, tracker: Tracker) -> Trained:
    record_path = f"{output}/models/{launch.key}.json"
    record = read_json(record_path)
    if record is not None:
        checkpoints.spec(record["checkpoint"])  # one line if it predates today's models
        ref = tracker.child(launch.name, launch.stage, reused="true", key=launch.key, **launch.tags)
        ref.log_metrics(record["metrics"])
        tracker.client.log_param(ref.run_id, "checkpoint", record["checkpoint"])
        tracker.finish(ref)
        return Trained(**{**record, "run_id": ref.run_id, "reused": True})

    ref = tracker.child(launch.name, launch.stage, key=launch.key, **launch.tags)
    job = launch.job
    job.run = ref
    trainer = TorchTrainer(
        train_loop,
        train_loop_config={"job": job},
        scaling_config=ray.train.ScalingConfig(
            num_workers=train.num_workers,
            use_gpu=train.use_gpu,
            resources_per_worker={"CPU": train.cpus_per_worker},
        ),
        run_config=ray.train.RunConfig(
            name=f"{launch.name}-{launch.key}",
            storage_path=storage_path(output),
            failure_config=ray.train.FailureConfig(max_failures=train.max_failures),
            checkpoint_config=ray.train.CheckpointConfig(num_to_keep=2),
        ),
        datasets=launch.datasets() if launch.datasets else None,
    )
    try:
        result = trainer.fit()
    except Exception:
        tracker.finish(ref, "FAILED")
        raise
    metrics = {k: float(v) for k, v in result.metrics.items() if isinstance(v, int | float)}
    tracker.client.log_param(ref.run_id, "checkpoint", result.checkpoint.path)
    tracker.finish(ref)
    trained = Trained(launch.name, launch.key, result.checkpoint.path, metrics, ref.run_id)
    write_json({k: v for k, v in asdict(trained).items() if k != "reused"}, record_path)
    return trained


def fit_all(
    launches: list[Launch], train: TrainConfig, output: str, tracker: Tracker
) -> list[Trained]:
    """Trains every launch (reusing finished ones), as many at once as the cluster fits.

    Returns:
        One `Trained` per launch, in order. The first failure propagates.
    """
    if not launches:
        return []
    with ThreadPoolExecutor(max_workers=min(len(launches), parallel_slots(train))) as pool:
        futures = [pool.submit(_fit, launch, train, output, tracker) for launch in launches]
        return [f.result() for f in futures]


def failure_marker(output: str, key: str) -> str:
    """Where an injected failure records that it has happened (local outputs only)."""
    folder = Path(storage_path(output))
    folder.mkdir(parents=True, exist_ok=True)
    return os.fspath(folder / f"injected-failure-{key}")
