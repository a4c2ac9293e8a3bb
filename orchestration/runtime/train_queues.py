"""Launching many Ray Train runs at once, each resumable and tracked in MLflow.

The models to train are split into one queue per slot (as many as the cluster fits at once),
balanced by their cost, and each queue is one `TorchTrainer` whose worker group trains its models
one after another (`train_loop.train_loop`). A trainer's fixed cost (actors, placement group, the
train context, imports: ~25 s of a tiny model's 30 s on 2 CPUs) is then paid once per slot, not
once per model. Ray Train still owns checkpointing, failure restore and reporting: every report
names its model, and the driver reads each model's final checkpoint off the run's result.

Why threads and not a Tuner: Ray Train V2 documents both a Tune `Tuner` over a driver function
that builds a `TorchTrainer` and plain `.fit()` calls from threads. On this 2-CPU machine two
tiny trainers took 26.7 s from threads and 46.9 s through a Tuner (and one after the other 40.1 s):
the Tuner adds a trial actor and its own scheduling for nothing we use (no search, no early
stopping). Threads keep each run an ordinary `TorchTrainer` whose placement group waits for
resources, so a cluster's autoscaler sees the pending queues and scales up.

Every model is keyed by the hash of what produced it, and a queue's Ray run name by its models'
keys, so a killed pipeline that reruns the same queue resumes it from its last checkpoint (Ray's
behaviour for a reused name), while a changed config can never resume someone else's run. A
finished model leaves `<output>/models/<key>.json`; a rerun reuses it without training.
"""

from __future__ import annotations

import posixpath
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import ray
import ray.train
from ray.train.torch import TorchTrainer
from ray.train.v2._internal.callbacks.datasets import DatasetsCallback
from ray.train.v2._internal.callbacks.placement_group_callback import (
    PlacementGroupCleanerCallback,
)

from models.wayformer import Wayformer
from orchestration.config import TrainConfig, fingerprint, model_preset
from orchestration.runtime import checkpoints, interrupt
from orchestration.runtime.outputs import ray_storage, record_path, storage_uri
from orchestration.runtime.train_loop import TrainJob, train_loop
from orchestration.tracking import logged_models, progress
from orchestration.tracking.runs import DataInput, RunRef, Tracker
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
    """One model to train: `job`, tracked as an MLflow run of `stage`.

    `params` are MLflow params beside those read off the job (model preset, seed, modes, epochs,
    ...); `inputs` are datasets beside the job's shard files; `register` is the registered model
    the trained model becomes a version of ("" for none).
    """

    name: str
    key: str
    job: TrainJob
    stage: str
    tags: dict[str, Any]
    params: dict[str, Any] = field(default_factory=dict)
    inputs: list[DataInput] = field(default_factory=list)
    register: str = ""


