"""Stage 3, ensemble: teacher inference and aggregation fanned out with Ray Data.

An actor pool streams the train shards; each actor loads the K teacher checkpoints once,
predicts, tempers each teacher's weights with tau, mixes with w_k and reduces the K*N_T modes to
M_T (MultiPath++ aggregation by default). Output: distillation shards = the example columns the
student reads (and those its oversampling classifies by) plus `teacher_logits [M_T]`,
`teacher_mean [M_T, T, 2]`, `teacher_log_std`.
An actor holds one batch at a time, so its memory depends on batch size and K, not on the data.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np
import ray
import ray.train
import torch

from models.aggregate import aggregate, endpoint_nms
from models.ensemble import Ensemble
from models.mixture import TrajectoryMixture
from models.wayformer import INPUT_KEYS, Wayformer
from orchestration import checkpoints
from orchestration.config import EnsembleConfig, Reduction, fingerprint
from orchestration.fanout import map_split
from orchestration.oversampling import CLASSIFY_KEYS
from orchestration.trainers import Trained
from orchestration.training import TARGET_KEYS, TEACHER_KEYS
from scenes.shards import collate, filesystem, read_json, write_json

# Knobs of how the stage runs, not of what it computes.
_NOT_RESULT = ("actors", "cpus_per_actor", "gpus_per_actor", "batch_size")
# The example columns a distillation shard carries over.
_CARRIED = list(dict.fromkeys([*INPUT_KEYS, *TARGET_KEYS, *CLASSIFY_KEYS]))


def reduce_modes(mixture: TrajectoryMixture, num_modes: int, how: Reduction) -> TrajectoryMixture:
    """N modes -> `num_modes` by `how.method`: aggregate (the paper's NMS, refined by
    `how.refine`), endpoint_nms, or top.

    A mixture with at most `num_modes` modes (constant velocity's one) comes back as it is.
    """
    if mixture.num_modes <= num_modes:
        return mixture
    if how.method == "aggregate":
        return aggregate(
            mixture,
            num_modes,
            threshold=how.threshold,
            iterations=how.iterations,
            refine=how.refine,
            variance=how.variance,
        )
    if how.method == "endpoint_nms":
        return endpoint_nms(mixture, num_modes, threshold=how.threshold)
    return mixture.top(num_modes)


def load_models(paths: list[str], device: str = "cpu") -> list[Wayformer]:
    """Loads checkpoints (local folders or URIs) once, copying remote ones to a temp folder."""
    models = []
    for path in paths:
        with ray.train.Checkpoint(path).as_directory() as folder:
            models.append(checkpoints.load(folder, device))
    return models


class EnsembleActor:
    """A Ray Data actor: example batch -> the same rows plus the ensemble's M_T-mode targets."""

    def __init__(self, teachers: list[str], cfg: EnsembleConfig, threads: int) -> None:
        torch.set_num_threads(threads)
        self.device = "cuda" if cfg.gpus_per_actor > 0 and torch.cuda.is_available() else "cpu"
        self.ensemble = Ensemble(load_models(teachers, self.device), cfg.tau, cfg.weights or None)
        self.cfg = cfg

    @torch.no_grad()
    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        inputs = {k: v.to(self.device) for k, v in collate(batch).items() if k in INPUT_KEYS}
        c = self.cfg
        mix = reduce_modes(self.ensemble(inputs), c.num_modes, c.reduction())
        for key, value in zip(TEACHER_KEYS, (mix.logits, mix.mean, mix.log_std), strict=True):
            batch[key] = value.float().cpu().numpy()
        return batch


def ensemble_key(e: EnsembleConfig, teachers: list[Trained]) -> str:
    """Distillation targets depend on the teachers and the ensemble settings, nothing else."""
    settings = {k: v for k, v in asdict(e).items() if k not in _NOT_RESULT}
    what = {"teachers": [t.key for t in teachers], "ensemble": settings, "columns": _CARRIED}
    return fingerprint(what)


def build_targets(
    output: str, manifest: dict[str, Any], teachers: list[Trained], e: EnsembleConfig
) -> dict[str, Any]:
    """Writes (or reuses) the distillation shards of the train split for ensemble settings `e`.

    Returns:
        Its manifest: `key`, `folder` (Parquet files), `rows`, `teachers`, `reused`.
    """
    key = ensemble_key(e, teachers)
    folder = f"{output.rstrip('/')}/distill/{key}"
    done = read_json(f"{folder}/manifest.json")
    if done is not None:
        return {**done, "reused": True}
    fs, path = filesystem(folder)
    fs.create_dir(path, recursive=True)
    fs.delete_dir_contents(path)  # a killed earlier attempt left no manifest: start over
    ds = map_split(
        manifest["splits"]["train"],
        _CARRIED,
        EnsembleActor,
        {"teachers": [t.checkpoint for t in teachers], "cfg": e},
        actors=e.actors,
        cpus_per_actor=e.cpus_per_actor,
        gpus_per_actor=e.gpus_per_actor,
        batch_size=e.batch_size,
    )
    ds.write_parquet(f"{folder}/train")
    out = {
        "key": key,
        "folder": f"{folder}/train",
        "rows": manifest["splits"]["train"]["examples"],
        "teachers": [t.key for t in teachers],
        "ensemble": asdict(e),
    }
    write_json(out, f"{folder}/manifest.json")
    return {**out, "reused": False}
