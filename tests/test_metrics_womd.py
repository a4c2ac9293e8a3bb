"""WOMD metrics end to end: hand-computed cases for every metric, accumulation, bad input."""

import math
import pickle
from dataclasses import replace

import pytest
import torch

from metrics import (
    OverlapInputs,
    TrajectoryType,
    WomdAccumulator,
    WomdConfig,
    WomdHorizon,
    classify_trajectory,
    womd_metrics,
)

F64 = torch.float64


def straight(batch=1, modes=1, steps=80, speed=10.0, heading=0.0):
    """Agent-centric targets driving straight at ``speed`` along ``heading``; perfect predictions.

    Future index i is (i + 1) / 10 s after the current time.
    """
    t = torch.arange(1, steps + 1, dtype=F64) / 10
    direction = torch.tensor([math.cos(heading), math.sin(heading)], dtype=F64)
    gt = (speed * t[:, None] * direction).expand(batch, steps, 2).clone()
    return {
        "pred": gt[:, None].expand(batch, modes, steps, 2).clone(),
        "probs": torch.full((batch, modes), 1 / modes, dtype=F64),
        "gt": gt,
        "valid": torch.ones(batch, steps, dtype=torch.bool),
        "gt_heading": torch.full((batch, steps), heading, dtype=F64),
        "current_speed": torch.full((batch,), speed, dtype=F64),
        "object_type": torch.ones(batch, dtype=torch.int64),
        "gt_speed": torch.full((batch, steps), speed, dtype=F64),
    }


def left_turn(modes=1):
    """A quarter circle of radius 20 m to the left over 8 s (a LEFT_TURN); perfect predictions."""
    angle = (math.pi / 2) * torch.arange(1, 81, dtype=F64) / 80
    gt = 20 * torch.stack([torch.sin(angle), 1 - torch.cos(angle)], -1)[None]
    inputs = straight(modes=modes, speed=20 * (math.pi / 2) / 8)
    inputs.update(gt=gt, pred=gt[:, None].repeat(1, modes, 1, 1), gt_heading=angle[None].clone())
    return inputs


def cat(*parts):
    return {key: torch.cat([p[key] for p in parts]) for key in parts[0]}


def lateral_error(inputs, metres, step=None, mode=0):
    """Shifts a prediction sideways (+y in the agent frame), at one future index or all."""
    index = slice(None) if step is None else step
    inputs["pred"][:, mode, index, 1] += metres
    return inputs


def test_scores_the_2hz_samples_up_to_each_horizon():
    inputs = lateral_error(straight(), 0.3, step=29)  # the 3 s sample
    # Junk between the 2 Hz samples must be ignored: indices 4, 9, ..., 79 are read.
    for index in (0, 28, 30, 78):
        inputs["pred"][:, :, index] += 100.0
    report = womd_metrics(**inputs)
    assert report["minFDE/3s/VEHICLE"] == pytest.approx(0.3)
    assert report["minADE/3s/VEHICLE"] == pytest.approx(0.3 / 6)  # samples 0..5
    assert report["minADE/5s/VEHICLE"] == pytest.approx(0.3 / 10)
    assert report["minFDE/5s/VEHICLE"] == 0.0
    assert report["minFDE/8s/VEHICLE"] == 0.0
    assert report["MissRate/3s/VEHICLE"] == 0.0
    assert report["mAP/3s/VEHICLE"] == 1.0


def test_min_over_modes_and_invalid_steps():
    inputs = lateral_error(lateral_error(straight(modes=2), 1.0, mode=0), 2.0, mode=1)
    inputs["valid"][0, 9] = False  # sample 1 missing: ADE over the other five
    inputs["pred"][0, 0, 9, 1] += 50.0  # error at an invalid step does not count
    report = womd_metrics(**inputs)
    assert report["minADE/3s/VEHICLE"] == pytest.approx(1.0)
    assert report["minFDE/3s/VEHICLE"] == pytest.approx(1.0)


def test_invalid_ground_truth_at_the_horizon_skips_fde_miss_and_map_there():
    inputs = straight()
    inputs["valid"][0, 29] = False
    report = womd_metrics(**inputs)
    assert report["minADE/3s/VEHICLE"] == 0.0  # five valid samples remain
    for metric in ("minFDE", "MissRate", "mAP", "soft-mAP"):
        assert f"{metric}/3s/VEHICLE" not in report
        assert f"{metric}/5s/VEHICLE" in report