def parallel_slots(train: TrainConfig) -> int:
    """How many runs fit on the cluster at once (or `train.max_parallel`)."""
    if train.max_parallel:
        return train.max_parallel
    res = ray.cluster_resources()
    if train.use_gpu:
        return max(1, int(res.get("GPU", 0) // train.num_workers))
    return max(1, int(res.get("CPU", 1) // (train.num_workers * train.cpus_per_worker)))


def _params(launch: Launch) -> dict[str, Any]:
    """What tells this run from its siblings in MLflow's compare views (`train_steps` comes
    from the worker, `rel-FLOPs` from the evaluation)."""
    job = launch.job
    return {
        "role": launch.stage,
        "model": model_preset(job.model),
        "num_modes": job.model.num_modes,
        "ensemble_heads": job.model.ensemble_heads,
        **({"bootstrap": job.bootstrap} if job.model.ensemble_heads > 1 else {}),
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
    inputs = logged_models.example(launch.job.val_paths)
    uri = logged_models.log_model(
        ref, tracker.experiment_id, checkpoint, inputs, launch.register, launch.name
    )
    tracker.set_tags(ref, {"model_uri": uri})


@dataclass
class _Pending:
    """A model to train, its MLflow run opened."""

    launch: Launch
    ref: RunRef
    cost: float  # parameters x examples seen: what balances the queues


class ShardTrainer(TorchTrainer):
    """A `TorchTrainer` without two helper actors Train V2 starts for every run, each a process
    that two starting trainers share 2 cores with (`benchmarks/on_ray/bench_trainer_overhead.py`):

    - Ray Data's `DatasetManager` (~3 CPU-seconds per worker group): our workers read their own
      shards from storage, so it has nothing to manage;
    - the `PlacementGroupCleaner` (~2.5 CPU-seconds and ~2 s of a fit's wall here, and a query
      of Ray's state API every second while it runs): a detached actor that removes the
      placement group of a controller that dies while its job's driver lives on (Ray ties a
      placement group to the job's driver, ray-project/ray#58515: Tune, or validation tasks
      with groups of their own). Our controllers are the driver's own; one that dies raises in
      `fit`, the job fails, and its driver's exit frees the groups.

    `test_dag` checks that neither actor starts."""

    def _create_default_callbacks(self) -> list:
        callbacks = super()._create_default_callbacks()
        dropped = (DatasetsCallback, PlacementGroupCleanerCallback)
        return [c for c in callbacks if not isinstance(c, dropped)]


class _Drain:
    """Logs what training workers send (`Tracker.drain`) every `every` seconds while a stage
    trains, and once more at its end."""

    def __init__(self, tracker: Tracker, every: float = 2.0) -> None:
        self.tracker, self.every = tracker, every
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="runlog", daemon=True)

    def _loop(self) -> None:
        while not self._stop.wait(self.every):
            self._drain()

    def _drain(self) -> None:
        try:
            self.tracker.drain()
        except Exception:
            if not interrupt.requested():  # else the stop took Ray down under it
                raise

    def _last(self) -> None:
        self._thread.join()
        self._drain()

    def __enter__(self) -> _Drain:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if not interrupt.requested():
            self._last()
            return
        # A stop waits for the last reports 2 s at most: the relay's actor may still be starting
        # on a busy cluster (a stage stopped as it began waited 7 s for it on 2 CPUs).
        last = threading.Thread(target=self._last, name="runlog-last", daemon=True)
        last.start()
        last.join(timeout=2.0)


def _open(launch: Launch, output: str, tracker: Tracker) -> Trained | _Pending:
    """The launch's MLflow run (found or made), and its model if a record says it is trained."""
    display = progress.current()
    record_at = record_path(output, launch.key)
    record = read_json(record_at)
    # one MLflow run per model record: the same training in another output is another model
    tags = {**launch.tags, "train_key": launch.key}
    key = fingerprint({"record": record_at})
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
        if not created and tracker.client.get_run(ref.run_id).info.status != "FINISHED":
            # a job stopped or killed between the record's write and the run's end
            # (`_fit_queue`) left the run RUNNING or KILLED, and nothing would end it again
            tracker.finish(ref)
        # under this launch's name: the same model may have been trained under another (a tau
        # ablation's student is the main student of a run at that tau)
        return Trained(**{**record, "name": launch.name, "run_id": ref.run_id, "reused": True})
    job = launch.job
    size = sum(p.numel() for p in Wayformer(job.model, job.sizes, job.stats).parameters())
    return _Pending(launch, ref, float(size) * job.train_rows * job.epochs)


def queues(costs: list[float], slots: int) -> list[list[int]]:
    """Indices of `costs` split into at most `slots` queues of near-equal total cost (the
    costliest first, each to the lightest queue), each queue in index order."""
    loads: list[tuple[float, list[int]]] = [(0.0, []) for _ in range(min(slots, len(costs)))]
    for i in sorted(range(len(costs)), key=lambda i: -costs[i]):
        q = min(range(len(loads)), key=lambda q: loads[q][0])
        loads[q] = (loads[q][0] + costs[i], [*loads[q][1], i])
    return [sorted(members) for _, members in loads]


_BOOKKEEPING = ("model", "final")  # report keys that place a report in its queue


def _fit_queue(
    queue: list[_Pending], train: TrainConfig, output: str, tracker: Tracker
) -> list[Trained]:
    """Trains `queue` in one worker group, one model after another."""
    display = progress.current()
    jobs = []
    for position, p in enumerate(queue):
        status = "RUNNING" if position == 0 else "SCHEDULED"  # a resumed run is running again
        tracker.set_status(p.ref, status)
        log = tracker.run_log(p.ref)
        jobs.append(replace(p.launch.job, run=log, progress=display.reporter(p.launch.name)))
    keys = [p.launch.key for p in queue]
    name = queue[0].launch.name + (f"+{len(queue) - 1}" if len(queue) > 1 else "")
    trainer = ShardTrainer(
        train_loop,
        train_loop_config={"jobs": jobs},
        scaling_config=ray.train.ScalingConfig(
            num_workers=train.num_workers,
            use_gpu=train.use_gpu,
            resources_per_worker={"CPU": train.cpus_per_worker},
        ),
        run_config=ray.train.RunConfig(
            name=f"{name}-{fingerprint({'queue': keys})}",
            storage_path=ray_storage(output),
            failure_config=ray.train.FailureConfig(max_failures=train.max_failures),
            # every model's final checkpoint is kept (score 1), plus the latest for a restore
            checkpoint_config=ray.train.CheckpointConfig(
                num_to_keep=len(queue),
                checkpoint_score_attribute="final",
                checkpoint_score_order="max",
            ),
        ),
    )
    display.running(queue[0].launch.name)
    try:
        result = trainer.fit()
    except Exception:
        if interrupt.requested():  # Ray went down under the trainer; the stop ends the runs
            raise
        tracker.drain()
        for p in queue:
            display.done(p.launch.name, {}, failed=True)
            tracker.finish(p.ref, "FAILED")
        raise
    tracker.drain()  # the workers' last metrics, before the runs end
    finals = {m["model"]: (c, m) for c, m in result.best_checkpoints or [] if m.get("final")}
    out = []
    for index, p in enumerate(queue):
        checkpoint, reported = finals[index]
        metrics = {
            k: float(v)
            for k, v in reported.items()
            if isinstance(v, int | float) and k not in _BOOKKEEPING
        }
        path = storage_uri(output, checkpoint.path)
        tracker.log_new(p.ref, {}, {"checkpoint": path})  # a resumed run may have it
        trained = Trained(p.launch.name, p.launch.key, path, metrics, p.ref.run_id)
        record = {k: v for k, v in asdict(trained).items() if k != "reused"}
        write_json(record, record_path(output, p.launch.key))
        _log_model(tracker, p.ref, p.launch, trained.checkpoint)
        tracker.finish(p.ref)
        display.done(p.launch.name, metrics)
        out.append(trained)
    return out


def fit_all(
    launches: list[Launch], train: TrainConfig, output: str, tracker: Tracker
) -> list[Trained]:
    """Trains every launch (reusing finished ones) in one queue per slot, the queues at once.

    Returns:
        One `Trained` per launch, in order. The first failure propagates once the other queues
        end; a stop (`interrupt.Stopped`) at once.
    """
    for launch in launches:
        progress.current().queued(launch.name)
    opened = [_open(launch, output, tracker) for launch in launches]
    pending = [o for o in opened if isinstance(o, _Pending)]
    if not pending:  # every model was trained before
        return [o for o in opened if isinstance(o, Trained)]
    plan = queues([p.cost for p in pending], parallel_slots(train))
    trained: dict[str, Trained] = {}
    pool = ThreadPoolExecutor(max_workers=len(plan))
    with _Drain(tracker):
        try:
            futures = [
                pool.submit(_fit_queue, [pending[i] for i in q], train, output, tracker)
                for q in plan
            ]
            for future in futures:
                trained.update((t.key, t) for t in future.result())
        finally:
            # On a stop the trainers run on until Ray goes down (`interrupt`): waiting for
            # them here would wait for their training to end.
            pool.shutdown(wait=not interrupt.requested())
    return [o if isinstance(o, Trained) else trained[o.launch.key] for o in opened]
