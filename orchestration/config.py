"""Hydra structured configs: every key typed, with a default; presets as config groups.

    python -m orchestration.run K=20 data=womd data.root=s3://bucket/womd model=paper_teacher

Groups: `data=synthetic|av2|womd|eth_ucy`, `model=<preset>` (the teacher) and `student=<preset>`
over the registry in `models.presets`. `load(overrides)` composes, types and checks a config, and
raises `ConfigError` (one line naming the key) before any work starts.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field, is_dataclass, replace
from typing import Any

from hydra import compose, initialize
from hydra.core.config_store import ConfigStore
from hydra.errors import HydraException
from omegaconf import MISSING, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from models.presets import PRESETS, WayformerConfig
from scenes.schema import SceneSizes

DATASETS = ("synthetic", "av2", "womd", "eth_ucy")
ENSEMBLE_METHODS = ("aggregate", "endpoint_nms", "top")
REFINES = ("kmeans", "em", "none")  # models.aggregate.REFINE
SELECTS = ("cover", "facility")  # models.aggregate.SELECT
VARIANCES = ("members", "total")  # models.aggregate.VARIANCE
DISTILL_FORMS = ("mean", "sampled", "one_to_one")
ETH_UCY_SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
# Where the public data samples are (never copied into the repository): $MOTION_DISTILL_DATA,
# else ../shared/data beside the repository. Configs name a sample as `${samples:eth_ucy}`.
SAMPLES_ENV = "MOTION_DISTILL_DATA"


def samples_dir() -> str:
    """The data samples' folder (see SAMPLES_ENV)."""
    beside_repo = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data")
    return os.environ.get(SAMPLES_ENV) or os.path.abspath(beside_repo)


OmegaConf.register_new_resolver("samples", lambda name="": os.path.join(samples_dir(), name))


@dataclass
class DataConfig:
    """Which data, and the fixed example sizes (see scenes/schema.py)."""

    name: str = "synthetic"
    root: str = ""  # raw data folder or URI (real datasets); unused by synthetic
    history_steps: int = 11  # H, including the current step
    future_steps: int = 80  # T
    dt: float = 0.1  # seconds per step
    max_agents: int = 32  # A
    max_polylines: int = 96  # P
    points_per_polyline: int = 16  # L
    max_lights: int = 8  # G
    max_targets: int = 8  # target agents per scenario
    shard_size: int = 4096  # examples per Parquet shard
    # synthetic only
    num_scenes: int = 2000  # the default run: K=4 CPU teachers in under 10 minutes on 2 cores
    val_fraction: float = 0.1
    seed: int = 0
    # real datasets only
    on_error: str = "raise"  # raise: stop at the first bad file (exit 2); skip: count and go on
    include_scored: bool = False  # av2: also predict scored tracks (category 2)
    scene: str = "eth"  # eth_ucy: the held-out scene of leave-one-out
    split: str = "train"  # the split a data.root without train/val/test subfolders becomes
    allow_missing_future: bool = False  # keep scenarios without future steps (test split)
    map_spacing: float = 1.0  # av2, womd: metres between resampled map polyline points
    # training, not preparing: the share of turn and U-turn examples read twice per epoch (the
    # paper's 5% for WOMD; orchestration/oversampling.py)
    oversample: float = 0.05

    def sizes(self) -> SceneSizes:
        """The example sizes this config implies."""
        return SceneSizes(
            history=self.history_steps,
            future=self.future_steps,
            max_agents=self.max_agents,
            max_polylines=self.max_polylines,
            points_per_polyline=self.points_per_polyline,
            max_lights=self.max_lights,
        )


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


def prepared_settings(data: DataConfig) -> dict[str, Any]:
    """The data settings that shape the prepared examples: all but the training-time ones."""
    return {k: v for k, v in asdict(data).items() if k != "oversample"}


def data_fingerprint(data: DataConfig) -> str:
    """The key of the prepared examples (a changed `data.oversample` reuses them)."""
    return fingerprint(prepared_settings(data))


