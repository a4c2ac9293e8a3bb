"""The study's plan: which students, which ensemble readings, and how results are summarised."""

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from orchestration.config import load
from orchestration.reporting.qualitative import pick
from orchestration.reporting.report import doubling_gains, log_axis, summarise, tables
from orchestration.stages.study import group_of, readings, students, subsets


@pytest.mark.parametrize(
    ("n", "size", "count"), [(8, 1, 4), (8, 2, 4), (8, 4, 4), (8, 8, 4), (5, 2, 6)]
)
def test_subsets_are_distinct_disjoint_first(n, size, count):
    out = subsets(n, size, count, seed=0)
    assert len(out) == min(count, math.comb(n, size))
    assert len(set(out)) == len(out)
    assert all(len(s) == size and len(set(s)) == size and max(s) < n for s in out)
    disjoint = out[: n // size]
    used = [i for s in disjoint for i in s]
    assert len(used) == len(set(used))  # the first n // size subsets share no teacher
    assert subsets(n, size, count, seed=0) == out  # deterministic


def test_default_plan_is_three_seeds_of_one_student_and_the_powers_of_two():
    cfg = load([])
    plans = students(cfg)
    assert [(p.name, p.size, p.seed, p.sweep) for p in plans] == [
        (f"student-K={cfg.K}#{r}", cfg.K, r, "") for r in range(3)
    ]
    # every subset of one teacher, the one of two
    assert [r.name for r in readings(cfg)] == ["ensemble-K=1#0", "ensemble-K=1#1", "ensemble-K=2#0"]
    eight = [(r.name, r.members) for r in readings(load(["K=8"])) if "K=4" in r.name]
    assert len(eight) == 8 and eight[:2] == [
        ("ensemble-K=4#0", (0, 1, 2, 3)),  # the disjoint halves first: K=8's paired gain
        ("ensemble-K=4#1", (4, 5, 6, 7)),
    ]
    five = {r.name.split("#")[0] for r in readings(load(["K=5"]))}
    assert five == {f"ensemble-K={k}" for k in (1, 2, 4, 5)}  # powers of two, then K
    tiny = load(["preset=tiny"])  # smoke runs stay one model of each
    assert len(students(tiny)) == 1 and len(readings(tiny)) == 2


def test_study_plan_covers_every_sweep():
    cfg = load(
        [
            "K=8",
            "scaling.seeds=2",
            "scaling.subsets=3",
            "distill.from_sizes=[1,8]",
            "scaling.taus=[1,2,16]",
            "scaling.w_vars=[0,0.5]",
            "scaling.mappings=[6/6,6/6/1:1,16/6,16/16/1:1]",
            "scaling.thresholds=[1,3]",
            "scaling.iterations=[0]",
            "scaling.refines=[em,none]",
            "scaling.variances=[total]",
            "scaling.selects=[cover]",
        ]
    )
    plans = {p.name: p for p in students(cfg)}
    assert {n for n in plans if n.startswith("student-K=")} == {
        "student-K=1#0", "student-K=1#1", "student-K=8#0", "student-K=8#1"
    }  # fmt: skip
    assert plans["student-K=1#1"].seed == cfg.seed + 1 and plans["student-K=1#1"].size == 1
    # tau=2 (ensemble.tau) is the main student; 6/6 learned is the main student too
    assert {n for n in plans if "tau" in n} == {"student-tau=1#0", "student-tau=16#0"}
    assert plans["student-tau=16#0"].ensemble.tau == 16 and plans["student-tau=16#0"].size == 8
    assert plans["student-wvar=0#0"].distill.form == "sampled"
    assert plans["student-wvar=0.5#0"].distill.w_var == 0.5
    assert {n for n in plans if n.startswith("student-MT=")} == {
        "student-MT=6-NS=6-1:1#0", "student-MT=16-NS=6#0", "student-MT=16-NS=16-1:1#0"
    }  # fmt: skip
    big = plans["student-MT=16-NS=16-1:1#0"]
    assert (big.ensemble.num_modes, big.model.num_modes, big.distill.form) == (16, 16, "one_to_one")
    reads = {r.name: r for r in readings(cfg)}
    assert [n for n in reads if n.startswith("ensemble-K=8")] == ["ensemble-K=8#0"]
    assert len([n for n in reads if n.startswith("ensemble-K=2#")]) == 3
    assert reads["ensemble-tau=16#0"].tau == 16 and reads["ensemble-tau=1#0"].tau == 1
    how = {name: r.reduction for name, r in reads.items()}
    assert how["ensemble-thr=3#0"].threshold == 3 and how["ensemble-iters=0#0"].iterations == 0
    assert how["ensemble-all#0"].method == "all" and how["ensemble-top#0"].method == "top"
    assert (
        how["ensemble-refine=em#0"].refine == "em"
        and how["ensemble-refine=none#0"].refine == "none"
    )
    assert how["ensemble-var=total#0"].variance == "total"
    # the default reading's picks are facility's: the ablation reads the targets' cover
    assert how["ensemble-select=cover#0"] == replace(cfg.scored_reduction(), select="cover")
    assert how["ensemble-K=8#0"] == cfg.scored_reduction()  # k-means by default
    assert cfg.scored_reduction().select == cfg.eval.select != cfg.ensemble.select
    # eval.iterations reads without the targets' k-means; -1 (the default) keeps it
    assert cfg.scored_reduction().iterations == cfg.ensemble.iterations == 2
    base, alone = load(["K=8"]), load(["K=8", "eval.iterations=0"])
    assert alone.scored_reduction() == replace(base.scored_reduction(), iterations=0)
    assert alone.ensemble == base.ensemble  # the targets are aggregated as before
    reads = {r.name: r.reduction for r in readings(alone)}
    assert reads["ensemble-K=8#0"].iterations == 0
    assert all(len(r.members) == 8 for n, r in reads.items() if not n.startswith("ensemble-K="))


def test_summary_is_mean_and_sd_over_replicas():
    results = {
        "teacher#0": {"minADE": 1.0},
        "teacher#1": {"minADE": 3.0, "NLL": 5.0},
        "ensemble-K=2#0": {"minADE": 0.5},
        "student-K=2#0": {"minADE": float("nan")},
        "student-tau=4#0": {"minADE": 2.0},
    }
    summary = summarise(results)
    assert summary["teacher"]["minADE"] == (2.0, 1.0, 2)
    assert summary["teacher"]["NLL"] == (5.0, 0.0, 1)
    assert "minADE" not in summary["student-K=2"]  # NaN replicas are left out
    assert list(summary) == ["teacher", "ensemble-K=2", "student-K=2", "student-tau=4"]
    md = tables(results)
    assert "| teacher | 2 | 2.000 ± 1.000 |" in md
    assert "**Temperature" in md and "**Mapping" not in md
    assert group_of("student-MT=16-NS=6-1:1#3") == "student-MT=16-NS=6-1:1"


def test_doubling_gains_pair_each_ensemble_with_the_halves_of_its_teachers():
    # K=4 over 3 subsets per size: sizes 1 (teachers 0, 1, 2), 2 ((0,1), (2,3), one random), 4.
    # Teacher i scores minADE i and soft-mAP -i; an ensemble scores the mean of its members
    # minus a bonus, so each gain is known by construction.
    cfg = load(["K=4", "scaling.subsets=3"])
    plan = readings(cfg)
    bonus = {1: 0.0, 2: 0.1, 4: 0.25}
    results = {}
    for r in plan:
        mean = sum(r.members) / len(r.members)
        results[r.name] = {"minADE": mean - bonus[len(r.members)], "soft-mAP/avg": -mean}
    gains = doubling_gains(results, plan)
    assert list(gains) == ["K=1 → 2", "K=2 → 4"]
    # 1 -> 2: only (0, 1) has both singles scored (teacher 3 is no K=1 subset); 2 -> 4: the two
    # disjoint pairs split all four teachers, whatever the random third pair is
    assert gains["K=1 → 2"]["minADE"] == pytest.approx((0.1, 0.0, 1))
    assert gains["K=2 → 4"]["minADE"] == pytest.approx((0.15, 0.0, 1))
    # higher-is-better metrics are signed so that a gain is positive: equal means gain nothing
    assert gains["K=2 → 4"]["soft-mAP/avg"] == pytest.approx((0.0, 0.0, 1))
    md = tables(results, plan)
    assert "| step | n | minADE |" in md and "| K=2 → 4 | 1 | +0.150 |" in md
    assert "Gain of each larger" not in tables(results)  # no plan, no pairs


def test_type_table_reads_each_agent_type_over_its_horizons_with_its_count():
    # Teacher i misses vehicles at 3s / 5s i / 10 and i / 10 + 0.2 (mean i / 10 + 0.1), and
    # pedestrians at 0.5 whatever i; an ensemble reads like its members' mean minus 0.05 on
    # vehicles, so vehicles gain 0.05 at every doubling and pedestrians nothing.
    cfg = load(["K=4", "scaling.subsets=3"])
    plan = readings(cfg)
    results = {}
    for r in plan:
        mean = sum(r.members) / len(r.members) / 10 - (0.05 if len(r.members) > 1 else 0.0)
        results[r.name] = {
            "MissRate/3s/VEHICLE": mean,
            "MissRate/5s/VEHICLE": mean + 0.2,
            "MissRate/3s/PEDESTRIAN": 0.5,
            "objects/VEHICLE": 1511.0,
            "objects/PEDESTRIAN": 40.0,
        }
    md = tables(results, plan)
    assert "(objects: 1,511 vehicle, 40 pedestrian)" in md
    assert "| MR vehicle | MR pedestrian |" in md and "MR cyclist" not in md
    # teachers 0, 1, 2 are the K=1 subsets: vehicles 0.1, 0.2, 0.3 -> 0.200 ± 0.082 (sd over 3)
    assert "| ensemble-K=1 | 3 | 0.200 ± 0.082 | 0.500 ± 0.000 |" in md
    per_type = md[md.index("per type") :]
    assert "| K=1 → 2 | 1 | +0.050 | +0.000 |" in per_type
    assert "| K=2 → 4 | 1 | +0.000 | +0.000 |" in per_type  # the -0.05 is the same at 2 and 4


@pytest.mark.parametrize("lo,hi", [(0.37, 1.0), (0.115, 8.0), (0.05, 30.0)])
def test_rel_flops_axis_labels_are_plain_and_apart(lo, hi):
    # one panel of scaling.png: the default log axis labelled every minor tick as 4x10^-1, 2x10^0
    # and the labels ran into each other over this span
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(3.2, 3.2))
    ax.plot([lo, hi], [0, 1])
    log_axis(ax)
    fig.canvas.draw()
    left, right = ax.get_xlim()
    shown = [
        t
        for t in ax.xaxis.get_major_ticks() + ax.xaxis.get_minor_ticks()
        if left <= t.get_loc() <= right and t.label1.get_visible() and t.label1.get_text()
    ]
    texts = [t.label1.get_text() for t in shown]
    plt.close(fig)
    assert len(texts) >= 2 and all(float(x) > 0 for x in texts), texts
    boxes = sorted((t.label1.get_window_extent() for t in shown), key=lambda b: b.x0)
    assert all(a.x1 < b.x0 for a, b in itertools.pairwise(boxes)), texts


