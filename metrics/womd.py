"""WOMD motion metrics over a whole split: accumulate per-example records, compute once.

mAP pools predictions over the split, so a per-batch average would be wrong. ``WomdAccumulator``
keeps plain numpy records (``state()``), which a Ray worker can return and the driver can
``merge()``; ``compute()`` gives the flat report. Results do not depend on how examples are batched.

Report keys, ``{metric}/{horizon}/{type}`` with horizons named by seconds (``3s``, ``5s``, ``8s``):

- ``minADE``, ``minFDE`` (m), ``MissRate``, ``OverlapRate`` (only when overlap inputs were given),
  ``mAP``, ``soft-mAP``;
- types ``VEHICLE``, ``PEDESTRIAN``, ``CYCLIST``, and ``OTHER`` for object type 0;
- ``{metric}/{horizon}/avg``: mean over vehicles, pedestrians and cyclists (OTHER excluded, as on
  the leaderboard); ``{metric}/avg``: mean over all those (horizon, type) cells;
- ``objects/{type}``: the examples of each type, so a reader can weigh the equal-weight averages
  (a type of 28 objects moves ``{metric}/avg`` as much as one of 1,525).

A cell with no measurement (e.g. every ground truth invalid at that horizon) is left out, where
the official code would report 0.0 and pull the averages down; the averages cover the cells there.

Semantics, as in waymo-open-dataset's ``motion_metrics.cc`` / ``motion_metrics_utils.cc`` (checked
against its TF op, see tests/test_metrics_womd_peer.py):

- ``pred`` is subsampled to the prediction rate first (see ``metrics.womd_records``); minADE
  averages the 2 Hz samples up to the horizon over valid ground truth, minFDE takes the horizon's
  sample and is not measured where the ground truth is invalid there.
- Miss: the error at the horizon is rotated into the ground-truth heading at that step, divided by
  the speed scale, and matches when both ``|lateral|`` and ``|longitudinal|`` are within the
  thresholds (inclusive); a miss is no matching mode. Not measured where the ground truth is
  invalid at the horizon.
- Overlap: the most probable mode's boxes (headings from finite differences of the 2 Hz path)
  against every other agent valid now and at that step, any step up to the horizon; measured for
  every example, even one whose ground truth is all invalid, as the official code does.
- mAP / soft-mAP: see ``metrics.average_precision``; objects are bucketed by
  ``metrics.trajectory_type`` on their whole future, right U-turns counted as right turns.
"""

from __future__ import annotations

import numpy as np
import torch

from metrics.average_precision import mean_average_precision
from metrics.womd_config import AVERAGED_OBJECT_TYPES, OBJECT_TYPE_NAMES, WomdConfig
from metrics.womd_records import OverlapInputs, record_layout, womd_records

# Report name -> record holding one value per example and horizon (NaN: not measured).
_MEAN_METRICS = {
    "minADE": "min_ade",
    "minFDE": "min_fde",
    "MissRate": "miss",
    "OverlapRate": "overlap",
}
_AP_METRICS = {"mAP": False, "soft-mAP": True}  # name -> soft


