"""The main job: the ensemble-distillation DAG, on a local Ray or a cluster.

    python -m orchestration.run K=20 [hydra overrides]
    ray job submit --working-dir . -- python -m orchestration.run K=20 data=womd data.root=s3://...

Stages (docs/design.md), each keyed by the hash of what produced it, so a rerun recomputes
nothing completed and `K=24` after `K=20` trains 4 teachers:
  1. prepare   raw scenarios -> example shards
  2. teachers  K Wayformers in parallel, Ray Train (the student-sized GT-only baselines fill
               the last round's free slots, else train beside the students)
  3. ensemble  tempered, weighted, aggregated teacher mixtures -> distillation shards, Ray Data
               (one pass for every target set of the students below)
  4. students  L_DistillNLL + w_gt L_gt on the distillation shards, Ray Train: the main students
               (`distill.from_sizes` x `scaling.seeds`) and the ablation students
  5. evaluate  every model and ensemble reading (orchestration/study.py) on `eval.split`, Ray
               Data; tables, plots, example scenes and MLflow runs
"""

from __future__ import annotations

from orchestration.cli import exit_on_bad_config, main

# Run as a job, a bad key or value exits (code 2) here, before the imports below (10 s).
exit_on_bad_config(__name__)

import json
import tempfile
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from models.aggregate import compile_kernels
from orchestration import cluster, qualitative, report
from orchestration.config import Config, ConfigError, data_fingerprint, fingerprint, to_dict
from orchestration.evaluate import check_split, evaluate
from orchestration.physics import fit_physics
from orchestration.prepare import prepare, summary
from orchestration.progress import Display
from orchestration.report import Results
from orchestration.student import build_all, train_students
from orchestration.study import Reading, composition, group_of, main_student, readings, students
from orchestration.teachers import baseline_launches, train_teachers
from orchestration.tracking import DataInput, Tracker, resolve_uri
from orchestration.trainers import Trained, model_preset, parallel_slots
from scenes.shards import filesystem, read_json, write_json


def _data_name(cfg: Config) -> str:
    return f"{cfg.data.name}-{data_fingerprint(cfg.data)}"


def data_dir(cfg: Config) -> str:
    """The prepared-data cache of this data config: `<output>/data/<name>-<fingerprint>`."""
    return f"{cfg.output.rstrip('/')}/data/{_data_name(cfg)}"


def results_dir(cfg: Config) -> Path:
    """Where a local run copies its results: `<output>/results` for val, else `results-<split>`."""
    split = cfg.eval.split
    return Path(cfg.output) / ("results" if split == "val" else f"results-{split}")


def pipeline_key(cfg: Config) -> str:
    """The hash of what a pipeline computes: its config less `ray.*` (how the job runs), so a
    rerun with ray.verbose=true is the same pipeline."""
    return fingerprint({k: v for k, v in to_dict(cfg).items() if k != "ray"})


def pipeline_name(cfg: Config) -> str:
    """The MLflow parent run's name: K and the pipeline's key."""
    return f"pipeline-K={cfg.K}-{pipeline_key(cfg)}"


def check_output(output: str) -> None:
    """Raises ConfigError (naming `output`) unless a URI output's storage answers; before Ray
    starts, so that a wrong bucket or no network costs seconds, not a cluster."""
    if "://" not in output:
        return
    try:
        fs, path = filesystem(output)
        fs.get_file_info(path)
    except Exception as err:  # pyarrow raises OSError, ValueError or ArrowException subclasses
        reason = " ".join(str(err).split())
        raise ConfigError(f"output: cannot reach {output}: {reason}") from err


def _log_runs(
    cfg: Config,
    tracker: Tracker,
    manifest: dict[str, Any],
    results: Results,
    trained: dict[str, Trained],
) -> dict[str, str]:
    """Logs the evaluation into every model's run (what it has not yet) and into one run per
    ensemble group, found again by what it computed (its teachers, readings, evaluation
    settings and data), so a later pipeline reading the same ensembles references their runs.

    Returns:
        Ensemble group -> its run id.
    """
    split = cfg.eval.split
    for name, metrics in results.items():
        if name in trained:
            flops = {"rel-FLOPs": metrics["rel-FLOPs"]} if "rel-FLOPs" in metrics else {}
            tracker.log_new(tracker.ref(trained[name].run_id), _clean(metrics, split), flops)
    plan: dict[str, list[Reading]] = {}
    for r in readings(cfg):
        plan.setdefault(group_of(r.name), []).append(r)
    teachers = [trained[f"teacher#{i}"] for i in range(cfg.K)]
    data = DataInput.split(_data_name(cfg), split, manifest, "evaluation")
    how = {
        "eval": {k: v for k, v in asdict(cfg.eval).items() if k != "figures"},
        "data": manifest["fingerprint"],
        "output": cfg.output,  # another output trains its own teachers
    }
    runs = {}
    for group, metrics in report.summarise(results).items():
        if group not in plan:
            continue
        members = sorted({i for r in plan[group] for i in r.members})
        params = _group_params(cfg, plan[group], metrics["rel-FLOPs"][0])
        tags = {
            "K": params["K"],
            "replicas": max(v[2] for v in metrics.values()),
            "teacher_runs": ",".join(teachers[i].run_id for i in members),
        }
        subsets = [[teachers[i].key for i in r.members] for r in plan[group]]
        settings = [{**asdict(r), "name": "", "members": []} for r in plan[group]]
        what = {"subsets": subsets, "readings": settings, **how}
        ref, created = tracker.run(group, "ensemble", fingerprint(what), params, tags)
        if created:  # else a run with these very metrics exists
            tracker.log_inputs(ref, [data])
            ref.log_metrics(_clean({k: v[0] for k, v in metrics.items()}, split))
            ref.log_metrics(_clean({f"sd/{k}": v[1] for k, v in metrics.items()}, split))
            tracker.finish(ref)
        runs[group] = ref.run_id
    return runs