@pytest.mark.parametrize(
    ("speed", "scale"),
    [(0.0, 0.5), (1.0, 0.5), (1.4, 0.5), (6.2, 0.75), (11.0, 1.0), (25.0, 1.0)],
)
def test_miss_thresholds_scale_with_current_speed(speed, scale):
    # 3 s lateral threshold 1.0 m, 5 s 1.8 m, 8 s 3.0 m, each times the scale.
    for margin, missed in ((-0.02, 0.0), (0.02, 1.0)):
        inputs = straight(speed=max(speed, 0.1))
        inputs["current_speed"][:] = speed
        for index, threshold in ((29, 1.0), (49, 1.8), (79, 3.0)):
            lateral_error(inputs, threshold * scale + margin, step=index)
        report = womd_metrics(**inputs)
        for horizon in ("3s", "5s", "8s"):
            assert report[f"MissRate/{horizon}/VEHICLE"] == missed, (speed, margin, horizon)


def test_errors_are_split_along_and_across_the_ground_truth_heading():
    # Heading north: a world-x error is lateral (limit 1.0 m at 3 s), world-y longitudinal (2.0 m).
    def miss_rate(dx, dy):
        inputs = straight(heading=math.pi / 2, speed=20.0)  # scale 1
        inputs["pred"][:, 0, 29] += torch.tensor([dx, dy], dtype=F64)
        return womd_metrics(**inputs)["MissRate/3s/VEHICLE"]

    assert miss_rate(0.0, 1.9) == 0.0
    assert miss_rate(0.0, 2.1) == 1.0
    assert miss_rate(0.9, 1.9) == 0.0
    assert miss_rate(1.1, 0.0) == 1.0
    assert miss_rate(-1.1, 0.0) == 1.0
    assert miss_rate(0.0, -2.1) == 1.0


def test_a_match_by_any_mode_avoids_the_miss():
    inputs = lateral_error(lateral_error(straight(modes=3), 5.0, mode=0), 5.0, mode=2)
    assert womd_metrics(**inputs)["MissRate/3s/VEHICLE"] == 0.0
    lateral_error(inputs, 5.0, mode=1)
    assert womd_metrics(**inputs)["MissRate/3s/VEHICLE"] == 1.0


@pytest.mark.parametrize(
    ("steps", "horizons"), [(80, {"3s", "5s", "8s"}), (60, {"3s", "5s"}), (49, {"3s"})]
)
def test_horizons_beyond_the_trajectory_are_skipped(steps, horizons):
    report = womd_metrics(**straight(steps=steps))
    assert {key.split("/")[1] for key in report if key.count("/") == 2} == horizons


def test_other_rates_and_horizons_through_the_config():
    # ETH/UCY-like: 12 steps at 2.5 Hz, scored at 2.5 Hz with one 4.8 s horizon.
    config = WomdConfig(
        track_steps_per_second=2.5,
        prediction_steps_per_second=2.5,
        horizons=(WomdHorizon(11, 0.5, 1.0),),
    )
    inputs = lateral_error(straight(steps=12, speed=1.5), 0.4, step=11)
    report = womd_metrics(**inputs, config=config)
    assert report["minFDE/4.8s/VEHICLE"] == pytest.approx(0.4)
    assert report["minADE/4.8s/VEHICLE"] == pytest.approx(0.4 / 12)
    assert report["MissRate/4.8s/VEHICLE"] == 1.0  # 0.4 > 0.5 m x scale 0.5


def other_agent(inputs, xy, size=(2.0, 2.0), valid=None, current_valid=True):
    """Overlap inputs with one parked agent at ``xy`` (valid at the given future indices)."""
    batch, _, steps, _ = inputs["pred"].shape
    mask = torch.ones(batch, 1, steps, dtype=torch.bool)
    if valid is not None:
        mask[:] = False
        mask[..., valid] = True
    return OverlapInputs(
        target_size=torch.tensor([[4.0, 2.0]], dtype=F64).expand(batch, 2),
        xy=torch.tensor(xy, dtype=F64).expand(batch, 1, steps, 2),
        heading=torch.zeros(batch, 1, steps, dtype=F64),
        size=torch.tensor(size, dtype=F64).expand(batch, 1, 2),
        valid=mask,
        current_valid=torch.full((batch, 1), current_valid),
    )


