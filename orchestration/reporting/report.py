"""Results as a person reads them: a table (stdout, markdown, csv) and the paper's plots.

Columns follow the paper's table: 6-mode minADE / minFDE (every future step), best-of-N where
`eval.best_of=N`, the WOMD miss rate, overlap, mAP and soft-mAP (where the data is 10 Hz),
brier-minFDE and the AV2 2 m miss rate, the NLL of the ground truth under the scored mixture and
under the model's full mixture, and rel-FLOPs against one teacher. Rows are groups of replicas
(`study.group_of`): mean ± sd over seeds or teacher subsets. The physics baselines
(`stages/physics.py`) head every table and are drawn as lines on every plot: the floor each
learned number is read against.
"""

from __future__ import annotations

import csv
import itertools
import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display on servers or in CI
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

from metrics.womd_config import AVERAGED_OBJECT_TYPES, OBJECT_TYPE_NAMES
from orchestration.stages.study import CLASSES, PER_CLASS, PHYSICS, Reading, Results, group_of

# (column title, result key, lower is better)
COLUMNS = (
    ("minADE", "minADE", True),
    ("minFDE", "minFDE", True),
    ("MR", "MissRate/avg", True),
    ("overlap", "OverlapRate/avg", True),
    ("mAP", "mAP/avg", False),
    ("soft-mAP", "soft-mAP/avg", False),
    ("brier-minFDE", "brier-minFDE", True),
    ("MR-2m", "MR-2m", True),
    ("NLL", "NLL", True),
    ("NLL all modes", "NLL-all-modes", True),
    ("rel-FLOPs", "rel-FLOPs", True),
)
ORANGE, GREEN, GREY = "#F26035", "#009B55", "#777777"
Summary = dict[str, dict[str, tuple[float, float, int]]]

# The per-class columns (the rarer trajectories that data.oversample targets), in a table of
# their own over the Scaling groups.
CLASS_COLUMNS = tuple(
    (f"{metric} {label.replace('_', ' ')}", f"{metric}-{label}", True)
    for label in CLASSES
    for metric in PER_CLASS
)

# WOMD's MR and soft-mAP weigh the three agent types equally, whatever their counts: on the
# default world's val split 28 pedestrians and 46 cyclists against 1,525 vehicles, so one
# pedestrian missed at every horizon moves MR by 0.012. Their table per type (each the mean
# over the horizons) shows which type moves an average.
TYPES = tuple(OBJECT_TYPE_NAMES[t] for t in AVERAGED_OBJECT_TYPES)
TYPE_COLUMNS = tuple(
    (f"{title} {name.lower()}", f"{key}/{name}", lower)
    for title, key, lower in (("MR", "MissRate", True), ("soft-mAP", "soft-mAP", False))
    for name in TYPES
)

# The tables of a study: (title, which groups). The first is the paper's table.
SECTIONS = (
    (
        "Scaling",
        lambda g: g in ("teacher", "baseline") or g.startswith(("ensemble-K=", "student-K=")),
    ),
    (
        "Temperature (students distilled from all K at tau; ensembles read at tau)",
        lambda g: g.startswith(("student-tau=", "ensemble-tau=")),
    ),
    (
        "DistillNLL: sampled with w_var vs the main student's form",
        lambda g: g.startswith("student-wvar="),
    ),
    (
        "Mapping: M_T targets, N_S student modes, learned or 1:1",
        lambda g: g.startswith("student-MT="),
    ),
    (
        "Aggregation of the K ensemble: threshold, iterations, refinement, variance, picks, "
        "top-M and all K*N modes",
        lambda g: g.startswith(
            (
                "ensemble-thr=",
                "ensemble-iters=",
                "ensemble-refine=",
                "ensemble-var=",
                "ensemble-select=",
                "ensemble-top",
                "ensemble-all",
            )
        ),
    ),
)


def is_physics(group: str) -> bool:
    """A physics baseline's group (`cv-fan-20` too)."""
    return group.startswith(PHYSICS)


def _rank(group: str) -> tuple[int, int, str, float, str]:
    """Physics, teacher, ensembles by K, baseline, students by K; then each ablation by its
    value."""
    if is_physics(group):
        return -1, 0, "", 0.0, group
    kind, _, rest = group.partition("-")
    order = {"teacher": 0, "ensemble": 1, "baseline": 2, "student": 3}[kind]
    sweep, _, value = rest.partition("=")
    try:
        number = float(value.split("-")[0])
    except ValueError:
        number = 0.0
    return int(sweep not in ("", "K")), order, sweep, number, group