def _write_results(cfg: Config, tracker: Tracker, results: Results, folder: Path) -> str:
    """Tables, csv, plots and the config (besides the figures already in `folder`) into the
    parent run's artifacts and `<output>/results`; returns the tables."""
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


def _group_params(cfg: Config, group: list[Reading], rel_flops: float) -> dict[str, Any]:
    """What tells an ensemble reading from the others (its replicas differ by teachers only)."""
    r = group[0]
    how = r.reduction
    models = cfg.teacher_models()
    every = sum(models[i].output_modes for i in r.members)
    scored = every if how.method == "all" else cfg.eval.num_modes
    return {
        "K": len(r.members),
        "tau": r.tau,
        "M_T": scored,
        **{f"reduction.{k}": v for k, v in asdict(how).items()},
        "sweep": r.sweep,
        "model": composition(cfg, r.members) or model_preset(cfg.model),
        "rel-FLOPs": rel_flops,
        "replicas": len(group),
    }


def _reference(
    tracker: Tracker,
    teachers: list[Trained],
    models: list[Trained],
    targets: dict[str, dict[str, Any]],
    ensembles: dict[str, str],
) -> None:
    """Tags that point at the runs a pipeline uses, wherever they were made: `runs` on the
    parent run (name -> run id of every model and ensemble group), `teacher_runs` on every
    student run."""
    by_key = {t.key: t.run_id for t in teachers}
    used = {**{m.name: m.run_id for m in (*teachers, *models)}, **ensembles}
    tracker.set_tags(tracker.parent, {"runs": json.dumps(used)})
    for m in models:
        if m.name in targets:
            runs = ",".join(by_key[k] for k in targets[m.name]["teachers"])
            tracker.set_tags(tracker.ref(m.run_id), {"teacher_runs": runs})


def _clean(metrics: dict[str, float], split: str) -> dict[str, float]:
    """`<split>/<metric>` (e.g. `val/minADE`), without NaN (MLflow refuses them)."""
    return {f"{split}/{k}": v for k, v in metrics.items() if v == v}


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
    with Display() as display:
        return _run(cfg, display)


def _run(cfg: Config, display: Display) -> dict[str, Any]:
    t0 = time.perf_counter()
    uri = resolve_uri(cfg.mlflow.tracking_uri, cfg.output)
    check_output(cfg.output)
    out = data_dir(cfg)
    # The aggregation kernels, compiled (or loaded from numba's cache) beside the preparation:
    # on a fresh install each teacher's first validation compiled them, 14-16 s of each.
    kernels = threading.Thread(target=compile_kernels, name="numba", daemon=True)
    kernels.start()
    with display.stage("1/5 prepare"):
        manifest = prepare(cfg, out)
        display.note(summary(manifest, out))
    check_split(manifest, cfg.eval.split)
    cluster.start(cfg.ray)
    pipeline = pipeline_key(cfg)
    tracker = Tracker(
        uri,
        cfg.mlflow.experiment,
        pipeline_name(cfg),
        to_dict(cfg),
        {"K": str(cfg.K), "pipeline": pipeline},
        key=pipeline,
    )
    if not tracker.resumed:
        splits = [("train", "training"), (cfg.eval.split, "evaluation")]
        inputs = [DataInput.split(_data_name(cfg), n, manifest, c) for n, c in splits]
        tracker.log_inputs(tracker.parent, inputs)
    try:
        physics = fit_physics(cfg, manifest, tracker)
        # The GT baselines need no targets: they fill the teachers' last round where it has
        # free slots, and train beside the students otherwise (K=4 on 2 slots: a round saved).
        gt_only = baseline_launches(cfg, manifest)
        early = (-cfg.K) % parallel_slots(cfg.train)
        kernels.join()
        with display.stage("2/5 teachers"):
            teachers, first = train_teachers(cfg, manifest, tracker, gt_only[:early])
        plans = students(cfg)
        with display.stage("3/5 ensemble"):
            targets = build_all(cfg, manifest, teachers, plans)
        with display.stage("4/5 students"):
            pupils, rest = train_students(cfg, manifest, plans, targets, tracker, gt_only[early:])
        baselines = [*first, *rest]
        with display.stage("5/5 evaluate"):
            models = [*physics, *baselines, *pupils]
            results = _evaluate(cfg, manifest, teachers, models)
            trained = {t.name: t for t in (*teachers, *models)}
            with tempfile.TemporaryDirectory() as tmp:
                folder = Path(tmp)
                if cfg.eval.figures:
                    qualitative.draw(  # the examples of the split the table is of
                        cfg,
                        manifest["splits"][cfg.eval.split],
                        [t.checkpoint for t in teachers],
                        trained[main_student(cfg)].checkpoint,
                        folder / "scenes.png",
                    )
                ensembles = _log_runs(cfg, tracker, manifest, results, trained)
                table = _write_results(cfg, tracker, results, folder)
            _reference(tracker, teachers, models, targets, ensembles)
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
    print(
        f"\nMLflow: mlflow ui --backend-store-uri {done['tracking_uri']}  "
        f"(experiment {cfg.mlflow.experiment}, run {done['run_id']})"
    )


if __name__ == "__main__":
    main(_job, "orchestration.run", __doc__)
