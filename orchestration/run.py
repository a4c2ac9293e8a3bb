"""The main job: the ensemble-distillation DAG, on a local Ray or a cluster.

    python -m orchestration.run K=20 [hydra overrides]
    ray job submit --working-dir . -- python -m orchestration.run K=20 data=womd data.root=s3://...

Stages (orchestration/stages/, docs/design.md), each keyed by the hash of what produced it, so a
rerun recomputes nothing completed and `K=24` after `K=20` trains 4 teachers:
  1. prepare   raw scenarios -> example shards
  2. teachers  K Wayformers in parallel, Ray Train (the student-sized GT-only baselines fill
               the last round's free slots, else train beside the students)
  3. ensemble  tempered, weighted, aggregated teacher mixtures -> distillation shards, Ray Data
               (one pass for every target set of the students below)
  4. students  L_DistillNLL + w_gt L_gt on the distillation shards, Ray Train: the main students
               (`distill.from_sizes` x `scaling.seeds`) and the ablation students
  5. evaluate  every model and ensemble reading (`stages/study.py`) on `eval.split`, Ray Data;
               tables, plots, example scenes and MLflow runs
"""

from __future__ import annotations

from orchestration.cli import exit_on_bad_config, main

# Run as a job, a bad key or value exits (code 2) here, before the imports below (10 s).
exit_on_bad_config(__name__)

import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from models.aggregate import compile_kernels
from orchestration.config import Config, to_dict
from orchestration.reporting import qualitative
from orchestration.reporting.mlflow_results import (
    log_runs,
    pipeline_key,
    pipeline_name,
    reference,
    where_to_look,
    write_results,
)
from orchestration.runtime import cluster
from orchestration.runtime.outputs import check_output, data_dir, data_name
from orchestration.stages.ensemble import build_all
from orchestration.stages.evaluate import check_split, evaluate_cached
from orchestration.stages.physics import fit_physics
from orchestration.stages.prepare import prepare, scored, summary
from orchestration.stages.students import train_students
from orchestration.stages.study import main_student, students
from orchestration.stages.teachers import split_baselines, train_teachers
from orchestration.tracking.progress import Display
from orchestration.tracking.runs import DataInput, Tracker, resolve_uri


def run(cfg: Config) -> dict[str, Any]:
    """Runs the five stages; returns the results and where everything went."""
    with Display() as display:
        return _run(cfg, display)


def _run(cfg: Config, display: Display) -> dict[str, Any]:
    t0 = time.perf_counter()
    uri = resolve_uri(cfg.mlflow.tracking_uri, cfg.output)
    check_output(cfg.output)
    # The aggregation kernels, compiled (or loaded from numba's cache) beside the preparation:
    # on a fresh install each teacher's first validation compiled them, 14-16 s of each.
    kernels = threading.Thread(target=compile_kernels, name="numba", daemon=True)
    kernels.start()
    with display.stage("1/5 prepare"):
        out = data_dir(cfg)
        manifest = prepare(cfg, out)
        display.note(summary(manifest, out))
        read, scored_manifest = scored(cfg, manifest)
        if read is not cfg:
            display.note(summary(scored_manifest, data_dir(read)))
    check_split(scored_manifest, cfg.eval.split)
    cluster.start(cfg.ray)
    pipeline = pipeline_key(cfg)
    tags = {"K": str(cfg.K), "pipeline": pipeline}
    tracker = Tracker(
        uri, cfg.mlflow.experiment, pipeline_name(cfg), to_dict(cfg), tags, key=pipeline
    )
    if not tracker.resumed:
        inputs = [
            DataInput.split(data_name(cfg), "train", manifest, "training"),
            DataInput.split(data_name(read), cfg.eval.split, scored_manifest, "evaluation"),
        ]
        tracker.log_inputs(tracker.parent, inputs)
    try:
        physics = fit_physics(cfg, manifest, tracker)
        with_teachers, with_students = split_baselines(cfg, manifest)
        kernels.join()
        with display.stage("2/5 teachers"):
            teachers, first = train_teachers(cfg, manifest, tracker, with_teachers)
        plans = students(cfg)
        with display.stage("3/5 ensemble"):
            targets = build_all(cfg, manifest, teachers, plans)
        with display.stage("4/5 students"):
            pupils, rest = train_students(cfg, manifest, plans, targets, tracker, with_students)
        baselines = [*first, *rest]
        with display.stage("5/5 evaluate"):
            models = [*physics, *baselines, *pupils]
            results = evaluate_cached(cfg, scored_manifest, teachers, models)
            trained = {t.name: t for t in (*teachers, *models)}
            with tempfile.TemporaryDirectory() as tmp:
                folder = Path(tmp)
                if cfg.eval.figures:
                    qualitative.draw(  # the examples of the split the table is of
                        cfg,
                        scored_manifest["splits"][cfg.eval.split],
                        [t.checkpoint for t in teachers],
                        trained[main_student(cfg)].checkpoint,
                        folder / "scenes.png",
                    )
                ensembles = log_runs(cfg, tracker, read, scored_manifest, results, trained)
                table = write_results(cfg, tracker, results, folder)
            reference(tracker, teachers, models, targets, ensembles)
    except BaseException:
        tracker.finish(tracker.parent, "FAILED")
        raise
    tracker.parent.log_metrics({"wall_seconds": time.perf_counter() - t0})
    tracker.finish(tracker.parent)
    return {
        "results": results,
        "table": table,
        "tracking_uri": uri,
        "experiment_id": tracker.experiment_id,
        "run_id": tracker.parent.run_id,
        "targets": targets,
        "teachers": teachers,
        "baselines": baselines,
        "students": pupils,
        "seconds": time.perf_counter() - t0,
    }


def _job(cfg: Config) -> None:
    done = run(cfg)
    print(f"\nResults on {cfg.eval.split} (K={cfg.K}, {cfg.data.name}; {done['seconds']:.0f} s):\n")
    print(done["table"])
    print(f"\n{where_to_look(done['tracking_uri'], done['experiment_id'])}")


if __name__ == "__main__":
    main(_job, "orchestration.run", __doc__)