def overlap_rates(inputs, overlap):
    report = womd_metrics(**inputs, overlap=overlap)
    return [report[f"OverlapRate/{h}/VEHICLE"] for h in ("3s", "5s", "8s")]


def test_overlap_counts_steps_up_to_each_horizon():
    inputs = straight()  # at 2 Hz the target is at x = 5, 10, ..., 80
    assert overlap_rates(inputs, other_agent(inputs, (15.0, 0.0))) == [1.0, 1.0, 1.0]
    assert overlap_rates(inputs, other_agent(inputs, (60.0, 0.0))) == [0.0, 0.0, 1.0]
    assert overlap_rates(inputs, other_agent(inputs, (15.0, 2.5))) == [0.0, 0.0, 0.0]
    # Side by side: 2 m wide boxes 2 m apart only touch.
    assert overlap_rates(inputs, other_agent(inputs, (15.0, 2.0))) == [0.0, 0.0, 0.0]


def test_overlap_needs_the_other_agent_now_and_at_that_2hz_step():
    inputs = straight()
    absent_now = other_agent(inputs, (15.0, 0.0), current_valid=False)
    assert overlap_rates(inputs, absent_now) == [0.0, 0.0, 0.0]
    # Valid only at 10 Hz index 13, between the 2 Hz samples 9 and 14.
    between = other_agent(inputs, (13.0, 0.0), valid=[13])
    assert overlap_rates(inputs, between) == [0.0, 0.0, 0.0]
    at_sample = other_agent(inputs, (15.0, 0.0), valid=[14])
    assert overlap_rates(inputs, at_sample) == [1.0, 1.0, 1.0]


def test_overlap_uses_the_most_probable_mode_with_a_finite_difference_heading():
    inputs = lateral_error(straight(modes=2), 10.0, mode=1)
    parked = other_agent(inputs, (15.0, 10.0))  # only mode 1 passes through it
    inputs["probs"] = torch.tensor([[0.7, 0.3]], dtype=F64)
    assert overlap_rates(inputs, parked)[0] == 0.0
    inputs["probs"] = torch.tensor([[0.3, 0.7]], dtype=F64)
    assert overlap_rates(inputs, parked)[0] == 1.0
    # Equal probabilities: the first mode, like std::max_element.
    inputs["probs"] = torch.tensor([[0.5, 0.5]], dtype=F64)
    assert overlap_rates(inputs, parked)[0] == 0.0
    # Driving north the 4 m x 2 m box is 2 m wide along x: a box 2.5 m to the side is clear,
    # which it would not be if the box kept facing +x.
    north = straight(heading=math.pi / 2)
    assert overlap_rates(north, other_agent(north, (2.5, 15.0)))[0] == 0.0
    assert overlap_rates(straight(), other_agent(straight(), (17.5, 0.0)))[0] == 1.0


def test_overlap_reads_box_sizes_per_step_when_given():
    inputs = straight()
    parked = other_agent(inputs, (15.0, 2.5))  # 2.5 m to the side: clear with 2 m wide boxes
    grows = torch.full((1, 1, 80, 2), 2.0, dtype=F64)
    grows[:, :, 14] = 4.0  # 4 m wide at the 2 Hz step where the target passes (index 14)
    assert overlap_rates(inputs, replace(parked, size=grows)) == [1.0, 1.0, 1.0]
    grows[:, :, 14] = 2.0
    grows[:, :, 13] = 4.0  # between 2 Hz steps: never looked at
    assert overlap_rates(inputs, replace(parked, size=grows)) == [0.0, 0.0, 0.0]
    target = torch.full((1, 80, 2), 2.0, dtype=F64)
    target[:, 14, 1] = 4.0  # now the target is the wide one at that step
    assert overlap_rates(inputs, replace(parked, target_size=target)) == [1.0, 1.0, 1.0]


def test_no_overlap_inputs_no_overlap_rate():
    assert not any(key.startswith("OverlapRate") for key in womd_metrics(**straight()))


