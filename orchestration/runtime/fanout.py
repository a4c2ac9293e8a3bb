"""One Ray Data pattern, used by the ensemble and evaluate stages: stream a split's shards
through a pool of actors that each load their models once."""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Iterator
from typing import Any

import ray.data

from orchestration.runtime import cluster

# Ray Data lists a split's files in one task when they are passed as a list of paths, and says so
# on the driver's stderr in every pass ("The maximum number of concurrent tasks for 'ListFiles'
# is set to 4, but the operator only received 1 input(s)"): listing a few shards is no work.
warnings.filterwarnings("ignore", "The maximum number of concurrent tasks for 'ListFiles'")

# Ray Data's V2 Parquet reader reads footers on this many actors, 8 unless set; it hands each
# actor 10 files at a time (RAY_DATA_PARQUET_FOOTER_BATCH_SIZE).
FOOTER_ACTORS = "RAY_DATA_PARQUET_FOOTER_NUM_ACTORS"


def footer_actors(files: int) -> int:
    """The footer-reading actors a read of `files` Parquet files keeps busy: one per 10 files,
    at most Ray's 8. A split of a few shards needs one; the other seven are processes started
    for nothing, ~3 s of a tiny pass on 2 CPUs (`benchmarks/on_ray/bench_read.py`)."""
    return max(1, min(8, -(-files // 10)))


@contextlib.contextmanager
def with_footer_actors(files: int) -> Iterator[None]:
    """Within: Ray's footer-actor count set for a read of `files` files, unless the user set
    it. The reader takes it when `read_parquet` builds its file indexer, in this process."""
    if FOOTER_ACTORS in os.environ:
        yield
        return
    os.environ[FOOTER_ACTORS] = str(footer_actors(files))
    try:
        yield
    finally:
        os.environ.pop(FOOTER_ACTORS, None)


def map_split(
    split: dict[str, Any],
    columns: list[str],
    actor: type,
    kwargs: dict[str, Any],
    *,
    actors: int,
    cpus_per_actor: float,
    gpus_per_actor: float = 0.0,
    batch_size: int,
    with_paths: bool = False,
) -> ray.data.Dataset:
    """`actor(**kwargs)` mapped over numpy batches of one split of a prepare manifest.

    Args:
        split: `manifest["splits"][name]`: its shards and example count.
        columns: The columns to read (only these leave storage).
        actor: A callable class: `__init__(**kwargs)` loads models, `__call__(batch)` maps.
        kwargs: Constructor arguments; the actor also gets `threads`, its torch thread count.
        actors: Pool size.
        cpus_per_actor: Fractional on small machines (2 actors of 1 CPU deadlock on 2 CPUs).
        gpus_per_actor: GPUs per actor.
        batch_size: Rows per call.
        with_paths: Also give every row its shard's path (column `path`, as Ray Data spells
            it: no scheme for object storage).
    """
    paths = [s["path"] for s in split["shards"]]
    with with_footer_actors(len(paths)):
        ds = ray.data.read_parquet(paths, include_paths=with_paths)
    ds = ds.select_columns([*columns, "path"] if with_paths else columns)
    # Small inputs arrive as one block: split them so that every actor gets work.
    ds = ds.repartition(max(2 * actors, -(-split["examples"] // (4 * batch_size))))
    with warnings.catch_warnings():
        # Ray 2.60 takes max_restarts only through the `ray_remote_args` it calls deprecated (its
        # own advice for turning restarts off is map_batches(..., max_restarts=0))
        warnings.filterwarnings("ignore", "`ray_remote_args` is deprecated")
        return ds.map_batches(
            actor,
            fn_constructor_kwargs={**kwargs, "threads": max(1, int(cpus_per_actor))},
            batch_size=batch_size,
            batch_format="numpy",
            compute=ray.data.ActorPoolStrategy(size=actors),
            num_cpus=cpus_per_actor,
            num_gpus=gpus_per_actor,
            # Ray Data restarts a lost actor by default, and Ray's core then logs an error line per
            # actor (its constructor arguments live in the object store). A restart serves a node
            # lost from a cluster; a local instance has one node, whose loss is the job's.
            **({"max_restarts": 0} if cluster.is_local() else {}),
        )
