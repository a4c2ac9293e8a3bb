"""Ensembles over K pooled from draws of 8 teachers: the synthetic study's, by default.

Two runs of the `study` preset trained teacher seeds 0-7 and 8-15; each read its ensembles over
disjoint subsets first (`orchestration.stages.study.subsets`: ensemble-K=k#i holds the run's
teachers i*k .. (i+1)*k - 1 while i < 8 // k). This pools the disjoint subsets of both runs,
16 / 8 / 4 / 2 of them for K = 1 / 2 / 4 / 8, and pairs every disjoint ensemble of 2k teachers
with the two ensembles of k that halve it: its gain over their mean is a step of K read on the
same teachers. Rows are mean ± sd (population, as the runs' own tables). The tables are those
of docs/results/synthetic-study.md; other runs' results folders (one per draw, each of 8
teachers, e.g. the default recipe's in docs/results/default-scaling.md) pool the same way.

    python docs/teacher_draws.py    # prints the tables, writes ensemble-vs-k.png beside seeds 8-15
    python docs/teacher_draws.py --title "Default recipe" FOLDER FOLDER   # ... beside the last
"""

from __future__ import annotations

import argparse
import csv
import statistics
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

HERE = Path(__file__).parent / "results"
STUDY = [HERE / "synthetic" / "k8-6mode-seeds0-7", HERE / "synthetic" / "k8-6mode-seeds8-15"]
TEACHERS = 8  # per draw
SIZES = (1, 2, 4, 8)
# the tables' metric -> its column in results.csv; True where lower is better
METRICS = {
    "minADE": ("minADE", True),
    "minFDE": ("minFDE", True),
    "MR": ("MissRate/avg", True),
    "soft-mAP": ("soft-mAP/avg", False),
    "brier-minFDE": ("brier-minFDE", True),
    "NLL": ("NLL", True),
}


def read(path: Path) -> dict[str, dict[str, float]]:
    """model -> metric -> value, for the columns of METRICS (NaN where a row has none)."""
    with path.open() as f:
        return {
            r["model"]: {m: float(r[c] or "nan") for m, (c, _) in METRICS.items()}
            for r in csv.DictReader(f)
        }


def disjoint(rows: dict, k: int) -> list[dict[str, float]]:
    """The draw's ensembles of k teachers over disjoint subsets, in subset order (K=1: the
    teachers themselves, which is what ensemble-K=1 reads)."""
    name = "teacher#{}" if k == 1 else f"ensemble-K={k}#{{}}"
    return [rows[name.format(i)] for i in range(TEACHERS // k)]


def mean_sd(values: list[float]) -> tuple[float, float]:
    """Mean and population sd."""
    return statistics.fmean(values), statistics.pstdev(values)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("folders", nargs="*", type=Path, default=STUDY,
                        help="results folders, one per draw of 8 teachers")  # fmt: skip
    parser.add_argument("--title", default="Synthetic study")
    args = parser.parse_args()
    draws = {folder.name: read(folder / "results.csv") for folder in args.folders}
    print("| ensemble | n | " + " | ".join(METRICS) + " |\n|---|---|" + "---|" * len(METRICS))
    for k in SIZES:
        pooled = [e for rows in draws.values() for e in disjoint(rows, k)]
        cells = [mean_sd([e[m] for e in pooled]) for m in METRICS]
        text = [f"{mu:.3f} ± {sd:.3f}" if m != "NLL" else f"{mu:.1f} ± {sd:.1f}"
                for (mu, sd), m in zip(cells, METRICS, strict=True)]  # fmt: skip
        print(f"| K={k} | {len(pooled)} | " + " | ".join(text) + " |")

    print("\nGain of doubling K on the same teachers (positive: better), mean ± sd over pairs:\n")
    print("| step | pairs | " + " | ".join(METRICS) + " |\n|---|---|" + "---|" * len(METRICS))
    for k in SIZES[:-1]:
        gains = {m: [] for m in METRICS}
        for rows in draws.values():
            halves, wholes = disjoint(rows, k), disjoint(rows, 2 * k)
            for i, whole in enumerate(wholes):
                for m, (_, lower) in METRICS.items():
                    half = statistics.fmean(h[m] for h in halves[2 * i : 2 * i + 2])
                    gains[m].append((half - whole[m]) if lower else (whole[m] - half))
        text = [f"{mu:+.3f} ± {sd:.3f}" for mu, sd in (mean_sd(g) for g in gains.values())]
        print(f"| {k} → {2 * k} | {len(gains['minADE'])} | " + " | ".join(text) + " |")
    plot(draws, args.title, args.folders[-1] / "ensemble-vs-k.png")


def plot(draws: dict, title: str, out: Path) -> None:
    """minADE and soft-mAP against K: every disjoint ensemble a dot, each draw a colour, the
    pooled means in black."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for (label, rows), colour in zip(draws.items(), colours, strict=False):
        for ax, metric in zip(axes, ("minADE", "soft-mAP"), strict=True):
            for j, k in enumerate(SIZES):
                ys = [e[metric] for e in disjoint(rows, k)]
                ax.scatter([k] * len(ys), ys, s=14, color=colour, alpha=0.6,
                           label=label if j == 0 else None)  # fmt: skip
            means = [statistics.fmean(e[metric] for e in disjoint(rows, k)) for k in SIZES]
            ax.plot(SIZES, means, color=colour, lw=1)
    for ax, metric in zip(axes, ("minADE", "soft-mAP"), strict=True):
        pooled = [
            statistics.fmean(e[metric] for rows in draws.values() for e in disjoint(rows, k))
            for k in SIZES
        ]
        ax.plot(SIZES, pooled, color="black", lw=2, label="all draws")
    for ax, metric in zip(axes, ("minADE [m] (lower is better)", "soft-mAP (higher is better)"),
                          strict=True):  # fmt: skip
        ax.set_xscale("log", base=2)
        ax.set_xticks(SIZES, [str(k) for k in SIZES])
        ax.set_xlabel("teachers in the ensemble (K)")
        ax.set_title(metric, fontsize=10)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{title}, val, 6 modes: disjoint ensembles of {len(draws)} draws of 8 teachers",
                 fontsize=10)  # fmt: skip
    fig.tight_layout()
    fig.savefig(out.with_suffix(".tmp.png"), dpi=120)
    out.with_suffix(".tmp.png").rename(out)
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