def test_all_invalid_ground_truth_counts_only_for_overlap():
    good, empty = straight(), lateral_error(straight(), 30.0)
    empty["valid"][:] = False
    inputs = cat(good, empty)
    overlap = other_agent(inputs, (15.0, 30.0))  # only the wrong prediction runs into it
    report = womd_metrics(**inputs, overlap=overlap)
    assert report["minADE/3s/VEHICLE"] == 0.0
    assert report["MissRate/3s/VEHICLE"] == 0.0
    assert report["mAP/3s/VEHICLE"] == 1.0
    assert report["OverlapRate/3s/VEHICLE"] == 0.5  # the official code measures it regardless
    alone = womd_metrics(**empty, overlap=other_agent(empty, (15.0, 30.0)))
    assert set(alone) == {
        f"OverlapRate/{h}/{t}" for h in ("3s", "5s", "8s") for t in ("VEHICLE", "avg")
    } | {"OverlapRate/avg", "objects/VEHICLE"}


def two_object_map_case():
    # Object A: both modes match (0.6, 0.4). Object B: 0.7 misses, 0.3 matches.
    a = straight(modes=2)
    a["probs"] = torch.tensor([[0.6, 0.4]], dtype=F64)
    b = lateral_error(straight(modes=2), 5.0, mode=0)
    b["probs"] = torch.tensor([[0.7, 0.3]], dtype=F64)
    return cat(a, b)


def test_duplicate_matches_map_versus_soft_map():
    report = womd_metrics(**two_object_map_case())
    # Pooled: 0.7 F, 0.6 T, 0.4 F (A's second match), 0.3 T; soft-mAP drops the 0.4 sample.
    assert report["mAP/3s/VEHICLE"] == pytest.approx(0.5)
    assert report["soft-mAP/3s/VEHICLE"] == pytest.approx(2 / 3)


def test_equal_confidences_rank_the_false_positive_first():
    inputs = lateral_error(straight(modes=2), 5.0, mode=1)  # 0.5 T and 0.5 F
    report = womd_metrics(**inputs)
    assert report["mAP/3s/VEHICLE"] == pytest.approx(0.5)
    assert report["soft-mAP/3s/VEHICLE"] == pytest.approx(0.5)


def test_map_averages_non_empty_buckets_and_merges_right_u_turns():
    straight_hit = straight()
    turn_miss = lateral_error(left_turn(), 10.0)
    # STRAIGHT AP 1 and LEFT_TURN AP 0: mean over these two buckets, not over eight.
    assert womd_metrics(**cat(straight_hit, turn_miss))["mAP/8s/VEHICLE"] == pytest.approx(0.5)

    def mirrored(inputs):
        inputs = {k: v.clone() for k, v in inputs.items()}
        inputs["gt"][..., 1] *= -1
        inputs["pred"][..., 1] *= -1
        inputs["gt_heading"] *= -1
        return inputs

    def u_turn(miss):
        # Clockwise on a 5 m circle for 1.1 half-turns: ends behind the start, to the right.
        angle = -1.1 * math.pi * torch.arange(1, 81, dtype=F64) / 80
        gt = 5 * torch.stack([-torch.sin(angle), torch.cos(angle) - 1], -1)[None]
        inputs = straight(speed=5 * 1.1 * math.pi / 8)
        inputs.update(gt=gt, pred=gt[:, None] + miss, gt_heading=angle[None].clone())
        return inputs

    right_hit, u_turn_miss = mirrored(left_turn()), u_turn(10.0)
    kinds = [
        int(
            classify_trajectory(
                x["gt"],
                x["valid"],
                x["gt_heading"],
                x["gt_speed"],
                torch.zeros(1, 2, dtype=F64),
                torch.zeros(1, dtype=F64),
                x["current_speed"],
            )
        )
        for x in (right_hit, u_turn_miss)
    ]
    assert kinds == [TrajectoryType.RIGHT_TURN, TrajectoryType.RIGHT_U_TURN]
    # One bucket (RIGHT_TURN) holding both: samples 1.0 F then 1.0 T over 2 objects -> 0.25.
    # Kept apart the mean would be (1 + 0) / 2.
    report = womd_metrics(**cat(right_hit, u_turn_miss))
    assert report["mAP/8s/VEHICLE"] == pytest.approx(0.25)