@dataclass
class TrainConfig:
    """Training of every model (teachers, student, baseline): AdamW, linear decay to 0."""

    epochs: int = 4  # teachers
    student_epochs: int = 3  # the student and its GT-only baseline (0: `epochs`): a smaller
    # model learns faster, and the teachers' extra epoch is what makes them worth distilling
    batch_size: int = 64
    lr: float = 4e-3  # chosen on val by a learning-curve sweep (README); the paper's 2e-4 is
    # for 1M steps at batch 256
    teacher_lr: float = 0.0  # the teachers' rate (0: `lr`): a longer schedule wants a lower
    # rate (README: at 4,800 steps 2e-3 beat 4e-3 by 0.27 m), the short students keep `lr`
    warmup_steps: int = 100  # linear warm-up, then linear decay to 0
    weight_decay: float = 0.01
    grad_clip: float = 0.25  # 1.0 let one seed in four plateau at 0.82x the fan (README)
    bootstrap: bool = True  # multi-head teachers: each head on its own Poisson(1) resample of
    # every batch; false: every head on every example (heads then differ by initialisation)
    mirror: float = 0.0  # share of training examples mirrored left-right (y -> -y in the
    # agent frame), drawn anew every epoch: for pedestrians; driving has a handedness
    val_examples: int = 512  # val examples scored after each epoch (rank 0)
    num_workers: int = 1  # Ray Train workers per model (data parallel)
    cpus_per_worker: float = 1.0
    use_gpu: bool = False
    torch_threads: int = 1  # intra-op threads per worker
    max_failures: int = 2  # worker deaths a run survives, restoring its last checkpoint
    max_parallel: int = 0  # models training at once; 0: as many as the cluster fits
    inject_failure_epoch: int = -1  # tests of fault tolerance: the last teacher's worker dies
    # once here (with one slot, after the others trained in the same worker group)

    def epochs_of(self, role: str) -> int:
        """Epochs of a `teacher`, or of a `student` or `baseline` (`student_epochs`, if set)."""
        return self.epochs if role == "teacher" else self.student_epochs or self.epochs

    def lr_of(self, role: str) -> float:
        """Learning rate of a `teacher` (`teacher_lr`, if set), or of a `student` or `baseline`."""
        return self.teacher_lr or self.lr if role == "teacher" else self.lr


@dataclass(frozen=True)
class Reduction:
    """How a mixture of many modes becomes one of fewer (`orchestration.ensemble.reduce_modes`):
    the ensemble stage's targets, every scored model above `eval.num_modes` and every ensemble
    reading use one."""

    method: str = "aggregate"  # aggregate (MultiPath++), endpoint_nms, top; all (eval: none)
    threshold: float = 2.0  # aggregation neighbour distance [m] (the cover's)
    iterations: int = 2  # refinement iterations
    refine: str = "kmeans"  # kmeans (the paper's), em (soft EM), none
    variance: str = "members"  # k-means output variance: members' mean, or total (+ spread)
    select: str = "cover"  # the picks: cover (the paper's), facility (greedy facility location)


@dataclass
class EnsembleConfig:
    """Stage 3: tempered, weighted teacher mixture aggregated to M_T modes (Ray Data)."""

    tau: float = 2.0  # pi ∝ pi^(1/tau) per teacher; the paper's 8 (for K=28 teachers of 64
    # modes) gave students of worse minADE than 1, 2 or 4 on val in both synthetic studies and
    # on the default run, where 2 was best over 3 seeds (README)
    weights: list[float] = field(default_factory=list)  # w_k; empty: uniform
    num_modes: int = 6  # M_T
    method: str = "aggregate"  # aggregate (MultiPath++), endpoint_nms, top
    threshold: float = 2.0  # aggregation neighbour distance [m] (the cover's; facility picks
    # and k-means read only the ratios of per-horizon values)
    iterations: int = 2  # refinement iterations (chosen on the synthetic study's val: README)
    refine: str = "kmeans"  # kmeans (the paper's), em (soft EM), none
    variance: str = "members"  # k-means output variance: members' mean, or total (+ spread)
    select: str = "cover"  # the targets' picks: the paper's greedy cover, or facility (the
    # mass's expected distance to its nearest pick, greedily lowered: models/aggregate.py); a
    # student of facility targets was worse on the default run (README), `eval.select` differs
    actors: int = 2  # Ray Data actor pool size
    cpus_per_actor: float = 0.5  # fractional on small machines
    gpus_per_actor: float = 0.0
    batch_size: int = 128

    def reduction(self) -> Reduction:
        """The aggregation settings of this section."""
        return Reduction(
            self.method, self.threshold, self.iterations, self.refine, self.variance, self.select
        )


