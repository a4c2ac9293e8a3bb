"""The output tree of a run, spelled once: every path the stages write under `output` (a local
folder or a URI such as `s3://bucket/run`).

    <output>/data/<dataset>-<hash>/      prepared shards and manifest.json      (stage 1)
    <output>/models/<train key>.json     the record of a finished training run  (stages 2, 4)
    <output>/models/physics-<key>/       the physics baselines' checkpoints
    <output>/ray/                        Ray Train's storage: checkpoints of every queue
    <output>/distill/<key>/              distillation targets and their manifest (stage 3)
    <output>/eval/<key>.json             the scores of one evaluation           (stage 5)
    <output>/results[-<split>]/          tables, csv, plots (local outputs)
    <output>/export/                     the exported student (orchestration.export)
    <output>/mlflow.db, mlartifacts/     the default tracking store (local outputs)
"""

from __future__ import annotations

from pathlib import Path

import pyarrow.fs as pafs

from orchestration.config import Config, ConfigError, data_fingerprint
from scenes.shards import filesystem


def _root(output: str) -> str:
    return output.rstrip("/")


def is_uri(output: str) -> bool:
    """Whether `output` names object storage (`s3://...`, `gs://...`) rather than a folder."""
    return "://" in output


def data_name(cfg: Config) -> str:
    """The prepared data's name: the dataset and the hash of its settings."""
    return f"{cfg.data.name}-{data_fingerprint(cfg.data)}"


def data_dir(cfg: Config) -> str:
    """The prepared-data cache of this data config: `<output>/data/<name>-<fingerprint>`."""
    return f"{_root(cfg.output)}/data/{data_name(cfg)}"


def record_path(output: str, key: str) -> str:
    """Where the record of the finished training run `key` lives under `output`. The string is
    part of every training run's MLflow key: it stays as it is (no trailing-slash cleanup)."""
    return f"{output}/models/{key}.json"


def physics_dir(output: str, key: str) -> str:
    """The physics baselines fitted under `key`."""
    return f"{_root(output)}/models/physics-{key}"


def ray_storage(output: str) -> str:
    """Ray Train's storage: absolute for a local path (workers run elsewhere), else the URI."""
    root = f"{_root(output)}/ray"
    return root if is_uri(root) else str(Path(root).resolve())


def storage_uri(output: str, path: str) -> str:
    """A path Ray Train hands back within its storage filesystem (`Checkpoint.path`: the bucket
    and key of an `s3://` storage, without the scheme) as the URI of `output`'s storage, which
    every reader opens with pyarrow's `FileSystem.from_uri`; a local path stays as it is."""
    storage = ray_storage(output)
    if not is_uri(storage) or is_uri(path):
        return path
    return f"{storage.split('://', 1)[0]}://{path}"


def failure_marker(output: str, key: str) -> str:
    """Where an injected failure records that it has happened (local outputs only)."""
    folder = Path(ray_storage(output))
    folder.mkdir(parents=True, exist_ok=True)
    return str(folder / f"injected-failure-{key}")


def targets_root(output: str) -> str:
    """The distillation targets: one folder per target set's key."""
    return f"{_root(output)}/distill"


def eval_cache(output: str, key: str) -> str:
    """The scores of the evaluation keyed `key`."""
    return f"{_root(output)}/eval/{key}.json"


def results_dir(cfg: Config) -> Path:
    """Where a local run copies its results: `<output>/results` for val, else `results-<split>`
    (`results-val-seed7` for the val rows drawn with `eval.val_seed=7`)."""
    split = cfg.scored_split()
    return Path(cfg.output) / ("results" if split == "val" else f"results-{split}")


def export_dir(output: str) -> Path:
    """Where the export writes the student's files and their latency table."""
    return Path(output) / "export"


def local_tracking_uri(output: str) -> str:
    """The default tracking store of a local output: `sqlite:///<output>/mlflow.db`."""
    Path(output).mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{Path(output).resolve()}/mlflow.db"


def local_artifacts(uri: str) -> str | None:
    """Where a local sqlite store keeps its artifacts: `mlartifacts/` beside the database (MLflow's
    own default is `./mlruns` of whatever folder the job started in); None for any other store."""
    if not uri.startswith("sqlite:///"):
        return None
    return (Path(uri[len("sqlite:///") :]).parent / "mlartifacts").as_uri()


def check_output(output: str) -> None:
    """Raises ConfigError (naming `output`) unless a URI output's storage answers; before Ray
    starts, so that a wrong bucket or no network costs seconds, not a cluster."""
    if not is_uri(output):
        return
    try:
        fs, path = filesystem(output)
        # the output itself may not exist yet, but its bucket (or some folder above it) must:
        # object storage answers "not found" for a key of a missing bucket, and every write
        # would fail later, after the cluster has started
        parts = path.rstrip("/").split("/")
        above = ["/".join(parts[:n]) for n in range(len(parts), 0, -1)]
        found = any(fs.get_file_info(p).type != pafs.FileType.NotFound for p in above if p)
    except Exception as err:  # pyarrow raises OSError, ValueError or ArrowException subclasses
        reason = " ".join(str(err).split())
        raise ConfigError(f"output: cannot reach {output}: {reason}") from err
    if not found:
        raise ConfigError(f"output: {output}: no such bucket ({parts[0]})")
