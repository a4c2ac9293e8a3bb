"""Where an ensemble of 2k teachers loses soft-mAP to its halves: its confidences or its modes.

    python -m benchmarks.studies.bench_sharpen preset=study output=runs/k8b K=8 "seeds=[8,...,15]"
        # the overrides of a finished run: its teachers are read from <output>/models/
    python -m benchmarks.studies.bench_sharpen K=8 output=runs/default \
        eval.split=train eval.val_seed=1  # the default's K=8 on 14k rows of the seed-1 world

On the synthetic study (docs/results/synthetic-study.md) soft-mAP falls from K=4 to K=8 in both
draws of teachers, while minADE, MR, brier-minFDE and NLL improve. soft-mAP ranks every agent's
modes by their confidence across the whole split, so it can fall because the modes are worse or
because their confidences rank worse. This benchmark separates the two: it reads the ensembles
of the run's first half of teachers, its second half and all of them (mixed at tau 1 and reduced
to `eval.num_modes` as the run reads them), then sharpens each reduced mixture's weights, pi ∝
pi^(1/t), which leaves its trajectories (and so minADE) as they are. If the whole ensemble's
soft-mAP at some t passes its halves' at their best t, what it lost was calibration. WOMD's
soft-mAP is the mean over vehicles, pedestrians and cyclists with equal weight, so the second
table gives each type's (mean over the horizons) and its mean top-mode weight.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from metrics import WomdAccumulator
from metrics.displacement import min_ade, min_fde
from metrics.womd_config import AVERAGED_OBJECT_TYPES, OBJECT_TYPE_NAMES
from models.ensemble import mix
from models.wayformer import INPUT_KEYS
from orchestration.config import Config, load
from orchestration.reporting.report import type_means
from orchestration.runtime.checkpoints import load_models
from orchestration.runtime.outputs import data_dir, record_path
from orchestration.stages.evaluate import womd_config, womd_update
from orchestration.stages.jobs import train_key
from orchestration.stages.prepare import prepare, scored
from orchestration.stages.study import reduce_modes
from scenes.shards import iter_batches, read_json

SHARPEN = (1.0, 0.5, 0.25)  # t: 1 leaves the weights as read
COLUMNS = [*INPUT_KEYS, "fut_xy", "fut_valid", "fut_heading"]
COLUMNS += ["agents_fut_xy", "agents_fut_heading", "agents_fut_valid"]


def teacher_paths(cfg: Config, manifest: dict) -> list[str]:
    """The checkpoints of the run's K teachers, in seed order, from its model records."""
    paths = []
    for seed, model in zip(cfg.teacher_seeds(), cfg.teacher_models(), strict=True):
        key = train_key(cfg, "teacher", manifest["fingerprint"], model, seed)
        record = record_path(cfg.output, key)
        trained = read_json(record)
        if trained is None:
            print(
                f"{record}: no trained teacher of seed {seed}; run the job first", file=sys.stderr
            )
            raise SystemExit(2)
        paths.append(trained["checkpoint"])
    return paths


