"""`fanout.map_split`: a split's rows through an actor pool, each once, with its shard's path."""

import numpy as np
import pytest

from orchestration.fanout import map_split
from scenes import schema
from scenes.shards import ShardWriter

SIZES = schema.SceneSizes(
    history=4, future=6, max_agents=3, max_polylines=5, points_per_polyline=4, max_lights=2
)


@pytest.mark.ray
@pytest.mark.usefixtures("local_ray")
def test_every_row_once_with_its_shards_path(tmp_path):
    class Tag:  # defined here, so Ray pickles it by value (workers cannot import tests/)
        """Each row's first history x (distinct per row here) and its path from Ray Data."""

        def __init__(self, offset: float, threads: int) -> None:
            self.offset = offset

        def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
            return {"x": batch["hist_xy"][:, 0, 0] + self.offset, "path": batch["path"]}

    writer = ShardWriter(str(tmp_path / "train"), shard_size=40)
    b = schema.empty(SIZES, 130)
    b["hist_xy"][:, 0, 0] = np.arange(130)  # row i of the split has x = i
    writer.add(b)
    shards = writer.close()
    split = {"shards": shards, "examples": 130}
    ds = map_split(
        split, ["hist_xy"], Tag, {"offset": 0.5}, actors=2, cpus_per_actor=0.5, batch_size=16,
        with_paths=True,
    )  # fmt: skip
    rows = ds.take_all()
    assert sorted(r["x"] for r in rows) == [i + 0.5 for i in range(130)]
    # row i lives in shard i // 40, and its path names that shard's file
    for r in rows:
        shard = int(r["x"]) // 40
        assert str(r["path"]).endswith(shards[shard]["path"].lstrip("/")), (r, shard)
