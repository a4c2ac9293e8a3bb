"""The training loop every model shares, as plain torch inside a Ray Train worker.

One worker group trains a queue of models one after another (`train_loop`), so Ray's start-up
and teardown (actors, placement group, imports, the train context) are paid once per queue, not
once per model. One loop, two losses: `gt` (the Wayformer ground-truth loss: teachers and the
baseline; a teacher with E heads trains each head on its own bootstrap resample of the batch)
and `distill` (the student: L_DistillNLL + w_gt L_gt); both read their shards straight from
storage, reshuffled each epoch (with `train.mirror`, a share of the examples mirrored
left-right; with `train.rotate`, a share turned by a random angle about the target). AdamW with
a linear warm-up and then a linear decay to 0 (the paper decays linearly; the warm-up keeps the
first steps of a short CPU run from wrecking the initialisation). Each epoch ends with a
checkpoint and a report naming the model of the queue it belongs to; a restarted worker group
resumes the queue at its last checkpoint.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import ray.train
import ray.train.torch
import torch

from losses.distill import DistillLoss, total_loss
from losses.groundtruth import bootstrap_loss, bootstrap_weights, groundtruth_loss
from metrics.displacement import min_ade, min_fde
from models.aggregate import aggregate
from models.mixture import TrajectoryMixture
from models.presets import WayformerConfig
from models.wayformer import INPUT_KEYS, Wayformer
from orchestration.runtime import checkpoints
from orchestration.tracking.progress import Progress
from orchestration.tracking.runlog import RunLog
from scenes.augment import mirror, rotate
from scenes.schema import SceneSizes
from scenes.shards import TEACHER_KEYS, Beside, iter_batches
from scenes.stats import DataStats

TARGET_KEYS = ("fut_xy", "fut_valid")


@dataclass
class TrainJob:
    """Everything one training run needs (picklable: it travels to Ray workers).

    Attributes:
        kind: "gt" or "distill".
        model: The architecture.
        sizes: The dataset's example sizes.
        stats: The dataset's normalisation and prior (train split), saved with the model.
        seed: Initialisation and shuffling seed.
        epochs, batch_size, lr, warmup_steps, weight_decay, grad_clip, torch_threads: from
            `TrainConfig`.
        train_paths: Example shards.
        target_paths: Distillation target files (distill only), joined to `train_paths`' rows
            by the shard each row names (`scenes.shards.Beside`).
        train_rows: Rows read per epoch, duplicates included (for the schedule's length).
        repeat: Rows of `train_paths` read twice per epoch (rare-trajectory oversampling).
        bootstrap: A multi-head model's heads each see their own resample of every batch
            (else every head sees every example once).
        mirror: Share of training examples mirrored left-right (`scenes.augment.mirror`).
        rotate: Share of training examples turned by a uniform random angle about the target
            (`scenes.augment.rotate`).
        val_paths: Example shards scored after each epoch.
        val_examples: How many val examples to score.
        eval_modes: Modes the val minADE/minFDE read (aggregated down to).
        loss: The distillation loss (distill only).
        run: MLflow run to log per-epoch metrics into (rank 0), through the driver.
        progress: Where rank 0 reports steps, loss and val minADE for the live display.
        fail_marker: If set, the first attempt dies at `fail_epoch` and leaves this file.
        fail_epoch: See fail_marker.
    """

    kind: str
    model: WayformerConfig
    sizes: SceneSizes
    stats: DataStats
    seed: int
    epochs: int
    batch_size: int
    lr: float
    warmup_steps: int
    weight_decay: float
    grad_clip: float
    torch_threads: int
    train_rows: int
    val_paths: list[str]
    val_examples: int
    eval_modes: int
    train_paths: list[str] = field(default_factory=list)
    target_paths: list[str] = field(default_factory=list)
    repeat: dict[str, np.ndarray] = field(default_factory=dict)
    bootstrap: bool = True
    mirror: float = 0.0
    rotate: float = 0.0
    loss: DistillLoss | None = None
    run: RunLog | None = None
    progress: Progress = field(default_factory=Progress)
    fail_marker: str = ""
    fail_epoch: int = -1


def _train_batches(
    job: TrainJob, epoch: int, targets: Beside | None
) -> Iterator[dict[str, torch.Tensor]]:
    ctx = ray.train.get_context()
    yield from iter_batches(
        job.train_paths,
        job.batch_size,
        [*INPUT_KEYS, *TARGET_KEYS],
        seed=job.seed * 1000 + epoch,
        rank=ctx.get_world_rank(),
        world_size=ctx.get_world_size(),
        drop_last=True,
        repeat=job.repeat,
        beside=targets,
    )


def mirror_stream(seed: int, epoch: int, rank: int) -> torch.Generator:
    """The draws of which examples to mirror: one stream per seed, epoch and rank (a resumed
    epoch mirrors what it mirrored the first time), apart from the bootstrap's."""
    return torch.Generator().manual_seed(2**62 + (seed * 1000 + epoch) * 1000 + rank)


def mirrored(
    batch: dict[str, torch.Tensor], share: float, flips: torch.Generator
) -> dict[str, torch.Tensor]:
    """The batch with each example mirrored left-right with probability `share` (no draw at 0,
    so runs without mirroring are as they were)."""
    if not share:
        return batch
    return mirror(batch, torch.rand(len(batch["fut_xy"]), generator=flips) < share)


def rotate_stream(seed: int, epoch: int, rank: int) -> torch.Generator:
    """The draws of which examples to turn and by how much: one stream per seed, epoch and
    rank (a resumed epoch turns what it turned the first time), apart from the bootstrap's and
    the mirror's. torch seeds its CPU generator with the seed's low 32 bits only, so an offset
    above them would give the bootstrap's stream again; a hash of the three keeps it apart."""
    digest = hashlib.sha256(f"rotate {seed} {epoch} {rank}".encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:4], "little"))


