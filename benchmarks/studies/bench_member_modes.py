"""Whether an ensemble read at 6 modes stops improving with K because of what it reduces.

    python -m benchmarks.studies.bench_member_modes K=8 [the overrides of a finished run]
        # its teachers are read from <output>/models/

On the default world (docs/results/default-scaling.md) K=8 ensembles of 16-mode teachers, read
at 6 modes, gain from 1 to 2 teachers and little after, while the full mixture's NLL falls at
every doubling; ensembles of 6-mode teachers scale more steadily. One difference is what the
reduction sees: K x 16 modes, most of them light, against K x 6. This benchmark reads the same
teachers both ways over the same subsets: the run's reading (mix every mode, reduce to
`eval.num_modes`), and each teacher first reduced to `--member-modes` by the same reduction,
then mixed and reduced again. Mean ± sd over teacher subsets (disjoint first, as the run reads
them), val split.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from benchmarks.studies.bench_sharpen import COLUMNS, finished_run
from metrics import WomdAccumulator
from metrics.displacement import brier_min_fde, min_ade, min_fde
from models.ensemble import mix
from models.wayformer import INPUT_KEYS
from orchestration.stages.evaluate import womd_config, womd_update
from orchestration.stages.study import reduce_modes, subsets
from scenes.shards import iter_batches

METRICS = ("minADE", "minFDE", "MissRate/avg", "soft-mAP/avg", "brier-minFDE")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--member-modes", type=int, default=6, help="each teacher reduced first")
    parser.add_argument("--subsets", type=int, default=4, help="subsets per size (K=1: all K)")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    cfg, manifest, teachers = finished_run(args.overrides)
    how, n = cfg.scored_reduction(), cfg.eval.num_modes
    plan = [(k, s) for k in cfg.eval_sizes() for s in subsets(cfg.K, k, args.subsets, cfg.seed)]
    plan += [(1, (i,)) for i in range(args.subsets, cfg.K)]  # every single teacher
    ways = ("every mode", f"{args.member_modes} per teacher")
    womd = {(w, s): WomdAccumulator(womd_config(cfg.data.dt)) for w in ways for _, s in plan}
    sums = {(w, s): {m: [] for m in METRICS[:2] + METRICS[4:]} for w in ways for _, s in plan}
    paths = [s["path"] for s in manifest["splits"][cfg.eval.split]["shards"]]
    with torch.no_grad():
        for batch in iter_batches(paths, cfg.eval.batch_size, COLUMNS):
            inputs = {k: batch[k] for k in INPUT_KEYS}
            outputs = [m(inputs) for m in teachers]
            reduced = [reduce_modes(o, args.member_modes, how) for o in outputs]
            gt, valid = batch["fut_xy"], batch["fut_valid"]
            for _, members in plan:
                for way, outs in zip(ways, (outputs, reduced), strict=True):
                    parts = [outs[i] for i in members]
                    full = mix([teachers[i] for i in members], parts, cfg.eval.tau)
                    scored = reduce_modes(full, n, how)
                    row = sums[(way, members)]
                    mean, probs = scored.mean, scored.probs()
                    row["minADE"].append(min_ade(mean, gt, valid))
                    row["minFDE"].append(min_fde(mean, gt, valid))
                    row["brier-minFDE"].append(brier_min_fde(mean, probs, gt, valid))
                    womd_update(womd[(way, members)], scored, batch, cfg.data.dt)
    print(f"\n{cfg.eval.split}, {n} modes, mean ± sd over teacher subsets\n")
    head = ["reading", "K", "subsets", *METRICS]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for way in ways:
        for k in cfg.eval_sizes():
            cells = []
            members = [s for size, s in plan if size == k]
            for metric in METRICS:
                if metric in ("MissRate/avg", "soft-mAP/avg"):
                    v = [womd[(way, s)].compute()[metric] for s in members]
                else:
                    v = [float(torch.cat(sums[(way, s)][metric]).nanmean()) for s in members]
                cells.append(f"{np.mean(v):.3f} ± {np.std(v):.3f}")
            print(f"| {way} | {k} | {len(members)} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
