"""Stage 1, prepare: raw scenarios -> agent-centric example shards, one folder per split.

Writes `<out>/<split>/*.parquet` and, last, `<out>/manifest.json` (a folder without a manifest
is not a dataset). Synthetic data has `train` and `val`; real data has the splits found under
`data.root` and is read with Ray Data (`prepare_real`), and its manifest also lists the
scenarios skipped with `data.on_error=skip`, with their reasons. Re-running with the same data
config (and, for real data, the same input files) is a no-op.
"""

from __future__ import annotations

import time
from dataclasses import asdict, replace
from typing import Any

from tqdm import tqdm

from orchestration.config import Config, data_fingerprint, prepared_settings
from orchestration.runtime import cluster
from orchestration.runtime.outputs import data_dir
from orchestration.stages import prepare_real
from scenes import stats, synthetic
from scenes.shards import ShardWriter, filesystem, iter_batches, read_json, write_json

# Scenes generated per call: large enough to amortise numpy overheads, small enough for memory.
_CHUNK_SCENES = 64


def _clear(folder: str) -> None:
    fs, p = filesystem(folder)
    fs.create_dir(p, recursive=True)
    fs.delete_dir_contents(p, missing_dir_ok=True)


def _synthetic_split(cfg: Config, folder: str, scenes: range, desc: str) -> dict[str, Any]:
    d = cfg.data
    writer = ShardWriter(folder, d.shard_size)
    bar = tqdm(total=len(scenes), desc=desc, unit="scene", leave=False, disable=None)  # tty only
    for start in range(scenes.start, scenes.stop, _CHUNK_SCENES):
        n = min(_CHUNK_SCENES, scenes.stop - start)
        writer.add(synthetic.generate(start, n, d.seed, d.sizes(), d.dt, d.max_targets))
        bar.update(n)
    bar.close()
    shards = writer.close()
    return {"scenes": len(scenes), "examples": sum(s["rows"] for s in shards), "shards": shards}


def _synthetic(cfg: Config, out: str) -> dict[str, dict[str, Any]]:
    # At least one scene in each split (config validation guarantees num_scenes >= 2).
    n_val = min(max(1, round(cfg.data.num_scenes * cfg.data.val_fraction)), cfg.data.num_scenes - 1)
    n_train = cfg.data.num_scenes - n_val
    # Disjoint scene indices: val scenes are never seen in training.
    return {
        "train": _synthetic_split(cfg, f"{out}/train", range(0, n_train), "train"),
        "val": _synthetic_split(cfg, f"{out}/val", range(n_train, cfg.data.num_scenes), "val"),
    }


def prepare(cfg: Config, out: str) -> dict[str, Any]:
    """Prepares `cfg.data` into `out` unless a manifest with the same fingerprint is there.

    The fingerprint is that of the data config; for real data it also covers the input files
    (paths, sizes, mtimes), so changed inputs are prepared again.

    Returns:
        The manifest: dataset, fingerprint, data config and per split the shards and counts
        (real data: also `files` per split and `skipped`).

    Raises:
        DataError: bad input (real data), before or while reading; no shard of it is left.
    """
    source = None if cfg.data.name == "synthetic" else prepare_real.plan(cfg.data)
    key = data_fingerprint(cfg.data)
    key = key if source is None else f"{key}-{source.digest}"
    manifest = read_json(f"{out}/manifest.json")
    if manifest is not None and manifest.get("fingerprint") == key:
        if "stats" not in manifest:  # prepared before models were normalised
            manifest["stats"] = _stats(manifest["splits"], cfg.data.dt)
            write_json(manifest, f"{out}/manifest.json")
        return {**manifest, "reused": True}
    fs, p = filesystem(out)
    splits = ("train", "val") if source is None else tuple(source.units)
    if manifest is not None:  # a different config was here: it is no longer a dataset
        fs.delete_file(f"{p}/manifest.json")
    for split in sorted({*splits, *(manifest or {}).get("splits", {})}):
        _clear(f"{out}/{split}")
    t0 = time.perf_counter()
    extra: dict[str, Any] = {}
    if source is None:
        written = _synthetic(cfg, out)
    else:
        cluster.start(cfg.ray)
        try:
            written, extra["skipped"] = prepare_real.run(source, cfg.data, out)
        except BaseException:
            for split in splits:  # a failed run leaves no shards behind
                _clear(f"{out}/{split}")
            raise
    manifest = {
        "dataset": cfg.data.name,
        "fingerprint": key,
        "data": prepared_settings(cfg.data),
        "splits": written,
        "seconds": round(time.perf_counter() - t0, 3),
        "stats": _stats(written, cfg.data.dt),
        **extra,
    }
    write_json(manifest, f"{out}/manifest.json")
    return {**manifest, "reused": False}


def scored(cfg: Config, manifest: dict[str, Any]) -> tuple[Config, dict[str, Any]]:
    """The data whose `eval.split` stage 5 scores: the run's own, or with `eval.val_seed` the
    same synthetic world drawn with that seed (a second draw of the val rows for the same
    models), prepared beside the run's data.

    Returns:
        The config naming that data (only `data.seed` differs) and its manifest.
    """
    if cfg.eval.val_seed < 0:
        return cfg, manifest
    other = replace(cfg, data=replace(cfg.data, seed=cfg.eval.val_seed))
    return other, prepare(other, data_dir(other))


def _stats(splits: dict[str, Any], dt: float) -> dict[str, Any] | None:
    """The normalisation and prior of the train split (`scenes.stats`), None without one."""
    train = splits.get("train", {})
    if not train.get("examples"):
        return None
    paths = [s["path"] for s in train["shards"]]
    return asdict(stats.compute(iter_batches(paths, 1024, list(stats.COLUMNS)), dt))


# Skipped scenarios named in the summary; the manifest lists them all.
_SHOW_SKIPPED = 5


def summary(manifest: dict[str, Any], out: str) -> str:
    """What was read and written, where, for a person; then the skipped scenarios, if any."""
    s = manifest["splits"]
    parts = [
        f"{name}: {v['scenes']} scenes -> {v['examples']} examples in {len(v['shards'])} shards"
        for name, v in s.items()
    ]
    if manifest["reused"]:
        line = f"prepare {manifest['dataset']}: up to date at {out} ({'; '.join(parts)})"
    else:
        total = sum(v["examples"] for v in s.values())
        rate = total / max(manifest["seconds"], 1e-9)
        line = (
            f"prepare {manifest['dataset']}: {'; '.join(parts)} "
            f"({manifest['seconds']:.1f} s, {rate:.0f} examples/s) at {out}"
        )
    skipped = manifest.get("skipped", [])
    if not skipped:
        return line
    more = len(skipped) - _SHOW_SKIPPED
    lines = [f"skipped {len(skipped)} (listed in {out}/manifest.json):"]
    lines += [f"  {e['error']}" for e in skipped[:_SHOW_SKIPPED]]
    lines += [f"  ... and {more} more"] if more > 0 else []
    return "\n".join([line, *lines])