@dataclass
class DistillConfig:
    """Stage 4: L = L_DistillNLL + w_gt * L_gt (see losses/distill.py)."""

    form: str = "mean"  # mean (w_var = 0 is the paper's approximation), sampled, one_to_one
    w_gt: float = 0.4
    w_var: float = 0.5
    num_samples: int = 16  # S, for the sampled form
    from_sizes: list[int] = field(default_factory=list)  # students from the first k teachers;
    # empty: [K]. 1 is self-distillation from teacher 0.
    temper_student: bool = True  # temper the student's weights by the targets' tau inside
    # L_DistillNLL, and read it untempered (Hinton et al. 2015; losses/distill.py). false: the
    # student matches the tempered weights as they are (every student before stop 30)


@dataclass
class EvalConfig:
    """Stage 5: metrics on val for teachers, ensembles, student and baseline."""

    num_modes: int = 6  # predictions scored per model (aggregated down to this)
    tau: float = 1.0  # temperature of the ensembles being scored (1: as trained)
    select: str = "facility"  # the picks when a model or ensemble with more modes is read at
    # num_modes (the rest of the aggregation is `ensemble.*`): facility, chosen on the synthetic
    # study's val (its K=8 ensemble: lower minADE, minFDE, brier-minFDE and NLL, higher soft-mAP,
    # equal MR) and the default run's (README); cover, the targets' (the paper's)
    best_of: int = 0  # also minADE/minFDE over this many modes (ETH/UCY: 20); 0: off
    split: str = "val"  # the split scored (tune on val; read test once)
    figures: int = 4  # val examples drawn (single teacher vs ensemble vs student)
    actors: int = 1
    cpus_per_actor: float = 1.0
    batch_size: int = 128


@dataclass
class ScalingConfig:
    """The scaling study and the appendix's ablations (all optional; defaults cost nothing).

    Ensembles are read on the eval split; every ablation student distills from all K teachers
    with the main `distill` settings except the one knob its sweep varies.
    """

    sizes: list[int] = field(default_factory=list)  # ensemble sizes; empty: 1, 2, 4, ..., K
    subsets: int = 1  # teacher subsets averaged per size: disjoint first, then random
    seeds: int = 1  # seeds of each student and of the baseline (read gains against seed noise)
    taus: list[float] = field(default_factory=list)  # students distilled (and ensembles read)
    # at each tau
    w_vars: list[float] = field(default_factory=list)  # students with the sampled DistillNLL
    mappings: list[str] = field(default_factory=list)  # "M_T/N_S" (learned) or "M_T/N_S/1:1"
    thresholds: list[float] = field(default_factory=list)  # ensemble-K aggregated with each
    iterations: list[int] = field(default_factory=list)  # ensemble-K refined this many times
    refines: list[str] = field(default_factory=list)  # ensemble-K refined each way
    variances: list[str] = field(default_factory=list)  # ensemble-K with each k-means variance
    selects: list[str] = field(default_factory=list)  # ensemble-K picked each way
    scenes: list[str] = field(default_factory=lambda: list(ETH_UCY_SCENES))  # held out in turn
    # by `python -m orchestration.loo`


@dataclass
class MlflowConfig:
    tracking_uri: str = ""  # empty: $MLFLOW_TRACKING_URI, else sqlite:///<output>/mlflow.db
    experiment: str = "motion-distill"


@dataclass
class RayConfig:
    address: str = ""  # empty: $RAY_ADDRESS (a cluster), else a new local instance
    num_cpus: int = 0  # a new local instance's CPUs; 0: all of this machine's
    verbose: bool = False  # Ray's and its workers' logs on the console (else in Ray's log folder)


