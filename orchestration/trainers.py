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
import posixpath
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import ray
import ray.train
from ray.train.torch import TorchTrainer

from models.presets import PRESETS, WayformerConfig
from orchestration import checkpoints, mlmodels, progress
from orchestration.config import TrainConfig, fingerprint
from orchestration.tracking import DataInput, RunRef, Tracker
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
    """One run to launch: `job` on `datasets` (Ray Datasets, or a factory building them).

    `params` are MLflow params beside those read off the job (model preset, seed, modes, epochs,
    ...); `inputs` are datasets beside the job's shard files; `register` is the registered model
    the trained model becomes a version of ("" for none).
    """

    name: str
    key: str
    job: TrainJob
    stage: str
    tags: dict[str, Any]
    datasets: Callable[[], dict[str, Any]] | None = None
    params: dict[str, Any] = field(default_factory=dict)
    inputs: list[DataInput] = field(default_factory=list)
    register: str = ""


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


def model_preset(model: WayformerConfig) -> str:
    """The preset `model` is (`student`), or the nearest one and what differs
    (`student(num_modes=20)`)."""
    mine = asdict(model)

    def changes(name: str) -> dict[str, Any]:
        return {k: v for k, v in mine.items() if asdict(PRESETS[name])[k] != v}

    name = min(PRESETS, key=lambda n: len(changes(n)))
    diff = ", ".join(f"{k}={v}" for k, v in changes(name).items())
    return f"{name}({diff})" if diff else name


def _params(launch: Launch) -> dict[str, Any]:
    """What tells this run from its siblings in MLflow's compare views (`train_steps` comes
    from the worker, `rel-FLOPs` from the evaluation)."""
    job = launch.job
    return {
        "role": launch.stage,
        "model": model_preset(job.model),
        "num_modes": job.model.num_modes,
        "seed": job.seed,
        "epochs": job.epochs,
        "batch_size": job.batch_size,
        "lr": job.lr,
        "loss": job.kind,
        **launch.tags,
        **launch.params,
    }


def _inputs(launch: Launch) -> list[DataInput]:
    """The example shards the job reads (named `<data folder>/<split>`), then the launch's."""
    job = launch.job
    data = posixpath.basename(posixpath.dirname(posixpath.dirname(job.val_paths[0])))
    shards = [DataInput(f"{data}/val", tuple(job.val_paths), None, "validation")]
    if job.train_paths:
        train = DataInput(f"{data}/train", tuple(job.train_paths), job.train_rows, "training")
        shards.insert(0, train)
    return [*shards, *launch.inputs]


def _log_model(tracker: Tracker, ref: RunRef, launch: Launch, checkpoint: str) -> None:
    """The trained model as an MLflow model of its run, once (tag `model_uri`)."""
    if "model_uri" in tracker.client.get_run(ref.run_id).data.tags:
        return
    inputs = mlmodels.example(launch.job.val_paths)
    uri = mlmodels.log_model(ref, tracker.experiment_id, checkpoint, inputs, launch.register)
    tracker.set_tags(ref, {"model_uri": uri})


def _fit(launch: Launch, train: TrainConfig, output: str, tracker: Tracker) -> Trained:
    display = progress.current()
    record_path = f"{output}/models/{launch.key}.json"
    record = read_json(record_path)
    # one MLflow run per model record: the same training in another output is another model
    tags = {**launch.tags, "train_key": launch.key}
    key = fingerprint({"record": record_path})
    ref, created = tracker.run(launch.name, launch.stage, key, _params(launch), tags)
    if created:
        tracker.log_inputs(ref, _inputs(launch))
    if record is not None:
        checkpoints.spec(record["checkpoint"])  # one line if it predates today's models
        display.reused(launch.name)
        if created:  # trained before, but this tracking store has no run of it yet
            ref.log_metrics(record["metrics"])
            ref.log_params({"checkpoint": record["checkpoint"]})
            tracker.finish(ref)
        _log_model(tracker, ref, launch, record["checkpoint"])
        return Trained(**{**record, "run_id": ref.run_id, "reused": True})

    if not created:  # an earlier attempt was killed: Ray resumes it, and so does its run
        tracker.resume(ref)
    job = replace(launch.job, run=ref, progress=display.reporter(launch.name))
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
    display.running(launch.name)
    try:
        result = trainer.fit()
    except Exception:
        display.done(launch.name, {}, failed=True)
        tracker.finish(ref, "FAILED")
        raise
    metrics = {k: float(v) for k, v in result.metrics.items() if isinstance(v, int | float)}
    tracker.log_new(ref, {}, {"checkpoint": result.checkpoint.path})  # a resumed run may have it
    trained = Trained(launch.name, launch.key, result.checkpoint.path, metrics, ref.run_id)
    write_json({k: v for k, v in asdict(trained).items() if k != "reused"}, record_path)
    _log_model(tracker, ref, launch, trained.checkpoint)
    tracker.finish(ref)
    display.done(launch.name, metrics)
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
    for launch in launches:
        progress.current().queued(launch.name)
    with ThreadPoolExecutor(max_workers=min(len(launches), parallel_slots(train))) as pool:
        futures = [pool.submit(_fit, launch, train, output, tracker) for launch in launches]
        return [f.result() for f in futures]


def failure_marker(output: str, key: str) -> str:
    """Where an injected failure records that it has happened (local outputs only)."""
    folder = Path(storage_path(output))
    folder.mkdir(parents=True, exist_ok=True)
    return os.fspath(folder / f"injected-failure-{key}")
