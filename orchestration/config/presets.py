"""Presets: the data groups (`data=womd`), the whole-run presets (`preset=tiny`), and the name
of a model's nearest size preset (`models.presets`)."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from models.presets import PRESETS, WayformerConfig
from orchestration.config.sections import DataConfig

# Datasets without lights (av2, eth_ucy) or a map (eth_ucy) keep one all-invalid slot: Parquet
# cannot round-trip zero-size tensor columns (pyarrow rejects them on read).
DATA_PRESETS: dict[str, DataConfig] = {
    # The nearest 16 agents and 64 polylines: as good a teacher as 32 / 96 after the same
    # 800 steps (val minADE 2.13 vs 2.17 m), at 1.45x the examples/s (benchmarks/bench_learning).
    "synthetic": DataConfig(max_agents=16, max_polylines=64),
    "womd": DataConfig(name="womd", max_targets=8, max_lights=16),
    "av2": DataConfig(name="av2", history_steps=50, future_steps=60, max_lights=1, oversample=0.0),
    "eth_ucy": DataConfig(
        name="eth_ucy",
        history_steps=8,
        future_steps=12,
        dt=0.4,
        max_agents=16,
        max_polylines=1,
        points_per_polyline=2,
        max_lights=1,
        max_targets=64,
        oversample=0.0,
    ),
}


# Whole-run presets (`preset=tiny`), applied after the groups above; explicit overrides still win.
RUN_PRESETS: dict[str, dict[str, Any]] = {
    "none": {},
    # The whole DAG in about two minutes on 2 CPUs, for tests and smoke runs: tiny models, 40
    # scenes, one epoch. Its numbers mean nothing.
    "tiny": {
        "data": {"num_scenes": 40, "max_agents": 8, "max_polylines": 32},
        "defaults": [{"override /model": "tiny"}, {"override /student": "tiny"}],
        "train": {
            "epochs": 1,
            "student_epochs": 0,
            "teacher_lr": 0,
            "batch_size": 32,
            "val_examples": 64,
        },
        "ensemble": {"batch_size": 64},
        "eval": {"batch_size": 64},
        "scaling": {"subsets": 1, "seeds": 1},
    },
    # The scaling study on the synthetic world (docs/results/synthetic-study.md): K=8 CPU
    # teachers of 6 modes and 4,760 steps at lr 2e-3 on 3,000 scenes (learning curves: 6,400
    # train examples reach 0.68x the fan after 2,400 steps at 4e-3, 14,400 reach 0.61x; these
    # 21,552 reach 0.55x after 4,800 steps at 2e-3, 0.63x at 4e-3), students and baselines on
    # the teachers' schedule (students from 16-mode teachers lose to the baseline at equal
    # budget), students from 1, 4 and 8 teachers, two seeds of every main student and of the
    # baseline, each ensemble size over 4 teacher subsets, and the appendix's ablations
    # (aggregation: iterations, refinement, variance, the cover's picks; no threshold sweep:
    # the default reading's facility picks do not read it). 6 teacher modes, not cpu_teacher's
    # 16: at this budget 16 GT-trained modes read at 6 are 0.19 m worse in minADE than 6
    # trained as 6.
    "study": {
        "K": 8,
        "data": {"num_scenes": 3000},
        "model": {"num_modes": 6},
        "train": {"epochs": 14, "student_epochs": 0, "lr": 2e-3, "teacher_lr": 0},
        "distill": {"from_sizes": [1, 4, 8]},
        "scaling": {
            "sizes": [1, 2, 4, 8],
            "subsets": 4,
            "seeds": 2,
            "taus": [1, 2, 4, 8, 16],
            "w_vars": [0, 0.5],
            "mappings": ["6/6/1:1", "16/6", "16/16/1:1", "16/16"],
            "iterations": [0, 2, 8],
            "refines": ["em", "none"],
            "variances": ["total"],
            "selects": ["cover"],  # the K=8 ensemble read with the targets' picks
        },
    },
    # ETH/UCY with 20 modes (best-of-20 and the 6-mode metrics), sized to run the five held-out
    # scenes on 2 CPUs in about 1 h 35 min: `python -m orchestration.loo preset=study_eth_ucy`.
    # Teachers of the `student` size (~30k windows per scene), students `tiny`; seed noise is
    # read from the 4 teachers, the ensemble subsets and 2 seeds of each student and baseline.
    "study_eth_ucy": {
        "defaults": [
            {"override /data": "eth_ucy"},
            {"override /model": "student"},
            {"override /student": "tiny"},
        ],
        "K": 4,
        "data": {"root": "${samples:eth_ucy}"},
        "model": {"num_modes": 20},
        "student": {"num_modes": 20},
        # 12 epochs (5,592 steps with eth held out): on the eth and hotel folds' val the
        # teachers' best-of-20 falls from 0.221 / 0.220 after one epoch to 0.196 / 0.199 after
        # 12, still falling; no rotation: turned examples end 0.012 m worse on both
        # (docs/results/eth-ucy.md); every model at `lr`, 4e-3
        "train": {"epochs": 12, "student_epochs": 0, "teacher_lr": 0},
        # 0.25 m: of 0.125, 0.25, 0.5 and 1, the best K=4 ensemble best-of-20 on the five
        # scenes' val, with 2-epoch teachers and with 12-epoch ones (0.125 m reads 0.001 m
        # better at minADE6 with the latter; 1 m has the best brier-minFDE6 and MR:
        # docs/results/eth-ucy.md)
        "ensemble": {"num_modes": 20, "threshold": 0.25},
        # read with the cover, the picks the threshold was chosen for (the default reading's
        # facility picks are not measured on ETH/UCY)
        "eval": {"best_of": 20, "select": "cover"},
        "distill": {"from_sizes": [4]},
        "scaling": {
            "sizes": [1, 2, 4],
            "subsets": 2,
            "seeds": 2,
            "thresholds": [0.125, 0.25, 0.5, 1],
        },
    },
}


def model_preset(model: WayformerConfig) -> str:
    """The preset `model` is (`student`), or the nearest one and what differs
    (`student(num_modes=20)`)."""
    mine = asdict(model)

    def changes(name: str) -> dict[str, Any]:
        return {k: v for k, v in mine.items() if asdict(PRESETS[name])[k] != v}

    name = min(PRESETS, key=lambda n: len(changes(n)))
    diff = ", ".join(f"{k}={v}" for k, v in changes(name).items())
    return f"{name}({diff})" if diff else name
