"""The whole DAG on a real local Ray (2 CPUs) against a real `mlflow server` on 127.0.0.1."""

import json
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import mlflow.pytorch
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from mlflow.tracking import MlflowClient
from ray.util.state import list_actors

from models.ensemble import Ensemble
from models.wayformer import INPUT_KEYS
from orchestration.config import load
from orchestration.run import run
from orchestration.runtime import checkpoints
from orchestration.runtime.checkpoints import load_models
from orchestration.runtime.outputs import data_dir
from orchestration.stages.prepare import prepare
from orchestration.stages.study import reduce_modes
from orchestration.stages.teachers import train_teachers
from orchestration.tracking.logged_models import model_name
from orchestration.tracking.runs import EXPERIMENT_KIND, Tracker
from scenes.shards import SHARD, TEACHER_KEYS, collate, concat, list_shards, read_shard

pytestmark = [pytest.mark.ray, pytest.mark.slow, pytest.mark.usefixtures("local_ray")]
REPO = Path(__file__).resolve().parents[1]


STUDENTS = {
    "student-K=1#0",
    "student-K=1#1",
    "student-K=2#0",
    "student-K=2#1",
    "student-tau=4#0",
    "student-wvar=0#0",
    "student-MT=6-NS=6-1:1#0",
    "student-MT=8-NS=6#0",
}
PHYSICS = {"constant-velocity#0", "cv-fan#0", "anchors#0"}  # fitted, not trained
READINGS = {
    "ensemble-K=1#0",
    "ensemble-K=1#1",  # two single-teacher subsets
    "ensemble-K=2#0",  # only one subset of 2 out of 2
    "ensemble-tau=4#0",
    "ensemble-thr=1#0",
    "ensemble-top#0",
    "ensemble-all#0",
}