def test_object_types_and_averages():
    vehicle, pedestrian, other = (
        straight(),
        lateral_error(straight(), 1.0),
        lateral_error(straight(), 4.0),
    )
    pedestrian["object_type"][:] = 2
    other["object_type"][:] = 0
    report = womd_metrics(**cat(vehicle, pedestrian, other))
    assert report["minADE/3s/VEHICLE"] == 0.0
    assert report["minADE/3s/PEDESTRIAN"] == pytest.approx(1.0)
    assert report["minADE/3s/OTHER"] == pytest.approx(4.0)
    assert "minADE/3s/CYCLIST" not in report
    # OTHER stays out of the averages; absent cyclists do not count as zeros.
    assert report["minADE/3s/avg"] == pytest.approx(0.5)
    assert report["minADE/avg"] == pytest.approx(0.5)


def random_batch(seed, batch=40, agents=3):
    g = torch.Generator().manual_seed(seed)

    def r(*shape):
        return torch.rand(*shape, generator=g, dtype=F64)

    heading = (r(batch, 1) - 0.5) * 2 + (r(batch, 1) - 0.5) * torch.linspace(0, 3, 80)
    speed = 15 * r(batch, 1).expand(batch, 80)
    step = 0.1 * speed[..., None] * torch.stack([torch.cos(heading), torch.sin(heading)], -1)
    gt = step.cumsum(1)
    pred = gt[:, None] + 3 * (r(batch, 6, 80, 2) - 0.5) * torch.linspace(0, 2, 80)[:, None]
    probs = r(batch, 6) + 0.01
    inputs = {
        "pred": pred,
        "probs": probs / probs.sum(1, keepdim=True),
        "gt": gt,
        "valid": r(batch, 80) > 0.1,
        "gt_heading": heading,
        "current_speed": speed[:, 0] * r(batch),
        "object_type": (4 * r(batch)).long(),
        "gt_speed": speed,
    }
    overlap = OverlapInputs(
        target_size=1 + 4 * r(batch, 2),
        xy=gt[:, None] + 20 * (r(batch, agents, 1, 2) - 0.5),
        heading=heading[:, None].expand(batch, agents, 80),
        size=1 + 4 * r(batch, agents, 2),
        valid=r(batch, agents, 80) > 0.2,
        current_valid=r(batch, agents) > 0.2,
    )
    return inputs, overlap


def slice_inputs(inputs, overlap, start, stop):
    part = {k: v[start:stop] for k, v in inputs.items()}
    fields = {k: getattr(overlap, k)[start:stop] for k in overlap.__dataclass_fields__}
    return part, OverlapInputs(**fields)


def test_counts_every_object_of_each_type_measured_or_not():
    # Three vehicles and a cyclist; one vehicle's future all invalid (no metric measures it,
    # but it is an object of the split all the same). No pedestrian: no count for them.
    inputs = cat(straight(batch=3), straight(batch=1))
    inputs["object_type"][3] = 3
    inputs["valid"][0] = False
    report = womd_metrics(**inputs)
    assert report["objects/VEHICLE"] == 3.0 and report["objects/CYCLIST"] == 1.0
    assert "objects/PEDESTRIAN" not in report


def test_results_do_not_depend_on_batching_or_merging():
    inputs, overlap = random_batch(0, batch=97)
    whole = womd_metrics(**inputs, overlap=overlap)
    assert len(whole) > 50

    chunked = WomdAccumulator()
    for start, stop in ((0, 1), (1, 11), (11, 41), (41, 97)):
        part, part_overlap = slice_inputs(inputs, overlap, start, stop)
        chunked.update(**part, overlap=part_overlap)
    assert chunked.compute() == whole

    # Workers return plain states (picklable); the driver merges them.
    driver = WomdAccumulator()
    for start, stop in ((0, 50), (50, 97)):
        worker = WomdAccumulator()
        part, part_overlap = slice_inputs(inputs, overlap, start, stop)
        worker.update(**part, overlap=part_overlap)
        driver.merge(pickle.loads(pickle.dumps(worker.state())))
    assert driver.compute() == whole


