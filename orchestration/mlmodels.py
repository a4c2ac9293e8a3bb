"""Trained models as MLflow models (the student also in the model registry).

What is logged: the `Wayformer` itself, with MLflow's pytorch flavour (pickled, so loading needs
this package importable, as our checkpoints do). `mlflow.pytorch.load_model(uri)` gives that
module in eval mode: it takes a dict batch of `INPUT_KEYS` tensors (see `scenes.shards.collate`)
and returns a `TrajectoryMixture`. The signature names those inputs and the mixture's three
tensors (`logits [B, N]`, `mean [B, N, T, 2]`, `log_std [B, N, T, 2]`); the input example is two
val examples. The `python_function` flavour MLflow adds to every pytorch model takes a single
tensor and cannot call this model: use the pytorch flavour.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager

import mlflow
import mlflow.pytorch
import numpy as np
import ray.train
import torch
from mlflow.models import infer_signature

from models.wayformer import INPUT_KEYS
from orchestration import checkpoints
from orchestration.tracking import RunRef
from scenes.shards import collate, read_shard

EXAMPLE_ROWS = 2
_REQUIREMENTS = [f"torch=={torch.__version__.split('+')[0]}", f"numpy=={np.__version__}"]


def example(val_paths: list[str]) -> dict[str, np.ndarray]:
    """The first val examples' model inputs, in the dtypes the model takes."""
    batch = read_shard(val_paths[0], list(INPUT_KEYS))
    return {
        k: v.numpy() for k, v in collate({k: v[:EXAMPLE_ROWS] for k, v in batch.items()}).items()
    }


# MLflow warnings about choices made here on purpose, once per logged model: the pyfunc flavour
# cannot serve the input example (see the module docstring), and pickle runs code on load (as
# any pickled torch module does). Every other MLflow warning passes.
_EXPECTED = {
    "mlflow.models.model": "Failed to validate serving input example",
    "mlflow.pytorch": "Saving pytorch model by Pickle",
}


class _Expected(logging.Filter):
    def __init__(self, prefix: str) -> None:
        super().__init__()
        self.prefix = prefix

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(self.prefix)


@contextmanager
def _without_expected_warnings() -> Iterator[None]:
    filters = [(logging.getLogger(name), _Expected(text)) for name, text in _EXPECTED.items()]
    for logger, f in filters:
        logger.addFilter(f)
    try:
        yield
    finally:
        for logger, f in filters:
            logger.removeFilter(f)


def log_model(
    ref: RunRef, experiment_id: str, checkpoint: str, inputs: dict[str, np.ndarray], register: str
) -> str:
    """Logs the checkpoint's model into the run (and as a new version of `register`, if set).

    Returns:
        The logged model's URI (`models:/<model id>`).
    """
    with ray.train.Checkpoint(checkpoint).as_directory() as folder:
        model = checkpoints.load(folder)
    with torch.no_grad():
        out = model({k: torch.from_numpy(v) for k, v in inputs.items()})
    outputs = {"logits": out.logits, "mean": out.mean, "log_std": out.log_std}
    # Model.log reads the global tracking URI and experiment (not the run's: without them the
    # model lands in experiment 0 under ./mlruns); they are the same for every model of a run.
    mlflow.set_tracking_uri(ref.tracking_uri)
    mlflow.set_experiment(experiment_id=experiment_id)
    with _without_expected_warnings():
        info = mlflow.pytorch.log_model(
            model,
            name="model",
            run_id=ref.run_id,
            signature=infer_signature(inputs, {k: v.numpy() for k, v in outputs.items()}),
            input_example=inputs,
            serialization_format="pickle",  # torch.export takes tensors, not a dict batch
            pip_requirements=_REQUIREMENTS,
            registered_model_name=register or None,
        )
    return info.model_uri