def test_every_stage_leaves_its_output(tiny_study):
    done = tiny_study.done
    cfg = load(tiny_study.overrides)
    out = Path(cfg.output)
    # 1. prepare: a manifest and both splits
    (manifest,) = out.glob("data/synthetic-*/manifest.json")
    assert {p.parent.name for p in manifest.parent.glob("*/shard-*.parquet")} == {"train", "val"}
    # 2. teachers + baseline: finished records with checkpoints on disk
    assert [t.name for t in done["teachers"]] == ["teacher#0", "teacher#1"]
    assert [t.name for t in done["baselines"]] == ["baseline#0", "baseline#1"]
    models = (*done["teachers"], *done["baselines"], *done["students"])
    assert len({t.key for t in models}) == len(models)  # seeds, roles, losses: distinct runs
    for model in models:
        assert (Path(model.checkpoint) / "model.pt").is_file()
        assert (out / "models" / f"{model.key}.json").is_file()
        assert math.isfinite(model.metrics["train_loss"]) and model.metrics["epoch"] == 0
    # 3. ensemble: distillation shards with M_T-mode targets for every train example; one set
    # per distinct (teachers, tau, M_T): K=1, K=2, K=2 at tau=4 and K=2 at M_T=8 (the 1:1 and
    # w_var students share the main targets)
    targets = done["targets"]
    assert len({t["key"] for t in targets.values()}) == 4
    assert targets["student-MT=8-NS=6#0"]["ensemble"]["num_modes"] == 8
    assert targets["student-MT=6-NS=6-1:1#0"] is targets["student-K=2#0"]
    assert targets["student-K=1#0"]["teachers"] == [done["teachers"][0].key]
    main = targets["student-K=2#0"]
    table = pq.read_table(main["folder"])
    assert table.num_rows == main["rows"] > 0
    logits = np.stack(table.column("teacher_logits").to_numpy(zero_copy_only=False))
    assert logits.shape == (main["rows"], cfg.ensemble.num_modes)
    # the targets alone, each naming its row's shard: the students read the examples from the
    # train shards and join these to them
    assert set(table.column_names) == {*TEACHER_KEYS, SHARD}
    # two Ray Data passes (one per M_T) built the four sets: each set holds one row of targets
    # for every row of every train shard, a shard's rows in its order, the targets its teachers'
    # ensemble computes in this process from that row
    train = sorted(manifest.parent.glob("train/shard-*.parquet"))
    assert len(train) == 3  # 288 rows in shards of 100
    examples = [read_shard(str(p)) for p in train]
    sizes = [len(e["hist_xy"]) for e in examples]
    inputs = {k: v for k, v in collate(concat(examples)).items() if k in INPUT_KEYS}
    for t in {t["key"]: t for t in targets.values()}.values():
        got = concat([read_shard(f) for f in list_shards(t["folder"])])
        got = {k: v[np.argsort(got[SHARD], kind="stable")] for k, v in got.items()}
        np.testing.assert_array_equal(got[SHARD], np.repeat(np.arange(len(sizes)), sizes))
        e = replace(cfg.ensemble, **{k: t["ensemble"][k] for k in ("tau", "num_modes", "weights")})
        members = [m for m in done["teachers"] if m.key in t["teachers"]]
        teachers = Ensemble(load_models([m.checkpoint for m in members]), e.tau, e.weights or None)
        with torch.no_grad():
            want = reduce_modes(teachers(inputs), e.num_modes, e.reduction())
        for key, value in zip(TEACHER_KEYS, (want.logits, want.mean, want.log_std), strict=True):
            np.testing.assert_allclose(got[key], value.numpy(), atol=1e-4, err_msg=key)
    # 5. evaluate: finite metrics for every model and reading, rel-FLOPs
    res = done["results"]
    trained = {"teacher#0", "teacher#1", "baseline#0", "baseline#1", *STUDENTS}
    assert set(res) == {*trained, *READINGS, *PHYSICS}
    # the floor: a fan of 6 constant-velocity modes never loses to its own middle line
    assert res["cv-fan#0"]["minADE"] < res["constant-velocity#0"]["minADE"]
    assert res["cv-fan#0"]["rel-FLOPs"] < 0.01  # arithmetic, no network
    for name in ("ensemble-K=2#0", "student-K=2#0"):
        for key in ("minADE", "minFDE", "NLL", "brier-minFDE", "mAP/avg", "MissRate/avg"):
            assert math.isfinite(res[name][key]), (name, key)
    # per-class means over the rarer trajectories, for the classes the split has
    student = res["student-K=2#0"]
    per_class = {k for k in student if k.endswith(("_turn", "-u_turn"))}
    assert {"minADE-left_turn", "MR-2m-left_turn"} <= per_class
    assert per_class <= {
        f"{m}-{c}" for m in ("minADE", "MR-2m") for c in ("left_turn", "right_turn", "u_turn")
    }
    assert all(math.isfinite(student[k]) for k in per_class)
    assert student["minADE-left_turn"] != student["minADE"]
    # all K*N = 16 modes: more than the WOMD report reads (6), so only the displacement metrics
    assert math.isfinite(res["ensemble-all#0"]["minADE"]) and "mAP/avg" not in res["ensemble-all#0"]
    assert res["ensemble-K=2#0"]["rel-FLOPs"] == 2.0 and res["teacher#0"]["rel-FLOPs"] == 1.0
    # a subset of one teacher at tau 1 is that teacher
    assert res["ensemble-K=1#1"]["minADE"] == pytest.approx(res["teacher#1"]["minADE"], abs=1e-6)
    # all K*N modes hold every teacher's modes: never a worse minimum than a teacher's (the
    # aggregated 6 can be better still: k-means moves them to the middle of their clusters)
    for t in ("teacher#0", "teacher#1"):
        assert res["ensemble-all#0"]["minADE"] <= res[t]["minADE"] + 1e-6
    md = (out / "results" / "results.md").read_text()
    assert md.startswith("**Scaling**")
    for title in ("Temperature", "DistillNLL", "Mapping", "Aggregation", "Per class"):
        assert f"**{title}" in md
    assert "| ensemble-K=1 | 2 |" in md and "| student-K=2 | 2 |" in md  # mean ± sd rows
    for png in ("scaling.png", "tau.png", "scenes.png"):
        assert (out / "results" / png).stat().st_size > 10_000, png


def children(client, done):
    runs = client.search_runs(
        [done["experiment_id"]], f"tags.mlflow.parentRunId = '{done['run_id']}'"
    )
    return {r.info.run_name: r for r in runs}


