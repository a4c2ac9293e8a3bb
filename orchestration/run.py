"""The main job: the ensemble-distillation DAG, on a local Ray or a cluster.

    python -m orchestration.run K=20 [hydra overrides]
    ray job submit --working-dir . -- python -m orchestration.run K=20 data=womd data.root=s3://...

Stages (shared/DESIGN.md), each keyed by the hash of what produced it, so a rerun recomputes
nothing completed and `K=24` after `K=20` trains 4 teachers:
  1. prepare   raw scenarios -> example shards
  2. teachers  K Wayformers (and the student-sized GT baseline) in parallel, Ray Train
  3. ensemble  tempered, weighted, aggregated teacher mixtures -> distillation shards, Ray Data
               (one pass per distinct target set of the students below)
  4. students  L_DistillNLL + w_gt L_gt on the distillation shards, Ray Train: the main students
               (`distill.from_sizes` x `scaling.seeds`) and the ablation students
  5. evaluate  every model and ensemble reading (orchestration/study.py) on `eval.split`, Ray
               Data; tables, plots, example scenes and MLflow runs
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Any

import ray
from omegaconf import OmegaConf

from orchestration import qualitative, report
from orchestration.cli import main
from orchestration.config import Config, fingerprint, to_dict
from orchestration.evaluate import check_split, evaluate
from orchestration.physics import fit_physics
from orchestration.prepare import prepare, summary
from orchestration.report import Results
from orchestration.student import build_all, train_students
from orchestration.study import group_of, main_student, readings, students
from orchestration.teachers import train_teachers
from orchestration.tracking import Tracker, resolve_uri
from orchestration.trainers import Trained
from scenes.shards import read_json, write_json

# Settings of ours and Ray's that the driver's environment hands on to every worker.
_PASSED_ENV = (
    "RAY_DATA_DISABLE_PROGRESS_BARS",
    "RAY_TRAIN_HEALTH_CHECK_INTERVAL_S",
    "RAY_USAGE_STATS_ENABLED",
)


def data_dir(cfg: Config) -> str:
    """The prepared-data cache of this data config: `<output>/data/<name>-<fingerprint>`."""
    return f"{cfg.output.rstrip('/')}/data/{cfg.data.name}-{fingerprint(cfg.data)}"


def results_dir(cfg: Config) -> Path:
    """Where a local run copies its results: `<output>/results` for val, else `results-<split>`."""
    split = cfg.eval.split
    return Path(cfg.output) / ("results" if split == "val" else f"results-{split}")


def pipeline_name(cfg: Config) -> str:
    """The MLflow parent run's name: K and the hash of the whole config."""
    return f"pipeline-K={cfg.K}-{fingerprint(to_dict(cfg))}"


def _start_ray(cfg: Config) -> None:
    """Joins the cluster at `ray.address` / $RAY_ADDRESS, else starts a local instance."""
    if ray.is_initialized():
        return
    # torch threads spin while waiting; on shared cores that starves the other workers.
    env = {
        "OMP_WAIT_POLICY": "PASSIVE",
        "RAY_DATA_DISABLE_PROGRESS_BARS": os.environ.get("RAY_DATA_DISABLE_PROGRESS_BARS", "0"),
    }
    address = cfg.ray.address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, runtime_env={"env_vars": env})
    else:
        ray.init(
            num_cpus=cfg.ray.num_cpus or None,
            include_dashboard=False,
            runtime_env={"env_vars": env},
        )


def _publish(
    cfg: Config, tracker: Tracker, results: Results, trained: dict[str, Trained], folder: Path
) -> str:
    """Logs metrics into every model's run and one run per ensemble group, then the artifacts
    in `folder` (tables, csv, plots, figures, config) into the parent run and `<output>/results`.
    """
    split = cfg.eval.split
    for name, metrics in results.items():
        if name in trained:
            tracker.ref(trained[name].run_id).log_metrics(_clean(metrics, split))
    sizes = {group_of(r.name): len(r.members) for r in readings(cfg)}
    for group, metrics in report.summarise(results).items():
        if group not in sizes:
            continue
        size = sizes[group]
        ref = tracker.child(group, "ensemble", K=size, replicas=max(v[2] for v in metrics.values()))
        ref.log_metrics(_clean({k: v[0] for k, v in metrics.items()}, split))
        ref.log_metrics(_clean({f"sd/{k}": v[1] for k, v in metrics.items()}, split))
        tracker.finish(ref)
    table = report.tables(results)
    (folder / "results.md").write_text(table + "\n")
    report.write_csv(results, folder / "results.csv")
    report.plot(results, folder / "scaling.png", num_teachers=cfg.K)
    report.plot_tau(results, folder / "tau.png", cfg.ensemble.tau, cfg.eval.tau, cfg.K)
    (folder / "config.yaml").write_text(OmegaConf.to_yaml(to_dict(cfg)))
    tracker.log_artifacts(tracker.parent, str(folder))
    if "://" not in cfg.output:
        out = results_dir(cfg)
        out.mkdir(parents=True, exist_ok=True)
        for f in folder.iterdir():
            (out / f.name).write_bytes(f.read_bytes())
    return table