class WomdAccumulator:
    """Collects WOMD records batch by batch; mergeable across workers; computes the report."""

    def __init__(self, config: WomdConfig | None = None) -> None:
        """Starts empty.

        Args:
            config: Metric settings; the official challenge configuration when None.
        """
        self.config = WomdConfig() if config is None else config
        self._layout = record_layout(self.config)
        self._parts: list[dict[str, np.ndarray]] = []

    def update(
        self,
        pred: torch.Tensor,
        probs: torch.Tensor,
        gt: torch.Tensor,
        valid: torch.Tensor,
        gt_heading: torch.Tensor,
        current_speed: torch.Tensor,
        object_type: torch.Tensor,
        *,
        gt_speed: torch.Tensor,
        current_xy: torch.Tensor | None = None,
        current_heading: torch.Tensor | None = None,
        overlap: OverlapInputs | None = None,
    ) -> None:
        """Adds one batch of examples, one target agent each.

        ``pred`` and ``gt`` hold the future only, at ``config.track_steps_per_second`` (index 0 is
        one step after the current time); they are subsampled here as the official code does.

        Args:
            pred: Trajectory means ``[B, K, T, 2]``, ``K <= config.max_predictions`` (select the
                top modes before); NaN or inf anywhere raises.
            probs: Mode probabilities ``[B, K]``, rows summing to 1 (checked, not renormalised);
                they rank predictions for mAP and pick the mode for the overlap rate.
            gt: Ground-truth future positions ``[B, T, 2]``, same frame as ``pred``.
            valid: Ground-truth validity ``[B, T]`` (bool).
            gt_heading: Ground-truth headings in radians ``[B, T]``: the miss test rotates errors
                into them, the trajectory classifier compares the last valid one.
            current_speed: Target speed at the current time ``[B]`` (m/s); scales the thresholds.
            object_type: 1 vehicle, 2 pedestrian, 3 cyclist, 0 other / unset ``[B]`` (int).
            gt_speed: Ground-truth speeds in m/s ``[B, T]``; the trajectory classifier reads the
                last valid one (the official code takes it from the state's velocity).
            current_xy: Target position at the current time ``[B, 2]``; None means the origin of
                an agent-centric frame.
            current_heading: Target heading at the current time ``[B]``; None means 0 (+x).
            overlap: Other agents and the target's box; without it no overlap rate is reported.
        """
        self._parts.append(
            womd_records(
                self.config,
                pred,
                probs,
                gt,
                valid,
                gt_heading,
                current_speed,
                object_type,
                gt_speed=gt_speed,
                current_xy=current_xy,
                current_heading=current_heading,
                overlap=overlap,
            )
        )

    def state(self) -> dict[str, np.ndarray]:
        """All records so far as plain numpy arrays (picklable; feed to another's ``merge``)."""
        state = {
            key: np.concatenate([part[key] for part in self._parts])
            if self._parts
            else np.zeros((0, *shape), dtype=dtype)
            for key, (shape, dtype) in self._layout.items()
        }
        self._parts = [state]  # later calls need not concatenate again
        return state

    def merge(self, state: dict[str, np.ndarray]) -> None:
        """Adds records returned by another accumulator's ``state()`` (same config).

        Args:
            state: Arrays keyed as ``state()`` returns them.
        """
        if set(state) != set(self._layout):
            raise ValueError(f"state: keys {sorted(state)} are not {sorted(self._layout)}")
        count = len(state["object_type"])
        part = {}
        for key, (shape, dtype) in self._layout.items():
            array = np.asarray(state[key])
            if array.shape != (count, *shape):
                raise ValueError(
                    f"state: {key!r} has shape {list(array.shape)}, "
                    f"expected {[count, *shape]} (another config?)"
                )
            part[key] = array.astype(dtype, copy=False)
        self._parts.append(part)

    def compute(self) -> dict[str, float]:
        """The flat report described in the module docstring, over everything accumulated."""
        state = self.state()
        report: dict[str, float] = {}
        present = [t for t in OBJECT_TYPE_NAMES if (state["object_type"] == t).any()]
        for object_type in present:
            count = (state["object_type"] == object_type).sum()
            report[f"objects/{OBJECT_TYPE_NAMES[object_type]}"] = float(count)
        for h, horizon in enumerate(self.config.horizon_names):
            for object_type in present:
                rows = state["object_type"] == object_type
                name = OBJECT_TYPE_NAMES[object_type]
                for metric, key in _MEAN_METRICS.items():
                    values = state[key][rows, h]
                    values = values[~np.isnan(values)]
                    if values.size:
                        report[f"{metric}/{horizon}/{name}"] = float(values.mean())
                # An object counts for mAP where its miss is measured (ground truth valid at the
                # step); that implies a valid future state, so its trajectory type is known.
                measured = rows & ~np.isnan(state["miss"][:, h])
                for metric, soft in _AP_METRICS.items():
                    value = mean_average_precision(
                        state["confidence"][measured],
                        state["match"][measured, h],
                        state["trajectory_type"][measured],
                        soft,
                    )
                    if value is not None:
                        report[f"{metric}/{horizon}/{name}"] = value
        report.update(_averages(report, self.config.horizon_names))
        return report


def _averages(report: dict[str, float], horizons: tuple[str, ...]) -> dict[str, float]:
    """``metric/horizon/avg`` and ``metric/avg`` over the vehicle, pedestrian and cyclist cells."""
    averaged = [OBJECT_TYPE_NAMES[t] for t in AVERAGED_OBJECT_TYPES]
    out = {}
    for metric in (*_MEAN_METRICS, *_AP_METRICS):
        cells = []
        for horizon in horizons:
            values = [report[k] for t in averaged if (k := f"{metric}/{horizon}/{t}") in report]
            if values:
                out[f"{metric}/{horizon}/avg"] = float(np.mean(values))
            cells += values
        if cells:
            out[f"{metric}/avg"] = float(np.mean(cells))
    return out


def womd_metrics(
    pred: torch.Tensor,
    probs: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor,
    gt_heading: torch.Tensor,
    current_speed: torch.Tensor,
    object_type: torch.Tensor,
    *,
    gt_speed: torch.Tensor,
    current_xy: torch.Tensor | None = None,
    current_heading: torch.Tensor | None = None,
    overlap: OverlapInputs | None = None,
    config: WomdConfig | None = None,
) -> dict[str, float]:
    """WOMD metrics of one set of examples; for a split use ``WomdAccumulator`` across batches.

    Arguments as in ``WomdAccumulator.update``; ``config`` defaults to the challenge settings.

    Returns:
        The flat report described in the module docstring.
    """
    accumulator = WomdAccumulator(config)
    accumulator.update(
        pred,
        probs,
        gt,
        valid,
        gt_heading,
        current_speed,
        object_type,
        gt_speed=gt_speed,
        current_xy=current_xy,
        current_heading=current_heading,
        overlap=overlap,
    )
    return accumulator.compute()
