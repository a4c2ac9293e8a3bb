"""Config: presets compose, bad keys and values fail with one line naming the key, exit 2."""

import subprocess
import sys
from dataclasses import asdict, replace

import pytest

from models.presets import PRESETS
from orchestration.config import DATA_PRESETS, ConfigError, data_fingerprint, fingerprint, load
from orchestration.runtime.train_queues import Trained
from orchestration.stages.ensemble import _COLUMNS, _NOT_RESULT, ensemble_key
from orchestration.stages.jobs import train_key


def test_defaults_and_presets_compose():
    cfg = load([])
    assert (cfg.data.name, cfg.model.num_modes, cfg.student.num_modes) == ("synthetic", 16, 6)
    cfg = load(["K=20", "model=paper_teacher", "data=av2", "data.root=/raw/av2"])
    assert cfg.K == 20
    assert (cfg.model.d_model, cfg.model.num_encoder_layers, cfg.model.num_decoder_layers) == (
        256,
        2,
        8,
    )
    assert cfg.model.num_modes == 64
    assert (cfg.data.history_steps, cfg.data.future_steps) == (50, 60)
    assert cfg.data.sizes().history == 50


@pytest.mark.parametrize("name", list(DATA_PRESETS))
def test_every_data_preset_is_valid(name):
    cfg = load([f"data={name}", "data.root=/somewhere"])
    assert cfg.data.name == name


def test_oversampling_is_the_papers_for_womd_and_synthetic_off_for_the_others_and_not_prepared():
    rates = {name: load([f"data={name}", "data.root=/r"]).data.oversample for name in DATA_PRESETS}
    assert rates == {"synthetic": 0.05, "womd": 0.05, "av2": 0.0, "eth_ucy": 0.0}
    # the prepared examples do not depend on it: another rate reuses them
    keys = {data_fingerprint(load([f"data.oversample={r}"]).data) for r in (0, 0.05, 1)}
    assert len(keys) == 1
    assert data_fingerprint(load(["data.num_scenes=50"]).data) not in keys


def test_a_heterogeneous_ensemble_is_presets_with_counts_and_mode_counts():
    cfg = load(["K=3", "teachers=[cpu_teacher*2,student:16]", "ensemble.weights=[1,1,2]"])
    assert cfg.teacher_models() == [PRESETS["cpu_teacher"]] * 2 + [
        replace(PRESETS["student"], num_modes=16)
    ]
    assert cfg.teacher_labels() == ["cpu_teacher", "cpu_teacher", "student:16"]
    assert load(["K=3"]).teacher_models() == [load([]).model] * 3  # no list: K copies of model
    with pytest.raises(ConfigError, match=r"^ensemble\.weights: "):  # one w_k per member
        load(["K=3", "teachers=[cpu_teacher*2,student:16]", "ensemble.weights=[1,1]"])


def test_multi_head_teachers_from_the_model_or_an_entry():
    cfg = load(["K=2", "teachers=[tiny:8x2,cpu_teacher:x4]", "ensemble.num_modes=64"])
    first, second = cfg.teacher_models()
    assert (first.num_modes, first.ensemble_heads, first.output_modes) == (8, 2, 16)
    assert (second.num_modes, second.ensemble_heads) == (PRESETS["cpu_teacher"].num_modes, 4)
    assert cfg.teacher_labels() == ["tiny:8x2", "cpu_teacher:x4"]
    assert load(["model.ensemble_heads=4"]).teacher_models()[0].ensemble_heads == 4
    # M_T may use every head's modes: 2 teachers x 4 heads x 16 modes, and no more
    load(["model.ensemble_heads=4", "ensemble.num_modes=128"])
    with pytest.raises(ConfigError, match=r"^ensemble\.num_modes: "):
        load(["model.ensemble_heads=4", "ensemble.num_modes=129"])