def test_mlflow_run_tree(tiny_study, mlflow_server):
    done = tiny_study.done
    client = MlflowClient(tracking_uri=mlflow_server)
    exp = client.get_experiment(done["experiment_id"])
    assert exp.tags[EXPERIMENT_KIND[0]] == EXPERIMENT_KIND[1]  # the UI opens on its runs
    parent = client.get_run(done["run_id"])
    assert parent.data.params["K"] == "2" and parent.data.params["data.name"] == "synthetic"
    assert len(parent.data.tags["mlflow.source.git.commit"]) == 40
    by_name = children(client, done)
    groups = {"ensemble-K=1", "ensemble-K=2", "ensemble-tau=4", "ensemble-thr=1"}
    groups |= {"ensemble-top", "ensemble-all"}
    expected = {"teacher#0", "teacher#1", "baseline#0", "baseline#1", *STUDENTS, *groups}
    expected |= PHYSICS
    assert set(by_name) == expected
    assert {r.data.tags["stage"] for r in by_name.values()} == {
        "teacher",
        "baseline",
        "student",
        "ensemble",
        "physics",
    }
    # every child carries as params what tells it from its siblings
    for name, r in by_name.items():
        p = r.data.params
        assert {"model", "rel-FLOPs"} <= set(p), name
        if r.data.tags["stage"] == "ensemble":
            assert {"K", "tau", "M_T", "reduction.method", "replicas"} <= set(p), name
        elif r.data.tags["stage"] == "physics":
            assert {"num_modes", "checkpoint"} <= set(p) and "train_steps" not in p, name
        else:
            assert {"seed", "num_modes", "epochs", "train_steps", "checkpoint"} <= set(p), name
            assert int(p["train_steps"]) > 0 and "model_uri" in r.data.tags, name
            # the synthetic world's default: turns and U-turns oversampled, counts recorded
            assert p["oversample"] == "0.05" and p["oversampled"].startswith("left_turn "), name
        if r.data.tags["stage"] == "student":
            assert {"K", "tau", "M_T", "N_S", "form"} <= set(p), name
            # by default tempered in its distillation loss as its targets were
            assert float(p["student_tau"]) == float(p["tau"]), name
            assert len(r.data.tags["teacher_runs"].split(",")) == int(p["K"]), name
    assert by_name["ensemble-K=1"].data.params["replicas"] == "2"
    assert by_name["ensemble-K=2"].data.params["rel-FLOPs"] == "2.0"
    assert by_name["student-MT=6-NS=6-1:1#0"].data.params["form"] == "one_to_one"
    assert math.isfinite(by_name["ensemble-K=1"].data.metrics["val/sd/minADE"])
    teacher = by_name["teacher#0"]
    assert teacher.data.params["seed"] == "0"
    assert teacher.data.params["model"] == "tiny(num_modes=8)"  # the preset and what differs
    assert math.isfinite(teacher.data.metrics["val_loss"])  # logged by the Ray worker
    inputs = {d.dataset.name: d for d in teacher.inputs.dataset_inputs}
    train = next(d for d in inputs.values() if d.tags[0].value == "training")
    assert train.dataset.name.endswith("/train") and len(train.dataset.digest) == 12
    student = by_name["student-tau=4#0"]
    assert student.data.params["tau"] == "4.0" and student.data.params["sweep"] == "tau"
    assert math.isfinite(student.data.metrics["val/minADE"])
    assert any(d.dataset.name.startswith("distill/") for d in student.inputs.dataset_inputs)
    # the compare views can plot a metric against K: ensemble runs are searchable by params.K
    ens = client.search_runs([done["experiment_id"]], "params.K = '2' and tags.stage = 'ensemble'")
    assert {r.info.run_name for r in ens} >= {"ensemble-K=2"}
    artifacts = {a.path for a in client.list_artifacts(done["run_id"])}
    assert {"results.md", "results.csv", "scaling.png", "tau.png", "scenes.png"} <= artifacts
    # every logged model is named after its run (what the runs table's Models column shows)
    logged = client.search_logged_models([done["experiment_id"]])
    names = {m.source_run_id: m.name for m in logged}
    trained = {
        r.info.run_id: r.info.run_name for r in by_name.values() if "model_uri" in r.data.tags
    }
    assert trained and all(names[i] == model_name(n) for i, n in trained.items())
    assert names[by_name["student-tau=4#0"].info.run_id] == "student-tau=4#0"