@dataclass
class Config:
    """The whole job. `K` is top-level, as in `python -m orchestration.run K=20`."""

    defaults: list[Any] = field(
        default_factory=lambda: [
            "_self_",
            {"data": "synthetic"},
            {"model": "cpu_teacher"},
            {"student": "student"},
            {"preset": "none"},
        ]
    )
    K: int = 2  # number of teachers (2 keeps the default run within 10 minutes on 2 CPUs)
    seed: int = 0  # base seed; teacher i uses seeds[i], or seed + i when seeds is empty
    seeds: list[int] = field(default_factory=list)  # explicit teacher seeds (K <= len)
    # a heterogeneous ensemble: `preset[:modes][xheads][*count]` per entry, counts summing to K
    # (e.g. K=3 teachers=[cpu_teacher*2,student:16]); empty: K copies of `model`
    teachers: list[str] = field(default_factory=list)
    output: str = "runs"  # everything the job writes goes under here (local path or URI)
    data: DataConfig = MISSING
    model: WayformerConfig = MISSING  # the teacher
    student: WayformerConfig = MISSING
    train: TrainConfig = field(default_factory=TrainConfig)
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    scaling: ScalingConfig = field(default_factory=ScalingConfig)
    mlflow: MlflowConfig = field(default_factory=MlflowConfig)
    ray: RayConfig = field(default_factory=RayConfig)

    def scored_reduction(self) -> Reduction:
        """How stage 5 reads a mixture of more than `eval.num_modes` modes: the ensemble's
        aggregation with `eval.select`'s picks."""
        return replace(self.ensemble.reduction(), select=self.eval.select)

    def teacher_seeds(self) -> list[int]:
        """The K teachers' seeds."""
        return list(self.seeds[: self.K]) if self.seeds else [self.seed + i for i in range(self.K)]

    def teacher_models(self) -> list[WayformerConfig]:
        """The K teachers' architectures: `teachers` expanded, or `model` K times."""
        if not self.teachers:
            return [self.model] * self.K
        return [model for text in self.teachers for _, model in parse_teacher(text)]

    def teacher_labels(self) -> list[str]:
        """Each teacher's entry of `teachers` without its count (`student:16`); all "" when
        the teachers are K copies of `model`."""
        if not self.teachers:
            return [""] * self.K
        return [label for text in self.teachers for label, _ in parse_teacher(text)]

    def eval_sizes(self) -> list[int]:
        """Ensemble sizes to score: `scaling.sizes`, or 1, 2, 4, ... up to and including K."""
        if self.scaling.sizes:
            return sorted(set(self.scaling.sizes))
        sizes = [2**i for i in range(self.K.bit_length()) if 2**i < self.K]
        return [*sizes, self.K]

    def from_sizes(self) -> list[int]:
        """Ensemble sizes the main students distill from: `distill.from_sizes`, or [K]."""
        return sorted(set(self.distill.from_sizes)) if self.distill.from_sizes else [self.K]


def parse_mapping(text: str) -> tuple[int, int, bool]:
    """`"M_T/N_S"` or `"M_T/N_S/1:1"` -> (M_T, N_S, one_to_one).

    Raises:
        ConfigError: naming `scaling.mappings`.
    """
    parts = text.split("/")
    ok = len(parts) in (2, 3) and all(p.isdigit() and int(p) >= 1 for p in parts[:2])
    _check(
        ok and parts[2:] in ([], ["1:1"]),
        "scaling.mappings",
        f"entries are 'M_T/N_S' or 'M_T/N_S/1:1', got {text!r}",
    )
    return int(parts[0]), int(parts[1]), len(parts) == 3


def parse_teacher(text: str) -> list[tuple[str, WayformerConfig]]:
    """`"preset[:modes][xheads][*count]"` (`student`, `student:16`, `cpu_teacher:x4*2`,
    `tiny:8x2`) -> `count` (label, architecture) pairs: the label is the entry without its
    count; the architecture is the preset with `modes` modes per head and `heads` predictor
    heads (`WayformerConfig.ensemble_heads`).

    Raises:
        ConfigError: naming `teachers`.
    """
    label, _, count = text.partition("*")
    _check(
        not count or (count.isdigit() and int(count) >= 1),
        "teachers",
        f"the count after '*' must be an integer >= 1, got {text!r}",
    )
    name, _, sizes = label.partition(":")
    _check(
        name in PRESETS,
        "teachers",
        f"unknown preset {name!r} in {text!r}; presets: {', '.join(PRESETS)}",
    )
    modes, x, heads = sizes.partition("x")
    for what, value, given in (("modes after ':'", modes, False), ("heads after 'x'", heads, x)):
        _check(
            (not value and not given) or (value.isdigit() and int(value) >= 1),
            "teachers",
            f"the {what} must be an integer >= 1, got {text!r}",
        )
    model = PRESETS[name]
    model = replace(model, num_modes=int(modes)) if modes else model
    model = replace(model, ensemble_heads=int(heads)) if heads else model
    return [(label, model)] * (int(count) if count else 1)


@dataclass
class PrepareConfig(Config):
    """`python -m orchestration.prepare`: `output` is the shard folder itself."""

    output: str = "runs/data/${data.name}"


@dataclass
class ExportSettings:
    """`python -m orchestration.export`: which models of the run, checked and timed how."""

    models: list[str] = field(default_factory=list)  # names as in results.csv (teacher#0,
    # baseline#0, ...); empty: the main student
    tolerance: float = 1e-4  # largest gap of an export's outputs to the eager model's, relative
    batch_sizes: list[int] = field(default_factory=lambda: [1, 32])  # latency batch sizes
    warmup: int = 10  # untimed calls before each latency measurement
    repeats: int = 50  # timed calls; the table shows their median