def test_heads_bootstrap_and_mirroring_enter_a_models_key_only_where_they_change_it():
    def key(*overrides: str) -> str:
        cfg = load(list(overrides))
        return train_key(cfg, "teacher", "data", cfg.teacher_models()[0], 0)

    single = key()
    assert key("train.bootstrap=false") == single  # one head: nothing to resample
    multi = key("model.ensemble_heads=4")
    assert multi != single
    assert key("model.ensemble_heads=4", "train.bootstrap=false") not in (single, multi)
    assert key("train.mirror=0.5") not in (single, multi)  # mirrored examples: another model
    with pytest.raises(ConfigError, match=r"^train\.mirror: must be in \[0, 1\]"):
        load(["train.mirror=1.5"])


def test_students_train_their_own_epochs_and_a_model_keeps_its_key_whichever_field_sets_them():
    cfg = load([])
    roles = ("teacher", "student", "baseline")
    assert [cfg.train.epochs_of(r) for r in roles] == [cfg.train.epochs, 3, 3]
    assert cfg.train.epochs > 3  # the default run gives its teachers the longer schedule
    assert [load(["train.student_epochs=0"]).train.epochs_of(r) for r in roles] == [4, 4, 4]
    for preset in ("tiny", "study", "study_eth_ucy"):  # one schedule for every model there
        t = load([f"preset={preset}"]).train
        assert t.epochs_of("student") == t.epochs_of("teacher") == t.epochs
        assert t.lr_of("student") == t.lr_of("teacher") == t.lr
    slow = load(["train.teacher_lr=1e-3"]).train  # teachers alone at their own rate
    assert [slow.lr_of(r) for r in roles] == [1e-3, cfg.train.lr, cfg.train.lr]
    # the default: teachers at their own rate, the shorter students at `lr`
    assert [cfg.train.lr_of(r) for r in roles] == [cfg.train.teacher_lr, cfg.train.lr, cfg.train.lr]
    assert cfg.train.teacher_lr < cfg.train.lr

    def key(role: str, *overrides: str) -> str:
        c = load(list(overrides))
        return train_key(c, role, "data", c.student, 0)

    # a 3-epoch baseline is the same model whether it got its epochs from `epochs` or not
    assert key("baseline") == key("baseline", "train.epochs=3", "train.student_epochs=0")
    assert key("baseline") != key("baseline", "train.student_epochs=4")
    assert key("teacher") == key("teacher", "train.student_epochs=5")  # not a teacher's
    # the rate likewise: a teacher at 3e-3 is the same model whichever field set it
    assert key("teacher") == key("teacher", "train.lr=3e-3", "train.teacher_lr=0")
    assert key("teacher") == key("teacher", "train.lr=1e-3")  # the students' rate is not its
    assert key("teacher") != key("teacher", "train.teacher_lr=4e-3")
    assert key("baseline") == key("baseline", "train.teacher_lr=4e-3")  # not a baseline's


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_model_preset_is_valid(name):
    assert load([f"model={name}", f"student={name}"]).model == PRESETS[name]


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("foo=1", "foo"),
        ("+foo=1", "foo"),
        ("data.bogus=3", "data.bogus"),
        ("K=abc", "K"),
        ("K=1.5", "K"),
        ("K=0", "K"),
        ("data=nope", "data"),
        ("model=huge", "model"),
        ("model.d_model=x", "model.d_model"),
        ("model.num_heads=3", "model.num_heads"),
        ("student.num_modes=0", "student.num_modes"),
        ("data.num_scenes=1", "data.num_scenes"),
        ("data.val_fraction=1.0", "data.val_fraction"),
        ("data.on_error=ignore", "data.on_error"),
        ("data.dt=-0.1", "data.dt"),
        ("data.oversample=1.5", "data.oversample"),
        ("teachers=[tiny]", "teachers"),  # 1 teacher for K=2
        ("teachers=[nope*2]", "teachers"),
        ("teachers=[tiny:0*2]", "teachers"),
        ("teachers=[tiny*two]", "teachers"),
        ("teachers=[tiny:8x0*2]", "teachers"),
        ("teachers=[tiny:xx*2]", "teachers"),
        ("teachers=[tiny:8x*2]", "teachers"),
        ("model.ensemble_heads=0", "model.ensemble_heads"),
        ("student.ensemble_heads=2", "student.ensemble_heads"),  # heads are for teachers
        ("data=av2", "data.root"),
        ("scaling.sizes=[5]", "scaling.sizes"),  # > K=4
        ("distill.from_sizes=[0]", "distill.from_sizes"),
        ("scaling.subsets=0", "scaling.subsets"),
        ("scaling.seeds=0", "scaling.seeds"),
        ("scaling.taus=[0]", "scaling.taus"),
        ("scaling.w_vars=[-1]", "scaling.w_vars"),
        ("scaling.mappings=[6-6]", "scaling.mappings"),
        ("scaling.mappings=[6/16/1:1]", "scaling.mappings"),  # 1:1 needs M_T == N_S
        ("scaling.mappings=[65/6]", "scaling.mappings"),  # > K * N_T = 32
        ("scaling.mappings=[6/4]", "scaling.mappings"),  # fewer modes than eval reads
        ("scaling.thresholds=[0]", "scaling.thresholds"),
        ("scaling.iterations=[-1]", "scaling.iterations"),
        ("scaling.refines=[hard]", "scaling.refines"),
        ("ensemble.refine=soft", "ensemble.refine"),
        ("ensemble.select=nms", "ensemble.select"),
        ("eval.select=top", "eval.select"),
        ("scaling.selects=[cover,best]", "scaling.selects"),
        ("ensemble.variance=both", "ensemble.variance"),
        ("train.warmup_steps=-1", "train.warmup_steps"),
        ("train.student_epochs=-1", "train.student_epochs"),
        ("train.teacher_lr=-1", "train.teacher_lr"),
        ("eval.best_of=-1", "eval.best_of"),
        ("eval.val_seed=-2", "eval.val_seed"),
        ("eval.iterations=-2", "eval.iterations"),
        ("data=av2 data.root=/raw eval.val_seed=3", "eval.val_seed"),  # real data: own splits
        ("eval.split=a/b", "eval.split"),
    ],
)
def test_bad_config_names_the_key(override, key):
    with pytest.raises(ConfigError) as err:
        load(override.split())
    msg = str(err.value)
    assert "\n" not in msg
    assert key in msg


