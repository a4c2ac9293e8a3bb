"""Example schema validation and shard I/O."""

import json

import numpy as np
import pyarrow as pa
import pytest
import torch

from scenes import schema
from scenes.shards import (
    SHARD,
    Beside,
    ShardWriter,
    collate,
    from_arrow,
    iter_batches,
    list_shards,
    read_shard,
    write_shard,
)

SIZES = schema.SceneSizes(
    history=4, future=6, max_agents=3, max_polylines=5, points_per_polyline=4, max_lights=2
)


def batch(n=7, seed=0):
    rng = np.random.default_rng(seed)
    b = schema.empty(SIZES, n)
    for name, col in schema.columns(SIZES).items():
        if col.dtype == object:
            b[name] = np.array([f"{name}-{i}" for i in range(n)], dtype=object)
        elif name.endswith("_valid"):
            b[name] = rng.integers(0, 2, size=b[name].shape).astype(np.uint8)
        elif col.dtype.kind == "f":
            b[name] = rng.normal(size=b[name].shape).astype(col.dtype)
        else:
            b[name] = rng.integers(0, 4, size=b[name].shape).astype(col.dtype)
    return b


def test_round_trip_is_exact(tmp_path):
    b = batch()
    write_shard(b, str(tmp_path / "a.parquet"))
    r = read_shard(str(tmp_path / "a.parquet"))
    assert schema.validate(r, SIZES, "r") == 7
    for k in b:
        assert r[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(r[k], b[k])
    assert [p.name for p in tmp_path.iterdir()] == ["a.parquet"]  # no temp file left


def test_reads_ray_style_tensor_columns():
    # What pyarrow sees of a Ray Data tensor column when ray is not imported.
    x = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    storage = pa.array([row.ravel().tolist() for row in x], type=pa.large_list(pa.float32()))
    meta = {
        b"ARROW:extension:name": b"ray.data.arrow_tensor_v2",
        b"ARROW:extension:metadata": json.dumps([3, 4]).encode(),
    }
    table = pa.Table.from_arrays(
        [storage], schema=pa.schema([pa.field("x", storage.type, metadata=meta)])
    )
    np.testing.assert_array_equal(from_arrow(table)["x"], x)


def test_shard_writer_splits_into_fixed_size_shards(tmp_path):
    w = ShardWriter(str(tmp_path / "train"), shard_size=5)
    for seed in range(3):
        w.add(batch(4, seed))
    shards = w.close()
    assert [s["rows"] for s in shards] == [5, 5, 2]
    paths = list_shards(str(tmp_path / "train"))
    assert paths == [s["path"] for s in shards]
    merged = np.concatenate([read_shard(p)["hist_xy"] for p in paths])
    np.testing.assert_array_equal(
        merged, np.concatenate([batch(4, s)["hist_xy"] for s in range(3)])
    )


def test_uri_paths(tmp_path):
    uri = f"file://{tmp_path}/s"
    write_shard(batch(2), f"{uri}/x.parquet")
    assert list_shards(uri) == [f"{uri}/x.parquet"]
    assert read_shard(f"{uri}/x.parquet")["track_id"].tolist() == ["track_id-0", "track_id-1"]


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda b: b.pop("map_xy"), "missing column 'map_xy'"),
        (lambda b: b.update(hist_xy=b["hist_xy"][:, :3]), "'hist_xy' has shape"),
        (lambda b: b.update(fut_xy=b["fut_xy"].astype(np.float64)), "'fut_xy' has dtype"),
        (lambda b: b["agents_xy"].__setitem__((4, 1, 2, 0), np.nan), "'agents_xy' row 4: NaN"),
        (lambda b: b["map_xy"].__setitem__((2, 0, 0, 1), np.inf), "'map_xy' row 2"),
        (lambda b: b["hist_valid"].__setitem__((6, 0), 3), "'hist_valid' row 6: not 0/1"),
        (lambda b: b.update(track_id=np.arange(7)), "'track_id'"),
    ],
)
def test_validate_names_column_and_row(mutate, match):
    b = batch()
    mutate(b)
    with pytest.raises(schema.SchemaError, match=match) as err:
        schema.validate(b, SIZES, "shard-3.parquet")
    assert str(err.value).startswith("shard-3.parquet: ")