@dataclass
class ExportConfig(Config):
    """`python -m orchestration.export`: the run's config (to find its models) plus `export`."""

    export: ExportSettings = field(default_factory=ExportSettings)


# Whole-run presets (`preset=tiny`), applied after the groups above; explicit overrides still win.
RUN_PRESETS: dict[str, dict[str, Any]] = {
    "none": {},
    # The whole DAG in about two minutes on 2 CPUs, for tests and smoke runs: tiny models, 40
    # scenes, one epoch. Its numbers mean nothing.
    "tiny": {
        "data": {"num_scenes": 40, "max_agents": 8, "max_polylines": 32},
        "defaults": [{"override /model": "tiny"}, {"override /student": "tiny"}],
        "train": {"epochs": 1, "student_epochs": 0, "batch_size": 32, "val_examples": 64},
        "ensemble": {"batch_size": 64},
        "eval": {"batch_size": 64},
    },
    # The scaling study of the README on the synthetic world: K=8 CPU teachers of 6 modes and
    # 4,760 steps at lr 2e-3 on 3,000 scenes (learning curves: 6,400 train examples at 0.68x the
    # fan after 2,400 steps at 4e-3, 14,400 at 0.61x; these 21,552 at 0.55x after 4,800 steps at
    # 2e-3, 0.63x at 4e-3: README), students and baselines on the teachers' schedule (at a
    # seventh of it, stop 32, "what the student keeps" was read across budgets; at stop 33 the
    # baseline beat students of 16-mode teachers at equal budget), students from 1, 4 and 8
    # teachers, two seeds of every main student and of the baseline, each ensemble size over 4
    # teacher subsets, and the appendix's ablations (aggregation: iterations, refinement,
    # variance, the cover's picks; no threshold sweep: the default reading's facility picks do
    # not read it). 6 teacher modes, not cpu_teacher's 16: at this budget 16 GT-trained modes
    # read at 6 were 0.19 m worse in minADE than 6 trained as 6 (stop 34, README).
    "study": {
        "K": 8,
        "data": {"num_scenes": 3000},
        "model": {"num_modes": 6},
        "train": {"epochs": 14, "student_epochs": 0, "lr": 2e-3},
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
    # scenes on 2 CPUs in well under an hour: `python -m orchestration.loo preset=study_eth_ucy`.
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
        "train": {"epochs": 2, "student_epochs": 0},
        # 0.25 m: of 0.25, 0.5 and 1, the best K=4 ensemble minADE6, minFDE6 and best-of-20 on
        # the five scenes' val at stop 30 (1 m the best brier-minFDE6 and MR; 0.125 m, added at
        # stop 31, worse than 0.25 m on all of them: README)
        "ensemble": {"num_modes": 20, "threshold": 0.25},
        # read with the cover, the picks the threshold was chosen for (facility picks, the
        # default reading since stop 32, were not measured here)
        "eval": {"best_of": 20, "select": "cover"},
        "distill": {"from_sizes": [1, 4]},
        "scaling": {
            "sizes": [1, 2, 4],
            "subsets": 2,
            "seeds": 2,
            "thresholds": [0.125, 0.25, 0.5, 1],
        },
    },
}


def _register() -> None:
    cs = ConfigStore.instance()
    cs.store(name="config", node=Config)
    cs.store(name="prepare", node=PrepareConfig)
    cs.store(name="export", node=ExportConfig)
    for name, node in DATA_PRESETS.items():
        cs.store(group="data", name=name, node=node)
    for name, node in PRESETS.items():
        cs.store(group="model", name=name, node=node)
        cs.store(group="student", name=name, node=node)
    for name, node in RUN_PRESETS.items():
        cs.store(group="preset", name=name, node=node, package="_global_")


_register()


class ConfigError(ValueError):
    """A bad key or value; the message is one line that starts with the key."""


def _one_line(err: Exception) -> str:
    """Hydra/OmegaConf errors span lines; keep what names the key and the problem."""
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    key = getattr(err, "full_key", None)
    first = lines[0] if lines else type(err).__name__
    for ln in lines:
        if ln.startswith("full_key:") and not key:
            key = ln.split(":", 1)[1].strip()
    if key and key not in first:
        return f"{key}: {first}"
    return first


def _check(cond: bool, key: str, msg: str) -> None:
    if not cond:
        raise ConfigError(f"{key}: {msg}")


