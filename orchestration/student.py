"""Stage 4, students: TorchTrainers on distillation shards, read as Ray Datasets
(`get_dataset_shard`), with L = L_DistillNLL + w_gt * L_gt in each plan's form.

The targets of every plan (its teachers and ensemble settings) are built first (stage 3), one
Ray Data pass per distinct key, then all students train in one parallel pool."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, replace
from typing import Any

import ray.data

from losses.distill import DistillConfig as LossConfig
from orchestration.config import Config
from orchestration.ensemble import build_targets, ensemble_key
from orchestration.study import StudentPlan
from orchestration.teachers import gt_job, train_key
from orchestration.tracking import DataInput, Tracker
from orchestration.trainers import Launch, Trained, fit_all


def _launch(
    cfg: Config, manifest: dict[str, Any], plan: StudentPlan, targets: dict[str, Any]
) -> Launch:
    d = plan.distill
    key = train_key(
        cfg,
        "student",
        manifest["fingerprint"],
        plan.model,
        plan.seed,
        targets=targets["key"],
        distill={k: v for k, v in asdict(d).items() if k != "from_sizes"},
    )
    loss = LossConfig(form=d.form, w_var=d.w_var, num_samples=d.num_samples, w_gt=d.w_gt)
    job = replace(
        gt_job(cfg, manifest, plan.model, plan.seed), kind="distill", train_paths=[], loss=loss
    )
    folder = targets["folder"]
    tags = {
        "K": plan.size,
        "form": d.form,
        "tau": plan.ensemble.tau,
        "seed": plan.seed,
        "M_T": plan.ensemble.num_modes,
        "N_S": plan.model.num_modes,
        "sweep": plan.sweep,
    }
    distilled = DataInput(f"distill/{targets['key']}", (folder,), targets["rows"], "training")
    return Launch(
        plan.name,
        key,
        job,
        "student",
        tags,
        # Read before the trainer starts: a dataset read inside a trainer starts with a
        # file-listing task that needs a whole CPU, and parallel students holding every CPU
        # would all wait on it forever (seen with 2 students on 2 CPUs; the listing task's
        # resources cannot be set). Materialised blocks only need the split coordinator.
        datasets=lambda: {"train": ray.data.read_parquet(folder).materialize()},
        params={"w_gt": d.w_gt, "w_var": d.w_var},
        inputs=[distilled],
        # the main students become versions of one registered model; the ablations do not
        register="" if plan.sweep else f"{cfg.mlflow.experiment}-student",
    )


def build_all(
    cfg: Config, manifest: dict[str, Any], teachers: list[Trained], plans: list[StudentPlan]
) -> dict[str, dict[str, Any]]:
    """Builds (or reuses) every plan's distillation targets, one Ray Data pass per distinct key.

    Returns:
        Student name -> its targets' manifest.
    """
    built: dict[str, dict[str, Any]] = {}
    out = {}
    for plan in plans:
        members = teachers[: plan.size]
        key = ensemble_key(plan.ensemble, members)
        if key not in built:
            e = plan.ensemble
            print(f"  targets {key}: K={plan.size}, tau={e.tau:g}, M_T={e.num_modes}", flush=True)
            built[key] = build_targets(cfg.output, manifest, members, e)
        out[plan.name] = built[key]
    return out


def train_students(
    cfg: Config,
    manifest: dict[str, Any],
    plans: list[StudentPlan],
    targets: dict[str, dict[str, Any]],
    tracker: Tracker,
    alongside: Sequence[Launch] = (),
) -> tuple[list[Trained], list[Trained]]:
    """Distills (or reuses) every student of `plans` on its targets, and trains `alongside`
    (e.g. baselines), all in one parallel pool.

    Returns:
        The students in plan order, and what was trained alongside, in its order.
    """
    launches = [_launch(cfg, manifest, plan, targets[plan.name]) for plan in plans]
    done = fit_all([*launches, *alongside], cfg.train, cfg.output, tracker)
    return done[: len(launches)], done[len(launches) :]