def summarise(results: Results) -> Summary:
    """Group -> metric -> (mean, sd, replicas) over the group's replicas (`name#replica`)."""
    groups: dict[str, list[str]] = {}
    for name in results:
        groups.setdefault(group_of(name), []).append(name)
    out: Summary = {}
    for group in sorted(groups, key=_rank):
        keys = sorted({k for n in groups[group] for k in results[n]})
        out[group] = {}
        for key in keys:
            v = np.array([results[n].get(key, math.nan) for n in groups[group]], dtype=float)
            v = v[np.isfinite(v)]
            if len(v):
                out[group][key] = (float(v.mean()), float(v.std()), len(v))
    return out


def _present(summary: Summary) -> list[tuple[str, str, bool]]:
    """The columns with a value somewhere; best-of-N (`eval.best_of`) after minADE / minFDE."""
    keys = {k for r in summary.values() for k in r}
    best = [(k, k, True) for k in sorted(keys) if k.startswith(("minADE-best", "minFDE-best"))]
    cols = [c for c in COLUMNS if c[1] in keys]
    return cols[:2] + best + cols[2:]


def _cell(value: tuple[float, float, int] | None, sign: str = "") -> str:
    if value is None:
        return ""
    mean, sd, n = value
    return f"{mean:{sign}.3f} ± {sd:.3f}" if n > 1 else f"{mean:{sign}.3f}"


def markdown(
    summary: Summary,
    title: str = "",
    columns: tuple[tuple[str, str, bool], ...] = (),
    first: str = "model",
    signed: bool = False,
) -> str:
    """One table: a row per group, `mean ± sd` over its replicas (seeds or teacher subsets);
    `columns` (title, key, lower is better) where given, else the paper's that have values;
    `signed`: means with their sign (gains)."""
    keys = {k for r in summary.values() for k in r}
    cols = [c for c in columns if c[1] in keys] if columns else _present(summary)
    head, sign = [first, "n", *(c[0] for c in cols)], "+" if signed else ""
    lines = [f"**{title}**", ""] if title else []
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for group, metrics in summary.items():
        n = max((v[2] for v in metrics.values()), default=0)
        lines.append(
            "| "
            + " | ".join([group, str(n), *(_cell(metrics.get(k), sign) for _, k, _ in cols)])
            + " |"
        )
    return "\n".join(lines)


def _halves(whole: Reading, smaller: list[Reading]) -> list[Reading]:
    """Readings of `smaller` (one size, in plan order: disjoint first) that partition `whole`'s
    teachers; [] when the evaluated subsets do not cover it."""
    picked: list[Reading] = []
    used: set[int] = set()
    for r in smaller:
        if set(r.members) <= set(whole.members) and not used & set(r.members):
            picked.append(r)
            used |= set(r.members)
    return picked if used == set(whole.members) else []


def type_means(metrics: dict[str, float]) -> dict[str, float]:
    """`TYPE_COLUMNS`' keys of one report: each type's mean over the horizons it has
    (`MissRate/3s/VEHICLE`, `/5s/`, `/8s/` -> `MissRate/VEHICLE`)."""
    out = {}
    for _, key, _ in TYPE_COLUMNS:
        metric, _, object_type = key.partition("/")
        cells = [v for k, v in metrics.items() if _cell_of(k) == (metric, object_type)]
        if cells:
            out[key] = float(np.mean(cells))
    return out


def with_type_means(results: Results) -> Results:
    """`results` with each report's `type_means` added."""
    return {name: {**metrics, **type_means(metrics)} for name, metrics in results.items()}


def _cell_of(key: str) -> tuple[str, str] | None:
    """(metric, type) of a `metric/horizon/type` key, else None."""
    parts = key.split("/")
    return (parts[0], parts[2]) if len(parts) == 3 else None