def rotated(
    batch: dict[str, torch.Tensor], share: float, turns: torch.Generator
) -> dict[str, torch.Tensor]:
    """The batch with each example turned about the target by an angle uniform in [0, 2 pi)
    with probability `share` (no draw at 0, so runs without rotation are as they were).

    Args:
        batch: Collated columns, each `[B, ...]`.
        share: Probability that an example is turned.
        turns: Its stream (`rotate_stream`): B picks, then B angles, per batch.
    """
    if not share:
        return batch
    n = len(batch["fut_xy"])
    pick = torch.rand(n, generator=turns) < share
    angle = torch.rand(n, generator=turns, dtype=torch.float64) * (2 * math.pi)
    return rotate(batch, torch.where(pick, angle, torch.zeros_like(angle)))


def _loss(
    model: torch.nn.Module,
    batch: dict[str, torch.Tensor],
    job: TrainJob,
    resample: torch.Generator,
) -> torch.Tensor:
    pred = model(batch)
    heads = job.model.ensemble_heads
    if job.kind == "gt" and heads > 1:  # each head on its own resample of the batch
        size = len(pred.logits)
        if job.bootstrap:
            weights = bootstrap_weights(heads, size, resample).to(pred.logits.device)
        else:
            weights = pred.logits.new_ones(heads, size)
        per_head = getattr(model, "module", model).heads(pred)
        return bootstrap_loss(per_head, batch["fut_xy"], batch["fut_valid"], weights)
    if job.kind == "gt":
        return groundtruth_loss(pred, batch["fut_xy"], batch["fut_valid"])
    teacher = TrajectoryMixture(*(batch[k] for k in TEACHER_KEYS))
    return total_loss(pred, teacher, batch["fut_xy"], batch["fut_valid"], job.loss)["loss"]


@torch.no_grad()
def validate(
    model: torch.nn.Module,
    batches: Iterable[dict[str, torch.Tensor]],
    eval_modes: int,
    max_examples: int,
    device: torch.device | str = "cpu",
) -> dict[str, float]:
    """GT loss and minADE/minFDE (over `eval_modes` aggregated modes) on the first
    `max_examples` rows of `batches`."""
    model.eval()
    losses, ades, fdes, seen = [], [], [], 0
    for batch in batches:
        batch = {k: v.to(device) for k, v in batch.items()}
        pred = model(batch)
        losses.append(groundtruth_loss(pred, batch["fut_xy"], batch["fut_valid"]).item())
        top = aggregate(pred, eval_modes) if pred.num_modes > eval_modes else pred
        ades.append(min_ade(top.mean, batch["fut_xy"], batch["fut_valid"]).cpu())
        fdes.append(min_fde(top.mean, batch["fut_xy"], batch["fut_valid"]).cpu())  # NaN: no last
        seen += len(ades[-1])
        if seen >= max_examples:
            break
    model.train()
    return {
        "val_loss": float(np.mean(losses)),
        "val_minADE": float(torch.cat(ades).nanmean()),
        "val_minFDE": float(torch.cat(fdes).nanmean()),
    }


