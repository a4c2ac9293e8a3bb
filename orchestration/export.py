"""Export a trained run's student (or any model of it) for deployment, checked and timed.

    python -m orchestration.export [the run's overrides] "export.models=['teacher#0','baseline#0']"

Give it the config and `output` of the run that trained the models (`python -m orchestration.run
...`; default `runs`): it finds the run's MLflow parent run by name, each model's checkpoint in
its child run, and the scores in `<output>/results/results.csv`. Per model it writes, under
`<output>/export/`:

    <name>.onnx   ONNX (`torch.onnx.export`): inputs named as `models.wayformer.INPUT_KEYS`,
                  outputs `logits [B, N]`, `mean [B, N, T, 2]`, `log_std [B, N, T, 2]`, B dynamic
    <name>.pt2    a `torch.export` program: `torch.export.load(path).module()(*inputs)`

(`#` in a name becomes `-`). Both capture the whole `Wayformer.forward`, so whatever it does to
its inputs and outputs is inside the graph. Each export is checked on every batch of
`eval.split` against the eager model: the largest output gap (relative to the output's
magnitude) is printed, and above `export.tolerance` the export fails with one line (exit
code 2) and leaves nothing in export/.
onnxruntime's outputs, fed by input name, are scored as stage 5 scores the model (reduced to
`eval.num_modes` modes, minADE) and must give results.csv's minADE. Then the latency of eager
torch, the exported program and onnxruntime (orchestration/latency.py) goes to
`<output>/export/latency.md` and `.csv`, stdout and MLflow: metrics in the model's run, the
tables in the parent run's `export/` artifacts.
"""

from __future__ import annotations

from orchestration.cli import exit_on_bad_config, main

# Run as a job, a bad key or value exits (code 2) here, before the imports below (10 s).
exit_on_bad_config(__name__, "export")

import csv
import math
import re
import sys
import tempfile
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from mlflow.tracking import MlflowClient
from torch import nn

from metrics.displacement import min_ade
from models.mixture import TrajectoryMixture
from models.wayformer import INPUT_KEYS
from orchestration import latency
from orchestration.config import Config, ConfigError, ExportConfig
from orchestration.ensemble import load_models, reduce_modes
from orchestration.run import data_dir, pipeline_name, results_dir
from orchestration.study import main_student
from orchestration.tracking import RunRef, resolve_uri
from scenes.shards import iter_batches, read_json

OUTPUTS = ("logits", "mean", "log_std")
Outputs = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
Batches = Callable[[], Iterator[dict[str, torch.Tensor]]]


class ExportError(ValueError):
    """An export that failed or does not reproduce its eager model; the message is one line."""


class Exportable(nn.Module):
    """A model as export formats take it: `INPUT_KEYS` as positional tensors in, the mixture's
    three tensors out."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, *inputs: torch.Tensor) -> Outputs:
        m = self.model(dict(zip(INPUT_KEYS, inputs, strict=True)))
        return m.logits, m.mean, m.log_std


def _args(batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
    return tuple(batch[k] for k in INPUT_KEYS)


def _dynamic_batch() -> tuple[tuple[dict[int, torch.export.Dim], ...]]:
    """Dimension 0 of every input is the batch, one symbol shared by all of them."""
    batch = torch.export.Dim("batch", min=1)
    return (tuple({0: batch} for _ in INPUT_KEYS),)


def _first_line(err: Exception) -> str:
    """torch's export errors span pages (in colour); keep the first line that says something."""
    lines = [ln.strip() for ln in re.sub(r"\x1b\[[0-9;]*m", "", str(err)).splitlines()]
    return next((ln for ln in lines if ln), type(err).__name__)[:300]


def file_name(name: str) -> str:
    """`student-K=4#0` -> `student-K=4-0`, the name of its files."""
    return name.replace("#", "-")