def doubling_gains(
    results: Results, plan: Sequence[Reading], columns: Sequence[tuple[str, str, bool]] = COLUMNS
) -> Summary:
    """What each step up in ensemble size gains on the same teachers: every ensemble of the
    larger size against the mean of the smaller ensembles that partition its teachers (K=8
    against its two K=4 halves), signed so that positive is better; mean, sd and count over
    those pairs.

    Returns:
        `K=k → j` -> metric -> (mean gain, sd, pairs), for consecutive sizes k < j of the
        `ensemble-K=` readings (homogeneous teachers) with at least one pair.
    """
    by_size: dict[int, list[Reading]] = {}
    for r in plan:
        if r.name.startswith("ensemble-K=") and "-" not in group_of(r.name)[len("ensemble-") :]:
            by_size.setdefault(len(r.members), []).append(r)
    sizes = sorted(by_size)
    out: Summary = {}
    for k, j in itertools.pairwise(sizes):
        gains: dict[str, list[float]] = {}
        for whole in by_size[j]:
            parts = _halves(whole, by_size[k])
            if not parts or whole.name not in results:
                continue
            for _, key, lower in columns:
                values = [results.get(p.name, {}).get(key, math.nan) for p in parts]
                gain = float(np.mean(values)) - results[whole.name].get(key, math.nan)
                if key != "rel-FLOPs" and math.isfinite(gain):
                    gains.setdefault(key, []).append(gain if lower else -gain)
        if gains:
            out[f"K={k} → {j}"] = {
                key: (float(np.mean(v)), float(np.std(v)), len(v)) for key, v in gains.items()
            }
    return out


def tables(results: Results, plan: Sequence[Reading] = ()) -> str:
    """Every section of the study that has results, as markdown tables; after the first, the
    gain of each step up in ensemble size on the same teachers (`doubling_gains` over `plan`,
    the run's readings)."""
    results = with_type_means(results)
    summary = summarise(results)
    parts = []
    for title, belongs in SECTIONS:
        part = {g: m for g, m in summary.items() if belongs(g)}
        if part:
            floor = {g: m for g, m in summary.items() if is_physics(g)}
            parts.append(markdown({**floor, **part}, title))
        gains = doubling_gains(results, plan) if title == "Scaling" else {}
        if gains:
            title = (
                "Gain of each larger ensemble over the smaller ones that split its teachers "
                "(positive: better; n: pairs)"
            )
            cols = tuple(c for c in COLUMNS if c[1] != "rel-FLOPs")
            parts.append(markdown(gains, title, cols, first="step", signed=True))
    scaling = {g: m for g, m in summary.items() if SECTIONS[0][1](g) or is_physics(g)}
    if any(c[1] in m for m in scaling.values() for c in TYPE_COLUMNS):
        parts.append(markdown(scaling, _type_title(summary), TYPE_COLUMNS))
        gains = doubling_gains(results, plan, TYPE_COLUMNS)
        if gains:
            title = "Gain of each larger ensemble per type (positive: better; n: pairs)"
            parts.append(markdown(gains, title, TYPE_COLUMNS, first="step", signed=True))
    if any(c[1] in m for m in scaling.values() for c in CLASS_COLUMNS):
        title = "Per class: minADE and MR-2m on left turns, right turns and U-turns"
        parts.append(markdown(scaling, title, CLASS_COLUMNS))
    return "\n\n".join(parts)


def _type_title(summary: Summary) -> str:
    """The per-type table's title, with each type's objects where the results count them."""
    counts = {}
    for metrics in summary.values():
        for name in TYPES:
            if f"objects/{name}" in metrics:
                counts[name] = int(metrics[f"objects/{name}"][0])
    title = "By agent type: MR and soft-mAP, each type's mean over the horizons"
    if counts:
        title += " (objects: " + ", ".join(f"{n:,} {t.lower()}" for t, n in counts.items()) + ")"
    return title


def write_csv(results: Results, path: Path) -> None:
    """Every replica (each teacher, seed and subset) and every metric, one row each."""
    keys = sorted({k for r in results.values() for k in r})
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", "group", *keys])
        for name in sorted(results, key=lambda n: (_rank(group_of(n)), n)):
            w.writerow([name, group_of(name), *(results[name].get(k, "") for k in keys)])


def _size(group: str, full: int) -> float:
    """K of a group on the metric-vs-K panels (the student sits at the K it distilled from)."""
    if group.startswith(("ensemble-K=", "student-K=")):
        return float(group.split("=")[1].split("-")[0])  # ensemble-K=3-2xa+1xb: 3
    return 1.0 if group in ("teacher", "baseline") else float(full)


def _errorbar(ax, xs, summary, groups, key, **style) -> None:
    pts = [(x, summary[g][key]) for x, g in zip(xs, groups, strict=True) if key in summary[g]]
    if pts:
        ax.errorbar(
            [p[0] for p in pts],
            [p[1][0] for p in pts],
            yerr=[p[1][1] for p in pts],
            capsize=3,
            **style,
        )


def _floor(summary: Summary) -> list[str]:
    """The physics rows drawn as horizontal lines: constant velocity and the fans."""
    return [g for g in summary if is_physics(g) and not g.startswith("anchors")]