def finished_run(overrides: list[str]) -> tuple[Config, dict, list[torch.nn.Module]]:
    """The config, data manifest and K teachers of the finished run these overrides name (one
    torch thread: the benchmarks read the teachers on one core)."""
    torch.set_num_threads(1)
    cfg = load(overrides)
    manifest = prepare(cfg, data_dir(cfg))
    return cfg, manifest, load_models(teacher_paths(cfg, manifest))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    cfg, manifest, teachers = finished_run(args.overrides)
    half = cfg.K // 2
    sets = {
        f"teachers 0-{half - 1}": range(half),
        f"teachers {half}-{cfg.K - 1}": range(half, cfg.K),
        f"all {cfg.K}": range(cfg.K),
    }
    how, n = cfg.scored_reduction(), cfg.eval.num_modes
    womd = {(s, t): WomdAccumulator(womd_config(cfg.data.dt)) for s in sets for t in SHARPEN}
    ade, fde, top = {s: [] for s in sets}, {s: [] for s in sets}, {s: [] for s in sets}
    kinds = []
    read_cfg, read_manifest = scored(cfg, manifest)  # eval.val_seed's rows where it is set
    paths = [s["path"] for s in read_manifest["splits"][cfg.eval.split]["shards"]]
    with torch.no_grad():
        for batch in iter_batches(paths, cfg.eval.batch_size, COLUMNS):
            inputs = {k: batch[k] for k in INPUT_KEYS}
            outputs = [m(inputs) for m in teachers]
            kinds.append(batch["agent_type"])
            for name, members in sets.items():
                full = mix([teachers[i] for i in members], [outputs[i] for i in members], 1.0)
                reduced = reduce_modes(full, n, how)
                ade[name].append(min_ade(reduced.mean, batch["fut_xy"], batch["fut_valid"]))
                fde[name].append(min_fde(reduced.mean, batch["fut_xy"], batch["fut_valid"]))
                top[name].append(reduced.probs().max(-1).values)
                for t in SHARPEN:
                    womd_update(womd[(name, t)], reduced.with_temperature(t), batch, cfg.data.dt)
    rows = sum(len(k) for k in kinds)
    print(f"\n{read_cfg.scored_split()} ({rows} rows, data.seed {read_cfg.data.seed}), {n} modes")
    print("soft-mAP with the weights sharpened, pi^(1/t)\n")
    head = ["ensemble", "minADE", "minFDE", "MR", "mean top-mode weight"]
    head += [f"soft-mAP, t={t:g}" for t in SHARPEN]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    report = {key: acc.compute() for key, acc in womd.items()}  # mAP pools the split: once each
    for name in sets:
        cells = [f"{float(torch.cat(errors[name]).nanmean()):.3f}" for errors in (ade, fde)]
        cells.append(f"{report[(name, 1.0)]['MissRate/avg']:.4f}")  # t moves no mode
        cells.append(f"{float(torch.cat(top[name]).mean()):.3f}")
        cells += [f"{report[(name, t)]['soft-mAP/avg']:.4f}" for t in SHARPEN]
        print(f"| {name} | " + " | ".join(cells) + " |")

    kind = torch.cat(kinds)
    print(
        "\nPer type: objects; mean top-mode weight; of the (object, horizon) pairs some mode "
        "matches, those where the most probable one does; soft-mAP at each t (mean over "
        "horizons)\n"
    )
    head = ["ensemble", "type", "objects", "top-mode weight", "top mode matches"]
    head += [f"t={t:g}" for t in SHARPEN]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for name in sets:
        weight = torch.cat(top[name])
        reports = [type_means(report[(name, t)]) for t in SHARPEN]
        first = top_mode_matches(womd[(name, 1.0)].state())
        for code in AVERAGED_OBJECT_TYPES:
            label, rows = OBJECT_TYPE_NAMES[code], kind == code
            cells = [str(int(rows.sum())), f"{float(weight[rows].mean()):.3f}"]
            cells.append(f"{first[code]:.3f}")
            cells += [f"{r[f'soft-mAP/{label}']:.4f}" for r in reports]
            print(f"| {name} | {label.lower()} | " + " | ".join(cells) + " |")


def top_mode_matches(state: dict[str, np.ndarray]) -> dict[int, float]:
    """Per object type, the share of (object, horizon) pairs with a matching mode whose most
    probable mode matches: what soft-mAP's ranking within an object rewards, and what
    sharpening the weights leaves as it is."""
    top = state["confidence"].argmax(axis=1)  # [N]
    match = state["match"]  # [N, H, K]
    top_hit = np.take_along_axis(match, top[:, None, None].repeat(match.shape[1], 1), 2)[..., 0]
    matched = match.any(axis=2)
    out = {}
    for code in np.unique(state["object_type"]):
        rows = (state["object_type"] == code)[:, None] & matched
        out[int(code)] = float(top_hit[rows].mean()) if rows.any() else float("nan")
    return out


if __name__ == "__main__":
    main()