def test_world_transform_round_trip():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(5, 9, 2)) * 1000 + 3e5
    origin, yaw = rng.normal(size=(5, 2)) * 1e4, rng.uniform(-np.pi, np.pi, 5)
    local = schema.to_local(pts, origin, yaw)
    np.testing.assert_allclose(schema.to_world(local, origin, yaw), pts, atol=1e-6)
    # the frame's +x axis is the heading: a point ahead of the origin lands on +x
    ahead = origin + 2 * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    np.testing.assert_allclose(
        schema.to_local(ahead[:, None], origin, yaw)[:, 0], [[2, 0]] * 5, atol=1e-9
    )


def test_collate_types():
    t = collate(batch())
    assert t["hist_valid"].dtype == torch.bool
    assert t["hist_xy"].dtype == torch.float32 and t["origin_yaw"].dtype == torch.float32
    assert t["map_type"].dtype == torch.int64
    assert "scenario_id" not in t


def test_iter_batches_covers_every_row_once_and_splits_by_rank(tmp_path):
    w = ShardWriter(str(tmp_path), shard_size=6)
    b = batch(17)
    b["agent_size"][:, 0] = np.arange(17)  # a row id we can follow through the shuffle
    w.add(b)
    paths = [s["path"] for s in w.close()]
    seen = [t["agent_size"][:, 0] for t in iter_batches(paths, 4, ["agent_size"], seed=3)]
    assert [len(s) for s in seen] == [4, 4, 4, 4, 1]
    ids = torch.cat(seen).long().tolist()
    assert sorted(ids) == list(range(17)) and ids != list(range(17))  # all rows, shuffled
    again = torch.cat(
        [t["agent_size"][:, 0] for t in iter_batches(paths, 4, ["agent_size"], seed=3)]
    )
    assert again.long().tolist() == ids  # same seed, same order
    parts = [
        torch.cat([t["agent_size"][:, 0] for t in iter_batches(paths, 4, ["agent_size"], 3, r, 2)])
        for r in range(2)
    ]
    assert sorted(torch.cat(parts).long().tolist()) == list(range(17))
    assert not set(parts[0].tolist()) & set(parts[1].tolist())
    dropped = list(iter_batches(paths, 4, ["agent_size"], seed=3, drop_last=True))
    assert all(len(t["agent_size"]) == 4 for t in dropped)


def test_beside_joins_each_row_to_its_own_columns_across_interleaved_shards(tmp_path):
    # examples in shards of 6 rows; their other columns, each row naming its shard, in files
    # of other sizes where the shards come in another order and interleave (and one file is
    # empty): every row, shuffled and oversampled, meets its own
    w = ShardWriter(str(tmp_path / "examples"), shard_size=6)
    b = batch(17)
    b["agent_size"][:, 0] = np.arange(17)
    w.add(b)
    paths = [s["path"] for s in w.close()]
    order = np.array([12, 13, 6, 14, 7, 8, 0, 1, 2, 15, 16, 9, 10, 11, 3, 4, 5])
    tags = {"tag": order.astype(np.float32) * 10, SHARD: order // 6}
    files = []
    for i, (lo, hi) in enumerate([(0, 5), (5, 5), (5, 12), (12, 17)]):
        files.append(str(tmp_path / "tags" / f"part-{i}.parquet"))
        write_shard({k: v[lo:hi] for k, v in tags.items()}, files[-1])
    beside = Beside(paths, files, ["tag"])
    repeat = {paths[1]: np.array([0, 5])}
    got = list(iter_batches(paths, 5, ["agent_size"], seed=2, repeat=repeat, beside=beside))
    ids = torch.cat([t["agent_size"][:, 0] for t in got])
    np.testing.assert_array_equal(torch.cat([t["tag"] for t in got]), ids * 10)
    assert sorted(ids.long().tolist()) == sorted([*range(17), 6, 11])
    # a shard with a row too few or too many names the folder
    with pytest.raises(ValueError, match=r"tags: 3 rows for the 6 rows of .*shard-00000"):
        Beside(paths, files[:3], ["tag"])  # the last file holds rows 3-5 of shard 0
    with pytest.raises(ValueError, match=r"tags: 9 rows for the 6 rows of .*shard-00000"):
        Beside(paths, [*files, files[3]], ["tag"])
