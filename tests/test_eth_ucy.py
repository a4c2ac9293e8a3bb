"""ETH/UCY reader: the published window counts per test scene, round trip, causal motion, and
no model input that reads a position after the current step."""

from pathlib import Path

import numpy as np
import pytest
import torch

from models.presets import PRESETS
from models.wayformer import INPUT_KEYS, Wayformer
from orchestration.config import DATA_PRESETS
from orchestration.stages import prepare_real
from scenes import stats
from scenes.readers import eth_ucy
from scenes.readers.agent_centric import to_examples
from scenes.schema import DataError, to_world, validate
from scenes.shards import concat, iter_batches, write_shard

D = DATA_PRESETS["eth_ucy"]
SIZES = D.sizes()
# shared/data/eth_ucy/SOURCES.md: windows and agent-windows per held-out scene (SGAN protocol).
PUBLISHED = {
    "eth": (70, 181),
    "hotel": (301, 1053),
    "univ": (947, 24334),
    "zara1": (602, 2253),
    "zara2": (921, 5833),
}


def windows(path):
    for scene in eth_ucy.scenes(str(path), D.history_steps, D.future_steps, D.dt):
        batch = to_examples(scene, SIZES, D.max_targets, D.map_spacing)
        yield scene, batch


@pytest.mark.slow
@pytest.mark.parametrize("scene", list(PUBLISHED))
def test_test_split_counts_match_the_published_ones(shared_data, scene):
    n_windows = n_examples = 0
    for path in sorted((shared_data / "eth_ucy" / scene / "test").glob("*.txt")):
        for _, batch in windows(path):
            n_windows += 1
            n_examples += len(batch["track_id"])
    assert (n_windows, n_examples) == PUBLISHED[scene]


def test_round_trip_and_causal_motion(shared_data):
    path = shared_data / "eth_ucy" / "eth" / "test" / "biwi_eth.txt"
    rows = np.loadtxt(path)
    scene, b = next(windows(path))
    validate(b, SIZES, str(path))
    frames = np.unique(rows[:, 0])
    start = frames.tolist().index(float(scene.scenario_id.split("/")[1]))
    window = frames[start : start + D.history_steps + D.future_steps]
    H = D.history_steps
    for i, track in enumerate(b["track_id"]):
        mine = rows[rows[:, 1] == float(track)]
        xy = np.array([mine[mine[:, 0] == f, 2:4][0] for f in window])
        o, yaw = b["origin_xy"][i : i + 1], b["origin_yaw"][i : i + 1]
        np.testing.assert_allclose(to_world(b["hist_xy"][i : i + 1], o, yaw)[0], xy[:H], atol=1e-4)
        np.testing.assert_allclose(to_world(b["fut_xy"][i : i + 1], o, yaw)[0], xy[H:], atol=1e-4)
        # Velocity at the current step is the backward difference, in the target's frame.
        v = to_world(b["hist_vel"][i : i + 1, -1:], np.zeros((1, 2)), yaw)[0, 0]
        np.testing.assert_allclose(v, (xy[H - 1] - xy[H - 2]) / D.dt, atol=1e-4)
        assert b["hist_valid"][i].all() and b["fut_valid"][i].all()
    assert b["agents_valid"].any() and not b["map_valid"].any() and not b["lights_valid"].any()


def test_heading_uses_no_future_frames(shared_data):
    path = shared_data / "eth_ucy" / "hotel" / "test" / "biwi_hotel.txt"
    for scene, _ in windows(path):
        cut = scene.current + 1
        changed = scene.xy.copy()
        changed[:, cut:] += 5.0 * np.random.default_rng(0).normal(size=changed[:, cut:].shape)
        vel, heading = eth_ucy._motion(changed, scene.valid, scene.current, D.dt)
        np.testing.assert_array_equal(heading[:, :cut], scene.heading[:, :cut])
        np.testing.assert_array_equal(vel[:, :cut], scene.vel[:, :cut])


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("790\t1.0\tnan\t3.79", "line 2: NaN or inf value"),
        ("790\t1.0\t9.57", r"line 2: expected 4 columns \(frame_id ped_id x y\), got 3"),
        ("790\t1.0\tx\t3.79", "line 2: could not convert"),
    ],
)
def test_bad_line_is_named(shared_data, tmp_path, line, message):
    lines = (shared_data / "eth_ucy" / "eth" / "test" / "biwi_eth.txt").read_text().splitlines()
    lines[1] = line
    path = tmp_path / "biwi_eth.txt"
    path.write_text("\n".join(lines))
    with pytest.raises(DataError, match=message) as err:
        list(windows(path))
    assert str(err.value).startswith(f"{path}: line 2: ")


# One raw file of each held-out scene's test split (univ: the smaller of its two).
LEAK_FILES = {
    "eth": "eth/test/biwi_eth.txt",
    "hotel": "hotel/test/biwi_hotel.txt",
    "univ": "univ/test/students003.txt",
    "zara1": "zara1/test/crowds_zara01.txt",
    "zara2": "zara2/test/crowds_zara02.txt",
}
# What fixes an example's frame besides its inputs: a model's output is read in it.
FRAME_KEYS = ("origin_xy", "origin_yaw", "scenario_id", "track_id")


