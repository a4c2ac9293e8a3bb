"""Stage 2, teachers: K independent Wayformers (different seeds) trained in parallel by Ray Train;
and the GT-only baselines of the student's architecture (one per `scaling.seeds`), so the
comparison the paper makes (student vs the same architecture trained without distillation) is
always there. The baselines need no targets: run.py trains them in whichever pool has room."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

from models.presets import WayformerConfig
from orchestration.config import Config, ConfigError, fingerprint
from orchestration.oversampling import oversampled
from orchestration.tracking import Tracker
from orchestration.trainers import Launch, Trained, failure_marker, fit_all
from orchestration.training import TrainJob
from scenes.stats import DataStats

# Settings that change where or how fast a run goes, not what it learns.
_NOT_LEARNING = (
    "max_parallel",
    "inject_failure_epoch",
    "torch_threads",
    "cpus_per_worker",
    "use_gpu",
    "max_failures",
)


def train_key(
    cfg: Config, role: str, data_key: str, model: WayformerConfig, seed: int, **extra: Any
) -> str:
    """The key of a training run: its role, data, architecture, training settings and seed.

    The role keeps a teacher and a baseline apart even when their configs coincide (e.g. the
    tiny preset), since they run at the same time under names built from the key.
    """
    train = {k: v for k, v in asdict(cfg.train).items() if k not in _NOT_LEARNING}
    # the epochs this role trains: a model keeps its key whichever field set them
    train["epochs"] = cfg.train.epochs_of(role)
    del train["student_epochs"]
    train["lr"] = cfg.train.lr_of(role)  # likewise the rate
    del train["teacher_lr"]
    # bootstrap changes only multi-head models, and only when off: other keys stay as they were
    if model.ensemble_heads == 1 or train["bootstrap"]:
        del train["bootstrap"]
    if not train["mirror"]:  # likewise mirroring, only when on
        del train["mirror"]
    # only when on, so the keys of runs without oversampling stay what they were
    oversample = {"oversample": cfg.data.oversample} if cfg.data.oversample else {}
    # likewise the heads: a single-head model keeps the key it had before models had heads
    architecture = asdict(model)
    if model.ensemble_heads == 1:
        del architecture["ensemble_heads"]
    return fingerprint(
        {
            "role": role,
            "data": data_key,
            "model": architecture,
            "train": train,
            "seed": seed,
            **oversample,
            **extra,
        }
    )


def data_stats(manifest: dict[str, Any]) -> DataStats:
    """The prepared data's normalisation and prior (from its train split).

    Raises:
        ConfigError: the data has no train split to learn from (naming `data.root`).
    """
    if not manifest.get("stats"):
        raise ConfigError(f"data.root: no train examples in the {manifest['dataset']} data")
    return DataStats.from_dict(manifest["stats"])


def gt_job(
    cfg: Config, manifest: dict[str, Any], model: WayformerConfig, seed: int, role: str
) -> TrainJob:
    """A ground-truth training job on the prepared example shards, as long as `role`'s
    (`teacher`, `student` or `baseline`) epochs."""
    t = cfg.train
    return TrainJob(
        kind="gt",
        model=model,
        sizes=cfg.data.sizes(),
        stats=data_stats(manifest),
        seed=seed,
        epochs=t.epochs_of(role),
        batch_size=t.batch_size,
        lr=t.lr_of(role),
        warmup_steps=t.warmup_steps,
        weight_decay=t.weight_decay,
        grad_clip=t.grad_clip,
        bootstrap=t.bootstrap,
        mirror=t.mirror,
        torch_threads=t.torch_threads,
        train_rows=manifest["splits"]["train"]["examples"],
        val_paths=[s["path"] for s in manifest["splits"]["val"]["shards"]],
        val_examples=t.val_examples,
        eval_modes=cfg.eval.num_modes,
        train_paths=[s["path"] for s in manifest["splits"]["train"]["shards"]],
    )


def baseline_launches(cfg: Config, manifest: dict[str, Any]) -> list[Launch]:
    """The GT-only baselines of the student's architecture, one per `scaling.seeds`.

    A baseline shares the student's architecture and seed, hence its initialisation: the
    student-vs-baseline comparison then isolates the loss. It does not depend on K.
    """
    out = []
    for r in range(cfg.scaling.seeds):
        seed = cfg.seed + r
        key = train_key(cfg, "baseline", manifest["fingerprint"], cfg.student, seed)
        job = gt_job(cfg, manifest, cfg.student, seed, "baseline")
        job, params = oversampled(cfg, job, "examples")
        out.append(Launch(f"baseline#{r}", key, job, "baseline", {"seed": seed}, params))
    return out


def train_teachers(
    cfg: Config, manifest: dict[str, Any], tracker: Tracker, alongside: Sequence[Launch] = ()
) -> tuple[list[Trained], list[Trained]]:
    """Trains (or reuses) the K teachers (each of its `teacher_models()` architecture), and
    `alongside` (e.g. baselines) in the same pool.

    Returns:
        The teachers in seed order, and what was trained alongside, in its order.
    """
    data_key = manifest["fingerprint"]
    launches = []
    members = zip(cfg.teacher_seeds(), cfg.teacher_models(), strict=True)
    for i, (seed, model) in enumerate(members):
        key = train_key(cfg, "teacher", data_key, model, seed)
        job, params = oversampled(cfg, gt_job(cfg, manifest, model, seed, "teacher"), "examples")
        if i == cfg.K - 1 and cfg.train.inject_failure_epoch >= 0:
            job.fail_marker, job.fail_epoch = (
                failure_marker(cfg.output, key),
                cfg.train.inject_failure_epoch,
            )
        launches.append(Launch(f"teacher#{i}", key, job, "teacher", {"seed": seed}, params))
    done = fit_all([*launches, *alongside], cfg.train, cfg.output, tracker)
    return done[: cfg.K], done[cfg.K :]