def _clean(metrics: dict[str, float], split: str) -> dict[str, float]:
    """`<split>/<metric>` (e.g. `val/minADE`), without NaN (MLflow refuses them)."""
    return {f"{split}/{k}": v for k, v in metrics.items() if v == v}


@contextmanager
def _stage(name: str) -> Iterator[None]:
    """Prints when a stage starts and how long it took: the DAG's progress at a glance."""
    print(f"[{name}] ...", flush=True)
    t0 = time.perf_counter()
    yield
    print(f"[{name}] done in {time.perf_counter() - t0:.1f} s", flush=True)


def _evaluate(
    cfg: Config, manifest: dict[str, Any], teachers: list[Trained], models: list[Trained]
) -> Results:
    """Scores everything on `eval.split`, or reads the cached scores of the same models."""
    plan = readings(cfg)
    key = fingerprint(
        {
            "teachers": [t.key for t in teachers],
            "models": {m.name: m.key for m in models},
            "readings": [asdict(r) for r in plan],
            "eval": {k: v for k, v in asdict(cfg.eval).items() if k != "figures"},
            "ensemble": asdict(cfg.ensemble),
        }
    )
    cached = f"{cfg.output.rstrip('/')}/eval/{key}.json"
    results = read_json(cached)
    if results is None:
        results = evaluate(cfg, manifest, teachers, models, plan)
        write_json(results, cached)
    return results


def run(cfg: Config) -> dict[str, Any]:
    """Runs the five stages; returns the results and where everything went."""
    t0 = time.perf_counter()
    out = data_dir(cfg)
    manifest = prepare(cfg, out)  # 1. prepare
    print(summary(manifest, out), flush=True)
    check_split(manifest, cfg.eval.split)
    _start_ray(cfg)
    uri = resolve_uri(cfg.mlflow.tracking_uri, cfg.output)
    tracker = Tracker(
        uri,
        cfg.mlflow.experiment,
        pipeline_name(cfg),
        to_dict(cfg),
        {"K": str(cfg.K), "pipeline": fingerprint(to_dict(cfg))},
    )
    try:
        physics = fit_physics(cfg, manifest, tracker)
        with _stage("2/5 teachers"):
            teachers, baselines = train_teachers(cfg, manifest, tracker)
        plans = students(cfg)
        with _stage("3/5 ensemble"):
            targets = build_all(cfg, manifest, teachers, plans)
        with _stage("4/5 students"):
            pupils = train_students(cfg, manifest, plans, targets, tracker)
        with _stage("5/5 evaluate"):
            models = [*physics, *baselines, *pupils]
            results = _evaluate(cfg, manifest, teachers, models)
            trained = {t.name: t for t in (*teachers, *models)}
            with tempfile.TemporaryDirectory() as tmp:
                folder = Path(tmp)
                if cfg.eval.figures:
                    qualitative.draw(
                        cfg,
                        manifest["splits"]["val"],
                        [t.checkpoint for t in teachers],
                        trained[main_student(cfg)].checkpoint,
                        folder / "scenes.png",
                    )
                table = _publish(cfg, tracker, results, trained, folder)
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
    print(f"\nResults on val (K={cfg.K}, {cfg.data.name}; {done['seconds']:.0f} s):\n")
    print(done["table"])
    print(
        f"\nMLflow: mlflow ui --backend-store-uri {done['tracking_uri']}  "
        f"(experiment {cfg.mlflow.experiment}, run {done['run_id']})"
    )


if __name__ == "__main__":
    main(_job, "orchestration.run", __doc__)