def log_axis(ax: Axes) -> None:
    """A log x axis labelled in plain numbers (0.2, 0.5, 1, 2) as densely as its span allows; call
    after plotting. Rel-FLOPs span one or two decades, where matplotlib's default labels the minor
    ticks in scientific notation and the labels run into each other."""
    ax.set_xscale("log")
    lo, hi = ax.get_xlim()
    decades = math.log10(hi / lo) if lo > 0 and hi > lo else 1.0
    subs = (1.0, 2.0, 5.0) if decades <= 1.5 else (1.0, 3.0) if decades <= 2.5 else (1.0,)
    ax.xaxis.set_major_locator(LogLocator(base=10, subs=subs))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(NullFormatter())


def plot(results: Results, path: Path, num_teachers: int) -> None:
    """The paper's figure: each metric vs rel-FLOPs (log x, top) and vs K (bottom); ensembles
    orange, students green, the baseline grey, single teachers as faint orange dots; error bars
    are the sd over teacher subsets or seeds."""
    summary = summarise(results)
    cols = [c for c in _present(summary) if c[1] != "rel-FLOPs"]
    ens = sorted((g for g in summary if g.startswith("ensemble-K=")), key=_rank)
    studs = sorted((g for g in summary if g.startswith("student-K=")), key=_rank)
    fig, axes = plt.subplots(2, len(cols), figsize=(3.2 * len(cols), 6.4), squeeze=False)
    for j, (title, key, lower) in enumerate(cols):
        for row in (0, 1):
            ax = axes[row, j]

            def x(g: str, row: int = row) -> float:
                if row == 0:
                    return summary[g].get("rel-FLOPs", (math.nan,))[0]
                return _size(g, num_teachers)

            _errorbar(
                ax, [x(g) for g in ens], summary, ens, key, fmt="o-", color=ORANGE, label="ensemble"
            )
            _errorbar(
                ax,
                [x(g) for g in studs],
                summary,
                studs,
                key,
                fmt="s--",
                color=GREEN,
                label="student",
            )
            if "baseline" in summary:
                _errorbar(
                    ax,
                    [x("baseline")],
                    summary,
                    ["baseline"],
                    key,
                    fmt="D",
                    color=GREY,
                    label="baseline",
                )
            for g, style in zip(_floor(summary), (":", "--", "-."), strict=False):
                if key in summary[g]:
                    ax.axhline(summary[g][key][0], color=GREY, ls=style, lw=1, label=g)
            singles = [
                results[n][key] for n in results if group_of(n) == "teacher" and key in results[n]
            ]
            ax.plot(
                [1.0] * len(singles), singles, "o", color=ORANGE, alpha=0.3, label="single teacher"
            )
            if row == 0:
                log_axis(ax)
            ax.set_xlabel("rel-FLOPs" if row == 0 else "K (teachers)")
            ax.set_title(f"{title} ({'lower' if lower else 'higher'} is better)", fontsize=9)
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_tau(
    results: Results, path: Path, main_tau: float, eval_tau: float, num_teachers: int
) -> bool:
    """minADE and soft-mAP (brier-minFDE where there is no soft-mAP) vs tau: the students
    distilled at each tau and the ensemble read at each tau. False when there is no sweep."""
    summary = summarise(results)
    studs = {float(g.split("=")[1]): g for g in summary if g.startswith("student-tau=")}
    ens = {float(g.split("=")[1]): g for g in summary if g.startswith("ensemble-tau=")}
    if not studs and not ens:
        return False
    if f"student-K={num_teachers}" in summary:
        studs[main_tau] = f"student-K={num_teachers}"
    if f"ensemble-K={num_teachers}" in summary:
        ens[eval_tau] = f"ensemble-K={num_teachers}"
    second = (
        "soft-mAP/avg" if any("soft-mAP/avg" in m for m in summary.values()) else "brier-minFDE"
    )
    fig, axes = plt.subplots(1, 3, figsize=(10, 3.2))
    for ax, key in zip(axes, ("minADE", second, "NLL"), strict=True):
        for points, colour, label in ((studs, GREEN, "student"), (ens, ORANGE, "ensemble")):
            taus = sorted(points)
            _errorbar(
                ax,
                taus,
                summary,
                [points[t] for t in taus],
                key,
                fmt="o-",
                color=colour,
                label=label,
            )
        ax.set_xscale("log", base=2)
        ax.set_xlabel("tau")
        ax.set_title(key, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True