def validate(cfg: Config) -> Config:
    """Checks values that types cannot: ranges, names, consistency. Returns `cfg`."""
    d = cfg.data
    _check(cfg.K >= 1, "K", f"must be >= 1, got {cfg.K}")
    _check(d.name in DATASETS, "data.name", f"must be one of {', '.join(DATASETS)}, got {d.name!r}")
    _check(d.history_steps >= 2, "data.history_steps", f"must be >= 2, got {d.history_steps}")
    _check(d.future_steps >= 1, "data.future_steps", f"must be >= 1, got {d.future_steps}")
    _check(d.dt > 0, "data.dt", f"must be > 0, got {d.dt}")
    # At least one slot each: Parquet cannot round-trip zero-size tensor columns, so datasets
    # without a map or lights keep one all-invalid slot.
    for name in ("max_agents", "max_polylines", "max_lights"):
        _check(getattr(d, name) >= 1, f"data.{name}", f"must be >= 1, got {getattr(d, name)}")
    _check(
        d.points_per_polyline >= 2,
        "data.points_per_polyline",
        f"must be >= 2, got {d.points_per_polyline}",
    )
    _check(d.max_targets >= 1, "data.max_targets", f"must be >= 1, got {d.max_targets}")
    _check(d.shard_size >= 1, "data.shard_size", f"must be >= 1, got {d.shard_size}")
    _check(d.num_scenes >= 2, "data.num_scenes", f"must be >= 2, got {d.num_scenes}")
    _check(0 < d.val_fraction < 1, "data.val_fraction", f"must be in (0, 1), got {d.val_fraction}")
    _check(
        d.on_error in ("raise", "skip"),
        "data.on_error",
        f"must be raise or skip, got {d.on_error!r}",
    )
    _check(
        d.scene in ETH_UCY_SCENES,
        "data.scene",
        f"must be one of {', '.join(ETH_UCY_SCENES)}, got {d.scene!r}",
    )
    _check(d.name == "synthetic" or bool(d.root), "data.root", f"required for data={d.name}")
    _check(
        d.split.replace("_", "").replace("-", "").isalnum(),
        "data.split",
        f"must be a plain folder name (letters, digits, _ or -), got {d.split!r}",
    )
    _check(d.map_spacing > 0, "data.map_spacing", f"must be > 0, got {d.map_spacing}")
    _check(0 <= d.oversample <= 1, "data.oversample", f"must be in [0, 1], got {d.oversample}")
    _check_pipeline(cfg)
    if isinstance(cfg, ExportConfig):
        _check_export(cfg.export)
    return cfg