def _prepared(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Scenario id -> the example rows prepare writes for that window (`prepare_real`'s read of
    one file, as its Ray task runs it, validation included)."""
    batches, _, skipped = prepare_real._read_group(D, [str(path)], stop_at_error=True)
    assert not skipped
    return {str(b["scenario_id"][0]): b for b in batches}


def _start(scenario_id: str, frames: np.ndarray) -> int:
    """Index in `frames` of a window's first frame (its id is `<stem>/<frame_id>`)."""
    return int(np.searchsorted(frames, float(scenario_id.rsplit("/", 1)[1])))


def _future_moved(src: Path, dst: Path, moved: set[float], ghosts: list[str]) -> None:
    """`src` copied to `dst` with every row of a frame in `moved` shifted by about a metre
    (every pedestrian of that frame) and the `ghosts` rows appended; other lines verbatim,
    so what is not moved parses to the same bits."""
    rng = np.random.default_rng(53)
    out = []
    for line in src.read_text().splitlines():
        parts = line.split()
        if parts and float(parts[0]) in moved:
            x, y = (float(v) + rng.normal() for v in parts[2:4])
            line = f"{parts[0]}\t{parts[1]}\t{x:.6f}\t{y:.6f}"
        out.append(line)
    dst.write_text("\n".join(out + ghosts) + "\n")


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    if a.dtype == object:
        return a.tolist() == b.tolist()
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.slow
@pytest.mark.parametrize("scene", list(LEAK_FILES))
def test_no_model_input_reads_a_position_after_the_current_step(shared_data, tmp_path, scene):
    """Leaks known on this benchmark: velocities by central differences, which read the next
    position (StanfordASL/Trajectron-plus-plus#53), and a scene centred on the mean of its past
    and future positions (Khrylx/AgentFormer#5). Here every position after the current step of
    a set of windows is moved in a copy of the raw file, and a pedestrian is added who appears
    only after it: every model input, the frame, the normalisation scales and the model's
    output stay bit-identical while the futures change."""
    H, T = D.history_steps, D.future_steps
    # The protocol: 8 observed frames (the current one last), then 12 predicted, 0.4 s apart.
    assert (H, T, D.dt) == (8, 12, 0.4) and (SIZES.history, SIZES.future) == (8, 12)
    src = shared_data / "eth_ucy" / LEAK_FILES[scene]
    rows = np.loadtxt(src)
    frames = np.unique(rows[:, 0])
    before = _prepared(src)
    for sid in before:  # annotated frames are 10 ids (0.4 s) apart in every window read
        i = _start(sid, frames)
        assert np.all(np.diff(frames[i : i + H + T]) == 10), sid
    # Windows far enough apart that moving one's future leaves the next one's frames alone.
    picked, moved, ghosts, last = [], set(), [], -np.inf
    for sid in sorted(before, key=lambda k: _start(k, frames)):
        current = _start(sid, frames) + H - 1
        if current - H + 1 <= last:
            continue
        picked.append(sid)
        moved |= set(frames[current + 1 : current + T + 1].tolist())
        last = current + T
        # A ghost 0.3 m from the first target, in every future frame only: it would be the
        # nearest neighbour if neighbours were chosen on future presence.
        target = float(before[sid]["track_id"][0])
        here = rows[(rows[:, 0] == frames[current]) & (rows[:, 1] == target), 2:4][0]
        ghost = rows[:, 1].max() + 1 + len(picked)
        ghosts += [
            f"{f:.1f}\t{ghost:.1f}\t{here[0] + 0.3:.6f}\t{here[1]:.6f}"
            for f in frames[current + 1 : current + T + 1]
        ]
    assert len(picked) >= 5
    changed = tmp_path / src.name
    _future_moved(src, changed, moved, ghosts)
    after = _prepared(changed)
    assert after.keys() == before.keys()  # the same windows, targets and rows

    for sid in picked:
        a, b = before[sid], after[sid]
        for key in (*INPUT_KEYS, *FRAME_KEYS):
            assert _same_bits(a[key], b[key]), (sid, key)
        # every future step of every target moved, and every neighbour's where it has one
        assert (a["fut_xy"] != b["fut_xy"]).any(-1).all(), sid
        neighbour_moved = (a["agents_fut_xy"] != b["agents_fut_xy"]).any(-1)
        assert np.array_equal(neighbour_moved, a["agents_fut_valid"].astype(bool)), sid
    # The comparison sees a moved frame: every window that observes one has other inputs.
    seen = [sid for sid in before if set(frames[_start(sid, frames) :][:H].tolist()) & moved]
    assert seen and all((before[s]["hist_xy"] != after[s]["hist_xy"]).any() for s in seen)

    # What the model reads, through the shards training reads: same inputs, same output, same
    # normalisation scales (the train split's; only its prior reads the train futures).
    batches = []
    for name, examples in (("before", before), ("after", after)):
        path = str(tmp_path / f"{name}.parquet")
        write_shard(concat([examples[sid] for sid in picked]), path)
        (batch,) = iter_batches([path], batch_size=1 << 20)
        batches.append(batch)
    a, b = batches
    for key in INPUT_KEYS:
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["fut_xy"], b["fut_xy"])
    scales_a, scales_b = stats.compute([a], D.dt), stats.compute([b], D.dt)
    assert (scales_a.position, scales_a.velocity) == (scales_b.position, scales_b.velocity)
    assert scales_a.residual != scales_b.residual  # the prior: train futures only
    torch.manual_seed(0)
    model = Wayformer(PRESETS["tiny"], SIZES, scales_a).eval()
    with torch.no_grad():  # the whole batch, futures included: the model must not read them
        out_a, out_b = model(a), model(b)
    for name in ("logits", "mean", "log_std"):
        assert torch.equal(getattr(out_a, name), getattr(out_b, name)), name
