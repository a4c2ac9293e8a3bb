"""The config's sections as typed dataclasses, every key with a default: `data`, `train`,
`ensemble`, `distill`, `eval`, `scaling`, `mlflow`, `ray`, the whole job (`Config`) and the
configs of `prepare` and `export`; and the hashes that key every stage's output.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field, is_dataclass, replace
from typing import Any

from omegaconf import MISSING, OmegaConf

from models.presets import WayformerConfig
from orchestration.config.grammar import parse_teacher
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
    beside_repo = os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "data")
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
    # paper's 5% for WOMD; orchestration/stages/oversampling.py)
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
    lr: float = 4e-3  # chosen on val by a learning-curve sweep
    # (docs/results/default-run.md); the paper's 2e-4 is
    # for 1M steps at batch 256
    teacher_lr: float = 3e-3  # the teachers' rate (0: `lr`). The 8 default teachers' val
    # minADE spreads by seed 0.146 m (sd) at 4e-3, 0.069 at 3e-3 and 0.051 at 2e-3; at 3e-3 the
    # K=8 ensemble's minFDE and brier-minFDE fall at every doubling on two draws of val rows and
    # the K=2 student is ahead of its baseline on all five metrics, which at 2e-3 it is not
    # (docs/results/default-scaling.md); the smaller, shorter students keep `lr`
    warmup_steps: int = 100  # linear warm-up, then linear decay to 0
    weight_decay: float = 0.01
    grad_clip: float = 0.25  # 1.0 let one seed in four plateau at 0.82x the fan
    # (docs/results/default-run.md)
    bootstrap: bool = True  # multi-head teachers: each head on its own Poisson(1) resample of
    # every batch; false: every head on every example (heads then differ by initialisation)
    mirror: float = 0.0  # share of training examples mirrored left-right (y -> -y in the
    # agent frame), drawn anew every epoch: for pedestrians; driving has a handedness
    rotate: float = 0.0  # share of training examples turned about the target by an angle
    # uniform in [0, 2 pi), drawn anew every epoch: the target then heads every way, not only
    # along +x, so the residual on the velocity fan is learned for every direction (a
    # pedestrian's walk prefers none); off +x a mode's per-axis stds no longer lie along and
    # across the motion. Driving keeps 0: lanes fix where a car goes relative to its heading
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
    """How a mixture of many modes becomes one of fewer (`stages.study.reduce_modes`):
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
    # on the default run, where 2 is best over 3 seeds (docs/results/default-run.md)
    weights: list[float] = field(default_factory=list)  # w_k; empty: uniform
    num_modes: int = 6  # M_T
    method: str = "aggregate"  # aggregate (MultiPath++), endpoint_nms, top
    threshold: float = 2.0  # aggregation neighbour distance [m] (the cover's; facility picks
    # and k-means read only the ratios of per-horizon values)
    iterations: int = 2  # refinement iterations (chosen on the synthetic study's val)
    refine: str = "kmeans"  # kmeans (the paper's), em (soft EM), none
    variance: str = "members"  # k-means output variance: members' mean, or total (+ spread)
    select: str = "cover"  # the targets' picks: the paper's greedy cover, or facility (the
    # mass's expected distance to its nearest pick, greedily lowered: models/aggregate.py); a
    # student of facility targets is worse on the default run (docs/results/default-run.md);
    # `eval.select` differs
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
    # student matches the tempered weights as they are (worse on the default run:
    # docs/results/default-run.md)


@dataclass
class EvalConfig:
    """Stage 5: metrics on val for teachers, ensembles, student and baseline."""

    num_modes: int = 6  # predictions scored per model (aggregated down to this)
    tau: float = 1.0  # temperature of the ensembles being scored (1: as trained)
    select: str = "facility"  # the picks when a model or ensemble with more modes is read at
    # num_modes (the rest of the aggregation is `ensemble.*`): facility, chosen on the synthetic
    # study's val (its K=8 ensemble: lower minADE, minFDE, brier-minFDE and NLL, higher soft-mAP,
    # equal MR) and the default run's (docs/results/default-run.md); cover: the targets' picks
    # (the paper's)
    iterations: int = -1  # the k-means iterations of that reading; -1: `ensemble.iterations`
    best_of: int = 0  # also minADE/minFDE over this many modes (ETH/UCY: 20); 0: off
    split: str = "val"  # the split scored (tune on val; read test once)
    val_seed: int = -1  # synthetic: score the split of the same world drawn with this seed
    # (a second draw of the val rows, read by the same models; prepared beside the run's data);
    # -1: the run's own data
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
    subsets: int = 8  # teacher subsets averaged per size: disjoint first, then random. At
    # K=8 one subset per size read "K=8 worse than K=2" from one draw of teachers 0.3 m apart;
    # 8 make every size a mean with an sd, at 45 s of evaluation (docs/results/default-scaling.md)
    seeds: int = 3  # seeds of each student and of the baseline: read the student's gain over
    # its baseline against seed noise (one seed of the baseline moves its soft-mAP by 0.03)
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
        aggregation with `eval.select`'s picks and `eval.iterations` (where >= 0)."""
        how = replace(self.ensemble.reduction(), select=self.eval.select)
        return how if self.eval.iterations < 0 else replace(how, iterations=self.eval.iterations)

    def scored_split(self) -> str:
        """The name of what stage 5 scores: `eval.split`, or `val-seed7` for the val rows drawn
        with `eval.val_seed=7` (its metric prefix and results folder)."""
        split = self.eval.split
        return split if self.eval.val_seed < 0 else f"{split}-seed{self.eval.val_seed}"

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


def fingerprint(node: Any) -> str:
    """A short stable hash of a config node (dataclass) or plain data, keying stage outputs."""
    blob = json.dumps(asdict(node) if is_dataclass(node) else node, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def to_dict(cfg: Config) -> dict[str, Any]:
    """The resolved config as plain data (for manifests and MLflow params)."""
    out = asdict(replace(cfg))
    out.pop("defaults", None)
    return out