def write(name: str, model: nn.Module, example: Mapping[str, torch.Tensor], folder: Path) -> None:
    """Writes `<file>.pt2` and `<file>.onnx` of `model` into `folder` (`file = file_name(name)`).

    Raises:
        ExportError: a capture failed (e.g. a Python branch on tensor values).
    """
    module, args = Exportable(model).eval(), _args(example)
    try:
        program = torch.export.export(module, args, dynamic_shapes=_dynamic_batch())
    except Exception as err:
        raise ExportError(f"{name}: torch.export failed: {_first_line(err)}") from err
    file = str(folder / file_name(name))  # not Path.with_suffix: names hold dots (wvar=0.5)
    torch.export.save(program, f"{file}.pt2")
    try:  # from the captured program: a second capture cost 20-40% of a tiny model's export
        onnx = torch.onnx.export(
            program,
            args,
            input_names=list(INPUT_KEYS),
            output_names=list(OUTPUTS),
            dynamic_shapes=_dynamic_batch(),  # names the batch axis, as the capture's
            dynamo=True,
            verbose=False,
        )
    except Exception as err:
        raise ExportError(f"{name}: torch.onnx.export failed: {_first_line(err)}") from err
    onnx.save(f"{file}.onnx")


def runtimes(
    model: nn.Module, folder: Path, name: str
) -> Callable[[int], dict[str, latency.Runner]]:
    """threads -> the eager model and both exports of `name` (read back from `folder`) as
    callables `batch -> (logits, mean, log_std)`."""
    file = str(folder / file_name(name))
    program = torch.export.load(f"{file}.pt2").module()
    onnx = f"{file}.onnx"

    def eager(batch: Mapping[str, torch.Tensor]) -> Outputs:
        m = model(batch)
        return m.logits, m.mean, m.log_std

    def at(threads: int) -> dict[str, latency.Runner]:
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        session = ort.InferenceSession(onnx, options, providers=["CPUExecutionProvider"])

        def onnxruntime(batch: Mapping[str, torch.Tensor]) -> Outputs:
            feed = {k: batch[k].numpy() for k in INPUT_KEYS}
            return tuple(torch.from_numpy(a) for a in session.run(list(OUTPUTS), feed))

        return {
            "eager": eager,
            "torch.export": lambda batch: program(*_args(batch)),
            "onnxruntime": onnxruntime,
        }

    return at


@dataclass
class Check:
    """How close the exports came to the eager model on a split."""

    examples: int
    gaps: dict[str, float]  # export runtime -> largest gap over the three outputs, relative
    # to each output's largest magnitude (or absolute, where that is below 1): the check
    abs_gaps: dict[str, float]  # runtime -> largest absolute gap (printed)
    scores: dict[str, float]  # runtime -> mean of the per-example score (minADE)


@torch.no_grad()
def compare(
    runners: Mapping[str, latency.Runner],
    batches: Batches,
    score: Callable[[Outputs, Mapping[str, torch.Tensor]], torch.Tensor],
) -> Check:
    """Runs every runtime on every batch: the exports' gaps to `eager`, and each one's score."""
    exports = [r for r in runners if r != "eager"]
    gaps, abs_gaps = dict.fromkeys(exports, 0.0), dict.fromkeys(exports, 0.0)
    scores: dict[str, list[np.ndarray]] = {r: [] for r in runners}
    examples = 0
    for batch in batches():
        outputs = {r: run(batch) for r, run in runners.items()}
        for r in exports:
            for got, want in zip(outputs[r], outputs["eager"], strict=True):
                # relative to the output's magnitude: means are metres (tens to hundreds),
                # where float32 reordering alone moves the last digits by ~1e-5 m
                diff = float((got - want).abs().max())
                gap = diff / max(float(want.abs().max()), 1.0)
                gaps[r] = gap if math.isnan(gap) else max(gaps[r], gap)  # a NaN sticks
                abs_gaps[r] = diff if math.isnan(diff) else max(abs_gaps[r], diff)
        for r, out in outputs.items():
            scores[r].append(score(out, batch).double().numpy())
        examples += len(batch["hist_xy"])
    means = {r: float(np.nanmean(np.concatenate(s))) for r, s in scores.items()}
    return Check(examples, gaps, abs_gaps, means)