def _check_pipeline(cfg: Config) -> None:
    """Training, ensemble, distillation and evaluation settings, and how they fit together."""
    t, e, s, ev = cfg.train, cfg.ensemble, cfg.distill, cfg.eval
    _check(
        not cfg.seeds or len(cfg.seeds) >= cfg.K,
        "K",
        f"K={cfg.K} teachers but only {len(cfg.seeds)} seeds in seeds={cfg.seeds}",
    )
    _check(len(set(cfg.teacher_seeds())) == cfg.K, "seeds", "teacher seeds must be distinct")
    models = cfg.teacher_models()
    _check(
        len(models) == cfg.K,
        "teachers",
        f"{len(models)} teachers in teachers={cfg.teachers} but K={cfg.K}",
    )
    for key in ("epochs", "batch_size", "val_examples", "num_workers", "torch_threads"):
        _check(getattr(t, key) >= 1, f"train.{key}", f"must be >= 1, got {getattr(t, key)}")
    _check(t.student_epochs >= 0, "train.student_epochs", f"must be >= 0, got {t.student_epochs}")
    _check(t.lr > 0, "train.lr", f"must be > 0, got {t.lr}")
    _check(t.teacher_lr >= 0, "train.teacher_lr", f"must be >= 0, got {t.teacher_lr}")
    _check(0 <= t.mirror <= 1, "train.mirror", f"must be in [0, 1], got {t.mirror}")
    _check(t.warmup_steps >= 0, "train.warmup_steps", f"must be >= 0, got {t.warmup_steps}")
    _check(t.weight_decay >= 0, "train.weight_decay", f"must be >= 0, got {t.weight_decay}")
    _check(t.grad_clip > 0, "train.grad_clip", f"must be > 0, got {t.grad_clip}")
    _check(t.cpus_per_worker > 0, "train.cpus_per_worker", f"must be > 0, got {t.cpus_per_worker}")
    _check(t.max_failures >= 0, "train.max_failures", f"must be >= 0, got {t.max_failures}")
    _check(t.max_parallel >= 0, "train.max_parallel", f"must be >= 0, got {t.max_parallel}")
    _check(e.tau > 0, "ensemble.tau", f"must be > 0, got {e.tau}")
    _check(
        not e.weights or len(e.weights) == cfg.K,
        "ensemble.weights",
        f"need K={cfg.K} weights, got {len(e.weights)}",
    )
    _check(
        all(w >= 0 for w in e.weights) and (not e.weights or sum(e.weights) > 0),
        "ensemble.weights",
        f"must be non-negative and not all 0, got {e.weights}",
    )
    n_all = sum(m.output_modes for m in models)
    _check(
        1 <= e.num_modes <= n_all,
        "ensemble.num_modes",
        f"M_T={e.num_modes} must be in [1, {n_all}] (the K teachers' modes)",
    )
    _check(
        e.method in ENSEMBLE_METHODS,
        "ensemble.method",
        f"must be one of {', '.join(ENSEMBLE_METHODS)}, got {e.method!r}",
    )
    _check(e.threshold > 0, "ensemble.threshold", f"must be > 0, got {e.threshold}")
    _check(e.iterations >= 0, "ensemble.iterations", f"must be >= 0, got {e.iterations}")
    for key, value, allowed in (
        ("refine", e.refine, REFINES),
        ("variance", e.variance, VARIANCES),
        ("select", e.select, SELECTS),
    ):
        _check(
            value in allowed,
            f"ensemble.{key}",
            f"must be one of {', '.join(allowed)}, got {value!r}",
        )
    for sec, name in ((e, "ensemble"), (ev, "eval")):
        _check(sec.actors >= 1, f"{name}.actors", f"must be >= 1, got {sec.actors}")
        _check(
            sec.cpus_per_actor > 0,
            f"{name}.cpus_per_actor",
            f"must be > 0, got {sec.cpus_per_actor}",
        )
        _check(sec.batch_size >= 1, f"{name}.batch_size", f"must be >= 1, got {sec.batch_size}")
    _check(
        s.form in DISTILL_FORMS,
        "distill.form",
        f"must be one of {', '.join(DISTILL_FORMS)}, got {s.form!r}",
    )
    _check(
        s.form != "one_to_one" or cfg.student.num_modes == e.num_modes,
        "distill.form",
        f"one_to_one needs student.num_modes (N_S={cfg.student.num_modes}) == "
        f"ensemble.num_modes (M_T={e.num_modes})",
    )
    _check(s.w_gt >= 0, "distill.w_gt", f"must be >= 0, got {s.w_gt}")
    _check(s.w_var >= 0, "distill.w_var", f"must be >= 0, got {s.w_var}")
    _check(s.num_samples >= 1, "distill.num_samples", f"must be >= 1, got {s.num_samples}")
    _check(ev.tau > 0, "eval.tau", f"must be > 0, got {ev.tau}")
    _check(
        ev.select in SELECTS,
        "eval.select",
        f"must be one of {', '.join(SELECTS)}, got {ev.select!r}",
    )
    _check(
        cfg.student.ensemble_heads == 1,
        "student.ensemble_heads",
        f"must be 1 (multi-head models are teachers; the student and baseline are distilled "
        f"or trained as one head), got {cfg.student.ensemble_heads}",
    )
    smallest = min(cfg.model.num_modes, cfg.student.num_modes)
    _check(
        1 <= ev.num_modes <= smallest,
        "eval.num_modes",
        f"must be in [1, {smallest}] (the fewest modes a scored model has), got {ev.num_modes}",
    )
    _check(ev.best_of >= 0, "eval.best_of", f"must be >= 0, got {ev.best_of}")
    _check(ev.figures >= 0, "eval.figures", f"must be >= 0, got {ev.figures}")
    _check(
        ev.split.replace("_", "").isalnum(), "eval.split", f"must be a split name, got {ev.split!r}"
    )
    _check_study(cfg)


