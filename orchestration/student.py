"""Stage 4, students: Ray Train on the train split's examples and their distillation targets
(both read straight from storage, as the teachers read theirs), with L = L_DistillNLL +
w_gt * L_gt in each plan's form.

The targets of every plan (its teachers and ensemble settings) are built first (stage 3), in one
Ray Data pass for every distinct key, then all students train, one queue per slot."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, replace
from typing import Any

from losses.distill import DistillConfig as LossConfig
from orchestration.config import Config
from orchestration.ensemble import build_targets
from orchestration.oversampling import oversampled
from orchestration.study import StudentPlan
from orchestration.teachers import gt_job, train_key
from orchestration.tracking import DataInput, Tracker
from orchestration.trainers import Launch, Trained, fit_all
from scenes.shards import list_shards


def _launch(
    cfg: Config, manifest: dict[str, Any], plan: StudentPlan, targets: dict[str, Any]
) -> Launch:
    d = plan.distill
    # temper_student is in the key only when on: students trained without it keep their keys
    unkeyed = {"from_sizes"} | ({"temper_student"} if not d.temper_student else set())
    key = train_key(
        cfg,
        "student",
        manifest["fingerprint"],
        plan.model,
        plan.seed,
        targets=targets["key"],
        distill={k: v for k, v in asdict(d).items() if k not in unkeyed},
    )
    loss = LossConfig(
        form=d.form,
        w_var=d.w_var,
        num_samples=d.num_samples,
        w_gt=d.w_gt,
        student_tau=plan.ensemble.tau if d.temper_student else 1.0,
    )
    folder = targets["folder"]
    # the train split's examples, with the targets beside them: a student sees its batches in
    # the order of the baseline of its seed
    job = replace(
        gt_job(cfg, manifest, plan.model, plan.seed, "student"),
        kind="distill",
        target_paths=list_shards(folder),
        loss=loss,
    )
    job, oversampling = oversampled(cfg, job, "examples")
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
        params={"w_gt": d.w_gt, "w_var": d.w_var, "student_tau": loss.student_tau, **oversampling},
        inputs=[distilled],
        # the main students become versions of one registered model; the ablations do not
        register="" if plan.sweep else f"{cfg.mlflow.experiment}-student",
    )


def build_all(
    cfg: Config, manifest: dict[str, Any], teachers: list[Trained], plans: list[StudentPlan]
) -> dict[str, dict[str, Any]]:
    """Builds (or reuses) every plan's distillation targets: one Ray Data pass for all the
    distinct sets not built yet.

    Returns:
        Student name -> its targets' manifest.
    """
    sets = [(plan.size, plan.ensemble) for plan in plans]
    built = build_targets(cfg.output, manifest, teachers, sets)
    return {plan.name: targets for plan, targets in zip(plans, built, strict=True)}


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