def test_qualitative_pick_spreads_over_scenarios():
    valid = np.ones((10, 3), dtype=np.uint8)
    valid[1, 2] = 0  # an incomplete future is never drawn
    batch = {"fut_valid": valid, "scenario_id": np.array(list("aabbccddee"), dtype=object)}
    assert pick(batch, 3) == [0, 4, 8]
    assert pick(batch, 10) == [0, 2, 4, 6, 8]


def test_heterogeneous_subsets_are_grouped_by_composition():
    cfg = load(["K=3", "teachers=[cpu_teacher*2,student:16]", "scaling.subsets=3"])
    plan = readings(cfg)
    groups = {group_of(r.name): [] for r in plan}
    for r in plan:
        groups[group_of(r.name)].append(r.members)
    labels = cfg.teacher_labels()
    for group, members in groups.items():
        if group.startswith("ensemble-K="):
            # every replica of a group holds the same presets, the ones its name counts
            (mix,) = {tuple(sorted(labels[i] for i in m)) for m in members}
            for label in set(mix):
                assert f"{mix.count(label)}x{label}" in group
    assert {"ensemble-K=1-1xcpu_teacher", "ensemble-K=1-1xstudent:16"} <= set(groups)
    assert groups["ensemble-K=3-2xcpu_teacher+1xstudent:16"] == [(0, 1, 2)]
    # replicas count from 0 in each group
    assert {r.name for r in plan if r.name.startswith("ensemble-K=1-1xcpu")} == {
        "ensemble-K=1-1xcpu_teacher#0",
        "ensemble-K=1-1xcpu_teacher#1",
    }
    # the same teachers as copies of one preset keep the plain names
    same = load(["K=3", "teachers=[cpu_teacher*3]", "scaling.subsets=3"])
    assert {group_of(r.name) for r in readings(same)} >= {"ensemble-K=1", "ensemble-K=3"}