def min_ade_scorer(cfg: Config) -> Callable[[Outputs, Mapping[str, torch.Tensor]], torch.Tensor]:
    """minADE `[B]` as stage 5 scores a model: its modes reduced to `eval.num_modes` first."""

    def score(outputs: Outputs, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        full = TrajectoryMixture(*outputs)
        scored = reduce_modes(full, cfg.eval.num_modes, cfg.scored_reduction())
        return min_ade(scored.mean, batch["fut_xy"], batch["fut_valid"])

    return score


def export_checked(
    name: str,
    model: nn.Module,
    batches: Batches,
    out: Path,
    tolerance: float,
    score: Callable[[Outputs, Mapping[str, torch.Tensor]], torch.Tensor],
    expected: float,
) -> Check:
    """Exports `model` into `out` if both exports reproduce it on `batches`.

    Written and checked in a temp folder inside `out`; only checked files are moved into it.
    `score` (per example) must average to `expected` on onnxruntime's outputs, as on the
    eager model's when the run scored it.

    Raises:
        ExportError: a capture failed, an export's largest output gap to the eager model
            exceeds `tolerance`, or the score is not `expected` (one line).
    """
    with tempfile.TemporaryDirectory(dir=out, prefix=".tmp-") as tmp:
        folder = Path(tmp)
        write(name, model, next(batches()), folder)
        check = compare(runtimes(model, folder, name)(latency.all_threads()), batches, score)
        gaps = ", ".join(
            f"{r} {check.abs_gaps[r]:.3g} (relative {g:.3g})" for r, g in check.gaps.items()
        )
        print(f"{name}: largest abs gap to eager on {check.examples} examples: {gaps}")
        for r, gap in check.gaps.items():
            if not gap <= tolerance:  # NaN fails too
                raise ExportError(
                    f"{name}: {r} differs from the eager model by {gap:.3g} > "
                    f"export.tolerance={tolerance:g} on {check.examples} examples"
                )
        got = check.scores["onnxruntime"]
        eager = check.scores["eager"]
        print(
            f"{name}: minADE: results.csv {expected:.6f}, onnxruntime {got:.6f}, eager {eager:.6f}"
        )
        if not abs(got - expected) <= max(tolerance, 1e-6 * abs(expected)):
            raise ExportError(
                f"{name}: onnxruntime's minADE {got:.6f} is not results.csv's {expected:.6f}"
            )
        for suffix in (".pt2", ".onnx"):
            file = f"{file_name(name)}{suffix}"
            (folder / file).replace(out / file)
    return check


@dataclass(frozen=True)
class RunModel:
    """A trained model of the run: its checkpoint, MLflow run and results.csv row."""

    name: str
    checkpoint: str
    run_id: str
    row: dict[str, str]


def locate(cfg: ExportConfig) -> tuple[RunRef, list[RunModel]]:
    """The run's MLflow parent and the models to export (`export.models`, or the main student).

    Raises:
        ConfigError: no trained run of this config in `output` (one line, naming the key).
    """
    if "://" in cfg.output:
        raise ConfigError(f"output: export reads a local run folder, got {cfg.output}")
    run_cfg = Config(**{f.name: getattr(cfg, f.name) for f in fields(Config)})
    table = results_dir(run_cfg) / "results.csv"
    if not table.is_file():
        raise ConfigError(
            f"output: no trained run in {cfg.output} ({table} is missing); "
            "run python -m orchestration.run with the same overrides first"
        )
    with table.open(newline="") as f:
        rows = {r["model"]: r for r in csv.DictReader(f)}
    names = cfg.export.models or [main_student(cfg)]
    for n in names:
        if n not in rows:
            raise ConfigError(f"export.models: no {n!r} in {table}; known: {', '.join(rows)}")
    uri = resolve_uri(cfg.mlflow.tracking_uri, cfg.output)
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(cfg.mlflow.experiment)
    name = pipeline_name(run_cfg)
    query = f"attributes.run_name = '{name}' AND attributes.status = 'FINISHED'"
    parents = (
        client.search_runs([exp.experiment_id], query, order_by=["start_time DESC"], max_results=1)
        if exp
        else []
    )
    if not parents:
        raise ConfigError(
            f"output: no finished MLflow run {name} in {uri} (experiment "
            f"{cfg.mlflow.experiment}): export with the overrides of the run in {cfg.output}"
        )
    parent = parents[0].info.run_id
    children = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{parent}'")
    trained = {r.info.run_name: r for r in children if "checkpoint" in r.data.params}
    models = []
    for n in names:
        if n not in trained:
            raise ConfigError(
                f"export.models: {n!r} is not a trained model of run {name}; "
                f"trained: {', '.join(sorted(trained))}"
            )
        run = trained[n]
        models.append(RunModel(n, run.data.params["checkpoint"], run.info.run_id, rows[n]))
    return RunRef(uri, parent), models


def _split_batches(cfg: Config) -> Batches:
    """The batches of `eval.split`: the model inputs and the future they are scored against."""
    manifest = read_json(f"{data_dir(cfg)}/manifest.json")
    if manifest is None:
        raise ConfigError(f"output: no prepared data at {data_dir(cfg)}")
    split = manifest["splits"].get(cfg.eval.split)
    if not split or not split.get("examples"):
        raise ConfigError(f"eval.split: no examples in split {cfg.eval.split!r}")
    paths = [s["path"] for s in split["shards"]]
    columns = [*INPUT_KEYS, "fut_xy", "fut_valid"]
    return lambda: iter_batches(paths, cfg.eval.batch_size, columns)


def _timing_inputs(batches: Batches, sizes: list[int]) -> dict[int, dict[str, torch.Tensor]]:
    """Per batch size, that many examples of the split (rows repeat if it has fewer)."""
    first = next(batches())
    n = len(first["hist_xy"])
    return {b: {k: first[k][torch.arange(b) % n] for k in INPUT_KEYS} for b in sizes}


def export(cfg: ExportConfig) -> dict[str, object]:
    """Exports, checks and times every model of `export.models`; returns what it measured."""
    parent, models = locate(cfg)
    batches, x, split = _split_batches(cfg), cfg.export, cfg.eval.split
    out = Path(cfg.output) / "export"
    out.mkdir(parents=True, exist_ok=True)
    inputs = _timing_inputs(batches, x.batch_sizes)
    threads = sorted({1, latency.all_threads()})
    timings, checks = [], {}
    for m in models:
        print(f"{m.name}: exporting {m.checkpoint}, checked on eval.split={split}", flush=True)
        (model,) = load_models([m.checkpoint])
        check = export_checked(
            m.name, model, batches, out, x.tolerance, min_ade_scorer(cfg), float(m.row["minADE"])
        )
        at = runtimes(model, out, m.name)
        found = latency.measure(
            m.name, float(m.row["rel-FLOPs"]), at, inputs, threads, x.warmup, x.repeats
        )
        ref = RunRef(parent.tracking_uri, m.run_id)
        ref.log_metrics(
            {f"export/gap-{r}": g for r, g in check.gaps.items()}
            | {f"export/{split}-minADE-onnxruntime": check.scores["onnxruntime"]}
            | {f"latency-ms/{t.runtime}/batch-{t.batch}/threads-{t.threads}": t.ms for t in found}
        )
        for suffix in (".pt2", ".onnx"):
            ref.client().log_artifact(m.run_id, str(out / f"{file_name(m.name)}{suffix}"), "export")
        timings += found
        checks[m.name] = check
    table = latency.markdown(timings)
    with tempfile.TemporaryDirectory(dir=out, prefix=".tmp-") as tmp:
        folder = Path(tmp)
        (folder / "latency.md").write_text(table + "\n")
        latency.write_csv(timings, folder / "latency.csv")
        parent.client().log_artifacts(parent.run_id, str(folder), "export")
        for f in ("latency.md", "latency.csv"):
            (folder / f).replace(out / f)
    return {"table": table, "timings": timings, "checks": checks, "folder": out}


def _job(cfg: ExportConfig) -> None:
    try:
        done = export(cfg)
    except ExportError as err:
        print(f"export error: {err}", file=sys.stderr)
        sys.exit(2)
    print(f"\nLatency on this machine ({latency.all_threads()} CPUs), ms per batch, median:\n")
    print(done["table"])
    print(f"\nExports, latency.md and latency.csv in {done['folder']}")


if __name__ == "__main__":
    main(_job, "orchestration.export", __doc__, config_name="export")