def _check_study(cfg: Config) -> None:
    """The scaling study's sizes and the ablations' values."""
    sc, n_all = cfg.scaling, sum(m.output_modes for m in cfg.teacher_models())
    for key, sizes in (("scaling.sizes", sc.sizes), ("distill.from_sizes", cfg.distill.from_sizes)):
        _check(
            all(1 <= k <= cfg.K for k in sizes),
            key,
            f"sizes must be in [1, K={cfg.K}], got {sizes}",
        )
    _check(
        bool(sc.scenes) and set(sc.scenes) <= set(ETH_UCY_SCENES),
        "scaling.scenes",
        f"must be among {', '.join(ETH_UCY_SCENES)}, got {sc.scenes}",
    )
    _check(sc.subsets >= 1, "scaling.subsets", f"must be >= 1, got {sc.subsets}")
    _check(sc.seeds >= 1, "scaling.seeds", f"must be >= 1, got {sc.seeds}")
    _check(all(t > 0 for t in sc.taus), "scaling.taus", f"must be > 0, got {sc.taus}")
    _check(all(w >= 0 for w in sc.w_vars), "scaling.w_vars", f"must be >= 0, got {sc.w_vars}")
    _check(
        all(t > 0 for t in sc.thresholds), "scaling.thresholds", f"must be > 0, got {sc.thresholds}"
    )
    _check(
        all(i >= 0 for i in sc.iterations),
        "scaling.iterations",
        f"must be >= 0, got {sc.iterations}",
    )
    for key, values, allowed in (
        ("refines", sc.refines, REFINES),
        ("variances", sc.variances, VARIANCES),
        ("selects", sc.selects, SELECTS),
    ):
        _check(
            set(values) <= set(allowed),
            f"scaling.{key}",
            f"must be among {', '.join(allowed)}, got {values}",
        )
    for text in sc.mappings:
        m_t, n_s, one = parse_mapping(text)
        too_many = f"{text!r}: M_T={m_t} > the K teachers' {n_all} modes"
        _check(m_t <= n_all, "scaling.mappings", too_many)
        _check(not one or m_t == n_s, "scaling.mappings", f"{text!r}: 1:1 needs M_T == N_S")
        _check(
            n_s >= cfg.eval.num_modes,
            "scaling.mappings",
            f"{text!r}: N_S={n_s} < eval.num_modes={cfg.eval.num_modes}",
        )


def _check_export(x: ExportSettings) -> None:
    _check(x.tolerance >= 0, "export.tolerance", f"must be >= 0, got {x.tolerance}")
    _check(
        bool(x.batch_sizes) and all(b >= 1 for b in x.batch_sizes),
        "export.batch_sizes",
        f"must be >= 1 (at least one), got {x.batch_sizes}",
    )
    _check(x.warmup >= 0, "export.warmup", f"must be >= 0, got {x.warmup}")
    _check(x.repeats >= 1, "export.repeats", f"must be >= 1, got {x.repeats}")


def load(overrides: list[str] | tuple[str, ...] = (), config_name: str = "config") -> Config:
    """Composes the config from Hydra overrides, as typed dataclasses, and validates it.

    Raises:
        ConfigError: an unknown key, a wrong type or an impossible value (one line).
    """
    groups = {"data": DATA_PRESETS, "model": PRESETS, "student": PRESETS, "preset": RUN_PRESETS}
    for o in overrides:
        key, _, value = o.partition("=")
        if key[:1] in "+~":
            raise ConfigError(f"{key.lstrip('+~')}: keys cannot be added or removed ({o!r})")
        if key in groups and value not in groups[key]:
            raise ConfigError(f"{key}: no preset {value!r}; known: {', '.join(groups[key])}")
    try:
        with initialize(version_base=None, config_path=None):
            raw = compose(config_name=config_name, overrides=list(overrides))
        # Model sizes check themselves (WayformerConfig.__post_init__); name the group here.
        for group in ("model", "student"):
            try:
                WayformerConfig(**OmegaConf.to_container(raw[group]))
            except ValueError as err:
                raise ConfigError(f"{group}.{err}") from err
        cfg = OmegaConf.to_object(raw)
    except (HydraException, OmegaConfBaseException) as err:
        raise ConfigError(_one_line(err.__cause__ or err)) from err
    # Ray workers run in another directory: local paths must be absolute before they travel.
    cfg.output = _absolute(cfg.output)
    cfg.data.root = _absolute(cfg.data.root) if cfg.data.root else ""
    return validate(cfg)


def _absolute(path: str) -> str:
    """A local path made absolute; URIs (`s3://...`) unchanged."""
    return path if "://" in path else os.path.abspath(path)


def fingerprint(node: Any) -> str:
    """A short stable hash of a config node (dataclass) or plain data, keying stage outputs."""
    blob = json.dumps(asdict(node) if is_dataclass(node) else node, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def to_dict(cfg: Config) -> dict[str, Any]:
    """The resolved config as plain data (for manifests and MLflow params)."""
    out = asdict(replace(cfg))
    out.pop("defaults", None)
    return out