def test_cli_exits_2_with_one_line_before_any_work(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "orchestration.prepare", "data.num_scenes=0", f"output={tmp_path}"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "data.num_scenes" in lines[0]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("job", ["run", "loo", "export", "prepare"])
def test_a_job_refuses_a_bad_key_before_it_imports_torch_ray_or_mlflow(job):
    # those imports take ~10 s here: a typo is answered in a second
    code = (
        "import runpy, sys\n"
        f"sys.argv = ['{job}', 'no_such_key=1']\n"
        "try:\n"
        f"    runpy.run_module('orchestration.{job}', run_name='__main__')\n"
        "except SystemExit as exit:\n"
        "    heavy = [m for m in ('torch', 'ray', 'mlflow') if m in sys.modules]\n"
        "    print(exit.code, heavy)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.stdout.split() == ["2", "[]"], proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no_such_key" in lines[0], proc.stderr


def test_target_keys_change_with_the_picks_and_keep_their_old_value_for_the_cover():
    teachers = [Trained("teacher#0", "k0", "/nowhere", {}, "run0")]
    cover, facility = (load([f"ensemble.select={s}"]).ensemble for s in ("cover", "facility"))
    assert ensemble_key(cover, teachers) != ensemble_key(facility, teachers)
    # the cover's key is the one of before `select` existed: the settings without it
    before = {k: v for k, v in asdict(cover).items() if k not in _NOT_RESULT and k != "select"}
    want = fingerprint({"teachers": ["k0"], "ensemble": before, "columns": _COLUMNS})
    assert ensemble_key(cover, teachers) == want