def test_reports_are_the_same_in_a_world_frame():
    inputs, overlap = random_batch(1)
    batch = inputs["pred"].shape[0]
    g = torch.Generator().manual_seed(2)
    theta = 2 * math.pi * torch.rand(batch, generator=g, dtype=F64)
    shift = 100 * torch.randn(batch, 2, generator=g, dtype=F64)
    rotation = torch.stack(
        [torch.stack([theta.cos(), -theta.sin()], -1), torch.stack([theta.sin(), theta.cos()], -1)],
        -2,
    )  # [B, 2, 2]

    def move(xy):
        view = xy.reshape(batch, -1, 2)
        return (view @ rotation.transpose(1, 2) + shift[:, None]).reshape(xy.shape)

    def turn(angle):
        return angle + theta.reshape(batch, *[1] * (angle.dim() - 1))

    world = dict(
        inputs,
        pred=move(inputs["pred"]),
        gt=move(inputs["gt"]),
        gt_heading=turn(inputs["gt_heading"]),
    )
    world_overlap = OverlapInputs(
        target_size=overlap.target_size,
        xy=move(overlap.xy),
        heading=turn(overlap.heading),
        size=overlap.size,
        valid=overlap.valid,
        current_valid=overlap.current_valid,
    )
    local = womd_metrics(**inputs, overlap=overlap)
    moved = womd_metrics(**world, overlap=world_overlap, current_xy=shift, current_heading=theta)
    assert moved.keys() == local.keys()
    for key in local:
        assert moved[key] == pytest.approx(local[key], abs=1e-9), key


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"pred": torch.zeros(2, 7, 80, 2), "probs": torch.full((2, 7), 1 / 7)},
            "pred: 7 modes exceed max_predictions=6",
        ),
        ({"probs": torch.full((2, 2), 0.4, dtype=F64)}, "probs: row 0 sums to 0.8"),
        (
            {"gt_heading": torch.zeros(2, 79)},
            r"gt_heading: shape \[2, 79\] does not match gt \[2, 80, 2\]",
        ),
        ({"gt_speed": torch.full((2, 80), float("nan"))}, "gt_speed: NaN or inf at a valid step"),
        ({"current_speed": torch.zeros(3)}, r"current_speed: shape \[3\] does not match pred"),
        (
            {"object_type": torch.tensor([1, 4])},
            r"object_type: expected integers in \[0, 1, 2, 3\]",
        ),
        ({"object_type": torch.tensor([1.0, 2.0])}, "object_type: expected integers"),
        ({"current_xy": torch.zeros(2, 3)}, r"current_xy: shape \[2, 3\] does not match pred"),
        ({"current_heading": torch.zeros(2, 1)}, r"current_heading: shape \[2, 1\] does not match"),
    ],
)
def test_bad_input_raises_one_line_errors(change, message):
    inputs = straight(batch=2, modes=2)
    inputs.update(change)
    with pytest.raises(ValueError, match=message) as error:
        womd_metrics(**inputs)
    assert "\n" not in str(error.value)


def test_bad_overlap_inputs_name_the_field():
    inputs = straight(batch=2)
    overlap = other_agent(inputs, (15.0, 0.0))
    broken = OverlapInputs(**{**overlap.__dict__, "heading": torch.zeros(2, 1, 79)})
    with pytest.raises(
        ValueError, match=r"overlap.heading: shape \[2, 1, 79\] does not match overlap.xy"
    ):
        womd_metrics(**inputs, overlap=broken)
    broken = OverlapInputs(**{**overlap.__dict__, "valid": overlap.valid.float()})
    with pytest.raises(ValueError, match=r"overlap\.valid: expected a bool tensor"):
        womd_metrics(**inputs, overlap=broken)


def test_merge_rejects_states_of_another_config():
    worker = WomdAccumulator(WomdConfig(max_predictions=8))
    worker.update(**straight(modes=7))
    with pytest.raises(
        ValueError, match=r"state: 'confidence' has shape \[1, 8\], expected \[1, 6\]"
    ):
        WomdAccumulator().merge(worker.state())


def test_config_rejects_incompatible_rates():
    with pytest.raises(ValueError, match="not an integer multiple"):
        WomdConfig(track_steps_per_second=10, prediction_steps_per_second=3)
    with pytest.raises(ValueError, match="speed_lower_bound must be below"):
        WomdConfig(speed_lower_bound=12.0)
