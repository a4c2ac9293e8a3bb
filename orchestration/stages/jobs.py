"""What the training stages share: the key of a training run, the ground-truth job on the
prepared shards, and the data statistics a model normalises by (teachers, baselines, students
and the physics fits all read them)."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from models.presets import WayformerConfig
from orchestration.config import Config, ConfigError, fingerprint
from orchestration.runtime.train_loop import TrainJob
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
    if not train["rotate"]:  # and rotation
        del train["rotate"]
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
        rotate=t.rotate,
        torch_threads=t.torch_threads,
        train_rows=manifest["splits"]["train"]["examples"],
        val_paths=[s["path"] for s in manifest["splits"]["val"]["shards"]],
        val_examples=t.val_examples,
        eval_modes=cfg.eval.num_modes,
        train_paths=[s["path"] for s in manifest["splits"]["train"]["shards"]],
    )