def test_registered_student_predicts_as_its_checkpoint(tiny_study, mlflow_server, monkeypatch):
    done = tiny_study.done
    (student,) = [s for s in done["students"] if s.name == "student-K=2#0"]
    client = MlflowClient(tracking_uri=mlflow_server)
    (version,) = [
        v
        for v in client.search_model_versions("name = 'dag-test-student'")
        if v.run_id == student.run_id
    ]
    monkeypatch.setenv("MLFLOW_TRACKING_URI", mlflow_server)  # where load_model looks
    logged = mlflow.pytorch.load_model(f"models:/dag-test-student/{version.version}")
    cfg = load(tiny_study.overrides)
    (val,) = Path(data_dir(cfg), "val").glob("shard-*.parquet")
    batch = {k: v[:16] for k, v in collate(read_shard(str(val), list(INPUT_KEYS))).items()}
    with torch.no_grad():
        got, want = logged(batch), checkpoints.load(student.checkpoint)(batch)
    for name in ("logits", "mean", "log_std"):
        torch.testing.assert_close(getattr(got, name), getattr(want, name), atol=1e-5, rtol=0)


@pytest.mark.last
def test_rerun_adds_no_runs_and_k_plus_one_adds_one_teacher_run(tiny_study, mlflow_server):
    done = tiny_study.done
    client = MlflowClient(tracking_uri=mlflow_server)

    def count(stage=None):
        where = f"tags.stage = '{stage}'" if stage else ""
        return len(client.search_runs([done["experiment_id"]], where, max_results=1000))

    runs, teachers = count(), count("teacher")
    again = run(load(tiny_study.overrides))
    models = (*again["teachers"], *again["baselines"], *again["students"])
    assert all(t.reused for t in models)
    assert all(t["reused"] for t in again["targets"].values())
    assert again["results"] == done["results"]
    assert again["run_id"] == done["run_id"] and count() == runs  # the same parent, no new run
    assert [t.run_id for t in again["teachers"]] == [t.run_id for t in done["teachers"]]

    # a second draw of the val rows: the same world drawn with another seed, read by the same
    # models (nothing trained, no training run added), scored under its own metric names
    second = run(load([*tiny_study.overrides, "eval.val_seed=1"]))
    assert all(t.reused for t in (*second["teachers"], *second["baselines"], *second["students"]))
    assert count("teacher") == teachers
    a, b = done["results"]["teacher#0"], second["results"]["teacher#0"]
    assert a["minADE"] != b["minADE"] and a["rel-FLOPs"] == b["rel-FLOPs"]
    logged = client.get_run(done["teachers"][0].run_id).data.metrics
    assert logged["val/minADE"] == pytest.approx(a["minADE"])
    assert logged["val-seed1/minADE"] == pytest.approx(b["minADE"])
    out = Path(load(tiny_study.base).output)
    assert (out / "results-val-seed1" / "results.md").exists() and (out / "results").is_dir()

    # the study's tau-4 student is the main student of a run at tau 4: reused, under the name
    # this run gives it (its figure and MLflow runs look it up by that name)
    at4 = run(load([*tiny_study.base, "ensemble.tau=4"]))
    (student,) = at4["students"]
    ablation = next(s for s in done["students"] if s.name == "student-tau=4#0")
    assert student.reused and student.name == "student-K=2#0" and student.key == ablation.key
    scored = at4["results"]["student-K=2#0"]["minADE"]
    assert scored == pytest.approx(done["results"]["student-tau=4#0"]["minADE"])

    # a heterogeneous K=3: the two tiny 8-mode teachers again, and a hybrid one of 2 heads of 4
    # modes over one encoder; without the study: one student, one baseline
    more = run(load([*tiny_study.base, "K=3", "teachers=[tiny:8*2,tiny:4x2]"]))
    assert [t.reused for t in more["teachers"]] == [True, True, False]
    assert [t.key for t in more["teachers"][:2]] == [t.key for t in done["teachers"]]
    assert more["baselines"][0].reused  # the baseline does not depend on K
    assert not more["targets"]["student-K=3#0"]["reused"]  # a new teacher set: new targets
    res = more["results"]
    mixed = "ensemble-K=3-2xtiny:8+1xtiny:4x2"
    assert f"{mixed}#0" in res and "ensemble-K=2-2xtiny:8#0" in res  # one subset per size
    # 8 + 8 + 2 x 4 modes aggregated to 6; the heads share one encoder, so the hybrid costs
    # about one 8-mode teacher, not two 4-mode ones (which would be ~1.8)
    assert 0.9 < res["teacher#2"]["rel-FLOPs"] < 1.5
    assert res[f"{mixed}#0"]["rel-FLOPs"] == pytest.approx(2 + res["teacher#2"]["rel-FLOPs"])
    assert math.isfinite(res["student-K=3#0"]["minADE"])
    # the hybrid's heads, trained on their own bootstrap resamples, predict apart
    hybrid = checkpoints.load(more["teachers"][2].checkpoint)
    (val,) = Path(data_dir(load(tiny_study.base)), "val").glob("shard-*.parquet")
    batch = {k: v[:16] for k, v in collate(read_shard(str(val), list(INPUT_KEYS))).items()}
    with torch.no_grad():
        a, b = hybrid.heads(hybrid(batch))
    assert a.num_modes == b.num_modes == 4 and (a.mean - b.mean).abs().mean() > 0.01
    assert count("teacher") == teachers + 1  # reused teachers are referenced, not copied
    used = json.loads(client.get_run(more["run_id"]).data.tags["runs"])
    assert used["teacher#0"] == done["teachers"][0].run_id
    runs = children(client, more)
    assert set(runs) >= {"teacher#2", "student-K=3#0", mixed}
    assert "teacher#0" not in runs
    assert runs["teacher#2"].data.params["model"] == "tiny(num_modes=4, ensemble_heads=2)"
    assert runs[mixed].data.params["model"] == "2xtiny:8+1xtiny:4x2"


