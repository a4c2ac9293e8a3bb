"""The parent run's bookkeeping once everything is scored: the evaluation logged into every
model's run and into one run per ensemble group, the tables and plots as artifacts, and the
tags that point a pipeline at the runs it used (wherever they were made)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from orchestration.config import Config, fingerprint, model_preset, to_dict
from orchestration.reporting import report
from orchestration.runtime.outputs import data_name, is_uri, results_dir
from orchestration.runtime.train_queues import Trained
from orchestration.stages.study import Reading, Results, composition, group_of, readings
from orchestration.tracking.runs import DataInput, Tracker


def pipeline_key(cfg: Config) -> str:
    """The hash of what a pipeline computes: its config less `ray.*` (how the job runs), so a
    rerun with ray.verbose=true is the same pipeline."""
    return fingerprint({k: v for k, v in to_dict(cfg).items() if k != "ray"})


def pipeline_name(cfg: Config) -> str:
    """The MLflow parent run's name: K and the pipeline's key."""
    return f"pipeline-K={cfg.K}-{pipeline_key(cfg)}"


def log_runs(
    cfg: Config,
    tracker: Tracker,
    read: Config,
    manifest: dict[str, Any],
    results: Results,
    trained: dict[str, Trained],
) -> dict[str, str]:
    """Logs the evaluation into every model's run (what it has not yet) and into one run per
    ensemble group, found again by what it computed (its teachers, readings, evaluation
    settings and data), so a later pipeline reading the same ensembles references their runs.
    `read` names the scored data (`stages.prepare.scored`), `manifest` is its manifest.

    Returns:
        Ensemble group -> its run id.
    """
    data = DataInput.split(data_name(read), cfg.eval.split, manifest, "evaluation")
    split = cfg.scored_split()  # a second draw: `val-seed7/minADE` beside `val/minADE`
    for name, metrics in results.items():
        if name in trained:
            flops = {"rel-FLOPs": metrics["rel-FLOPs"]} if "rel-FLOPs" in metrics else {}
            tracker.log_new(tracker.ref(trained[name].run_id), _clean(metrics, split), flops)
    plan: dict[str, list[Reading]] = {}
    for r in readings(cfg):
        plan.setdefault(group_of(r.name), []).append(r)
    teachers = [trained[f"teacher#{i}"] for i in range(cfg.K)]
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


def write_results(cfg: Config, tracker: Tracker, results: Results, folder: Path) -> str:
    """Tables, csv, plots and the config (besides the figures already in `folder`) into the
    parent run's artifacts and `<output>/results`; returns the tables."""
    table = report.tables(results, readings(cfg))
    (folder / "results.md").write_text(table + "\n")
    report.write_csv(results, folder / "results.csv")
    report.plot(results, folder / "scaling.png", num_teachers=cfg.K)
    report.plot_tau(results, folder / "tau.png", cfg.ensemble.tau, cfg.eval.tau, cfg.K)
    (folder / "config.yaml").write_text(OmegaConf.to_yaml(to_dict(cfg)))
    tracker.log_artifacts(tracker.parent, str(folder))
    if not is_uri(cfg.output):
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


def reference(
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


def where_to_look(tracking_uri: str, experiment_id: str) -> str:
    """How a person opens this run's table in the MLflow UI: the command that serves a local
    store, and the address of the experiment's runs table (MLflow 3 opens on its GenAI page at
    `/`, not on the runs)."""
    if tracking_uri.startswith(("http://", "https://")):
        return f"MLflow: {tracking_uri.rstrip('/')}/#/experiments/{experiment_id}/runs"
    return (
        f"MLflow: mlflow ui --backend-store-uri {tracking_uri}\n"
        f"        then open http://127.0.0.1:5000/#/experiments/{experiment_id}/runs"
    )