def optimizer(
    model: torch.nn.Module, lr: float, weight_decay: float, warmup_steps: int, total_steps: int
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler]:
    """AdamW with a linear warm-up over `warmup_steps`, then a linear decay to 0 at
    `total_steps` (the warm-up is cut to a third of a run shorter than three warm-ups)."""
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    warm = max(1, min(warmup_steps, total_steps // 3))

    def factor(step: int) -> float:
        return min(1.0, (step + 1) / warm) * max(0.0, 1.0 - step / total_steps)

    return opt, torch.optim.lr_scheduler.LambdaLR(opt, factor)


def step(
    model: torch.nn.Module,
    loss: torch.Tensor,
    opt: torch.optim.Optimizer,
    schedule: torch.optim.lr_scheduler.LRScheduler,
    grad_clip: float,
) -> float:
    """One optimiser step on `loss` (gradients clipped to norm `grad_clip`); its value."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    opt.step()
    schedule.step()
    return loss.item()


@dataclass
class _Resume:
    """Where a restored checkpoint leaves a model of the queue."""

    epoch: int  # the first epoch still to train
    weights: dict[str, torch.Tensor]
    state: dict[str, Any]


def _restored(jobs: list[TrainJob]) -> tuple[int, _Resume | None]:
    """The queue position to start at, and how far that model had got (None: from scratch)."""
    restored = ray.train.get_checkpoint()
    if restored is None:
        return 0, None
    with restored.as_directory() as folder:
        state = checkpoints.train_state(folder)
        weights = torch.load(Path(folder) / "model.pt", weights_only=True, map_location="cpu")
    index, epoch = state.get("model", 0), state["epoch"] + 1
    if epoch >= jobs[index].epochs:  # that model had finished: the next one starts afresh
        return index + 1, None
    return index, _Resume(epoch, weights, state)


def train_loop(config: dict[str, Any]) -> None:
    """The Ray Train worker function: `config = {"jobs": [TrainJob, ...]}`, trained in order.

    Every report carries `model` (the job's position in the queue) and `final` (1 on its last
    epoch), which the driver reads to find each model's final checkpoint.
    """
    jobs: list[TrainJob] = config["jobs"]
    torch.set_num_threads(jobs[0].torch_threads)
    first, resume = _restored(jobs)
    for index in range(first, len(jobs)):
        _train(jobs[index], index, resume if index == first else None)


def _train(job: TrainJob, index: int, resume: _Resume | None) -> None:
    """Trains one model of the queue from scratch or from `resume`."""
    torch.manual_seed(job.seed)
    device = ray.train.torch.get_device()
    model = ray.train.torch.prepare_model(Wayformer(job.model, job.sizes, job.stats))
    world = ray.train.get_context().get_world_size()
    total_steps = max(1, job.epochs * math.ceil(job.train_rows / (job.batch_size * world)))
    opt, schedule = optimizer(model, job.lr, job.weight_decay, job.warmup_steps, total_steps)
    start, seconds = 0, 0.0
    if resume is not None:
        getattr(model, "module", model).load_state_dict(resume.weights)
        opt.load_state_dict(resume.state["optimizer"])
        schedule.load_state_dict(resume.state["schedule"])
        start, seconds = resume.epoch, resume.state.get("train_seconds", 0.0)

    rank = ray.train.get_context().get_world_rank()
    job.progress.start(total_steps, job.epochs, start, rank)
    if rank == 0 and job.run is not None:
        job.run.started()
        job.run.log_params({"train_steps": total_steps})
    # a student's targets, indexed once: which file holds each train row's
    targets = None
    if job.kind == "distill":
        targets = Beside(job.train_paths, job.target_paths, list(TEACHER_KEYS))
    for epoch in range(start, job.epochs):
        if job.fail_marker and epoch == job.fail_epoch and not os.path.exists(job.fail_marker):
            Path(job.fail_marker).write_text(f"worker died during epoch {epoch}\n")
            # Die as a lost node would, some way into the epoch (the controller has had time to
            # record the last report): no cleanup, no report.
            time.sleep(2.0)
            os._exit(1)
        total, steps, t0 = 0.0, 0, time.perf_counter()
        # the heads' bootstrap counts: one stream per seed, epoch and rank (so a resumed epoch
        # draws what it drew the first time)
        resample = torch.Generator().manual_seed((job.seed * 1000 + epoch) * 1000 + rank)
        flips = mirror_stream(job.seed, epoch, rank)
        turns = rotate_stream(job.seed, epoch, rank)
        for batch in _train_batches(job, epoch, targets):
            batch = rotated(mirrored(batch, job.mirror, flips), job.rotate, turns)
            batch = {k: v.to(device) for k, v in batch.items()}
            loss = _loss(model, batch, job, resample)
            total += step(model, loss, opt, schedule, job.grad_clip)
            steps += 1
            job.progress.step(epoch, steps, total / steps)
        seconds += time.perf_counter() - t0
        # train_seconds: time inside epochs, summed over attempts (the rest is Ray's overhead)
        metrics = {
            "epoch": epoch,
            "train_loss": total / max(steps, 1),
            "steps": steps,
            "train_seconds": seconds,
        }
        with tempfile.TemporaryDirectory() as folder:
            checkpoint = None
            if rank == 0:
                val = iter_batches(job.val_paths, job.batch_size, [*INPUT_KEYS, *TARGET_KEYS])
                metrics.update(validate(model, val, job.eval_modes, job.val_examples, device))
                job.progress.epoch(epoch, metrics)
                state = {
                    "optimizer": opt.state_dict(),
                    "schedule": schedule.state_dict(),
                    "epoch": epoch,
                    "model": index,
                    "train_seconds": seconds,
                }
                checkpoints.save(folder, model, state)
                checkpoint = ray.train.Checkpoint.from_directory(folder)
                if job.run is not None:
                    job.run.log_metrics({k: v for k, v in metrics.items() if k != "epoch"}, epoch)
            final = int(epoch == job.epochs - 1)
            ray.train.report({**metrics, "model": index, "final": final}, checkpoint=checkpoint)