def test_worker_death_restores_from_last_checkpoint(tmp_path):
    """One slot: both teachers train in one worker group, and the second one's worker dies in
    its last epoch. The retry resumes that model at that epoch, and the first keeps its model."""
    cfg = load(
        [
            "K=2",
            "preset=tiny",
            "train.epochs=2",
            "train.max_parallel=1",
            "train.inject_failure_epoch=1",
            f"output={tmp_path}",
            f"mlflow.tracking_uri=sqlite:///{tmp_path}/m.db",
        ]
    )
    manifest = prepare(cfg, data_dir(cfg))
    tracker = Tracker(cfg.mlflow.tracking_uri, "failure", "t", {}, {})
    teachers, _ = train_teachers(cfg, manifest, tracker)
    assert list(Path(cfg.output, "ray").glob("injected-failure-*"))  # the worker did die
    assert len({t.checkpoint for t in teachers}) == 2
    for teacher in teachers:
        assert teacher.metrics["epoch"] == 1 and (Path(teacher.checkpoint) / "model.pt").is_file()
        steps = [m.step for m in tracker.client.get_metric_history(teacher.run_id, "train_loss")]
        assert steps == [0, 1]  # every epoch ran once: the retry resumed at the failed one
        assert tracker.client.get_run(teacher.run_id).info.status == "FINISHED"
    first = torch.load(Path(teachers[0].checkpoint) / "model.pt", weights_only=True)
    second = torch.load(Path(teachers[1].checkpoint) / "model.pt", weights_only=True)
    assert any(not torch.equal(first[k], second[k]) for k in first)  # two models, not one
    # our trainers start no Ray Data actor (their workers read the shards from storage) and no
    # placement-group cleaner (the driver owns the controllers)
    classes = {a.class_name for a in list_actors(limit=10_000)}
    assert "RayTrainWorker" in classes
    assert not classes & {"DatasetManager", "PlacementGroupCleaner"}


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("K=0", "K"),
        ("seeds=[1]", "K"),  # K=2 teachers but one seed
        ("no_such_key=1", "no_such_key"),
        ("ensemble.num_modes=65", "ensemble.num_modes"),  # > K * N_T = 2 * 16
        ("distill.form=one_to_one", "distill.form"),  # N_S = 6 != M_T = 8 below
        ("output=s3://motion-distill-test/run", "mlflow.tracking_uri"),  # where would runs go?
        # no network here: the bucket does not answer
        ("output=s3://motion-distill-test/run mlflow.tracking_uri=sqlite:///unused.db", "output"),
    ],
)
def test_bad_config_exits_2_before_ray_starts(override, key, tmp_path):
    extra = ["ensemble.num_modes=8"] if "one_to_one" in override else []
    output = [] if override.startswith("output=") else [f"output={tmp_path}"]
    args = [*output, *override.split(), *extra]
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}  # no default
    proc = subprocess.run(
        [sys.executable, "-m", "orchestration.run", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0], proc.stderr
    assert not any(tmp_path.iterdir())  # nothing written, no Ray session started
