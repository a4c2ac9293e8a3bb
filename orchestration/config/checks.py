"""The checks that types cannot make: ranges, names and how the sections fit together; each
failure is one `ConfigError` line that starts with the key."""

from __future__ import annotations

from orchestration.config.grammar import check, parse_mapping
from orchestration.config.sections import (
    DATASETS,
    DISTILL_FORMS,
    ENSEMBLE_METHODS,
    ETH_UCY_SCENES,
    REFINES,
    SELECTS,
    VARIANCES,
    Config,
    ExportConfig,
    ExportSettings,
)


def validate(cfg: Config) -> Config:
    """Checks values that types cannot: ranges, names, consistency. Returns `cfg`."""
    d = cfg.data
    check(cfg.K >= 1, "K", f"must be >= 1, got {cfg.K}")
    check(d.name in DATASETS, "data.name", f"must be one of {', '.join(DATASETS)}, got {d.name!r}")
    check(d.history_steps >= 2, "data.history_steps", f"must be >= 2, got {d.history_steps}")
    check(d.future_steps >= 1, "data.future_steps", f"must be >= 1, got {d.future_steps}")
    check(d.dt > 0, "data.dt", f"must be > 0, got {d.dt}")
    # At least one slot each: Parquet cannot round-trip zero-size tensor columns, so datasets
    # without a map or lights keep one all-invalid slot.
    for name in ("max_agents", "max_polylines", "max_lights"):
        check(getattr(d, name) >= 1, f"data.{name}", f"must be >= 1, got {getattr(d, name)}")
    check(
        d.points_per_polyline >= 2,
        "data.points_per_polyline",
        f"must be >= 2, got {d.points_per_polyline}",
    )
    check(d.max_targets >= 1, "data.max_targets", f"must be >= 1, got {d.max_targets}")
    check(d.shard_size >= 1, "data.shard_size", f"must be >= 1, got {d.shard_size}")
    check(d.num_scenes >= 2, "data.num_scenes", f"must be >= 2, got {d.num_scenes}")
    check(0 < d.val_fraction < 1, "data.val_fraction", f"must be in (0, 1), got {d.val_fraction}")
    check(
        d.on_error in ("raise", "skip"),
        "data.on_error",
        f"must be raise or skip, got {d.on_error!r}",
    )
    check(
        d.scene in ETH_UCY_SCENES,
        "data.scene",
        f"must be one of {', '.join(ETH_UCY_SCENES)}, got {d.scene!r}",
    )
    check(d.name == "synthetic" or bool(d.root), "data.root", f"required for data={d.name}")
    check(
        d.split.replace("_", "").replace("-", "").isalnum(),
        "data.split",
        f"must be a plain folder name (letters, digits, _ or -), got {d.split!r}",
    )
    check(d.map_spacing > 0, "data.map_spacing", f"must be > 0, got {d.map_spacing}")
    check(0 <= d.oversample <= 1, "data.oversample", f"must be in [0, 1], got {d.oversample}")
    _check_pipeline(cfg)
    if isinstance(cfg, ExportConfig):
        _check_export(cfg.export)
    return cfg


def _check_pipeline(cfg: Config) -> None:
    """Training, ensemble, distillation and evaluation settings, and how they fit together."""
    t, e, s, ev = cfg.train, cfg.ensemble, cfg.distill, cfg.eval
    check(
        not cfg.seeds or len(cfg.seeds) >= cfg.K,
        "K",
        f"K={cfg.K} teachers but only {len(cfg.seeds)} seeds in seeds={cfg.seeds}",
    )
    check(len(set(cfg.teacher_seeds())) == cfg.K, "seeds", "teacher seeds must be distinct")
    models = cfg.teacher_models()
    check(
        len(models) == cfg.K,
        "teachers",
        f"{len(models)} teachers in teachers={cfg.teachers} but K={cfg.K}",
    )
    for key in ("epochs", "batch_size", "val_examples", "num_workers", "torch_threads"):
        check(getattr(t, key) >= 1, f"train.{key}", f"must be >= 1, got {getattr(t, key)}")
    check(t.student_epochs >= 0, "train.student_epochs", f"must be >= 0, got {t.student_epochs}")
    check(t.lr > 0, "train.lr", f"must be > 0, got {t.lr}")
    check(t.teacher_lr >= 0, "train.teacher_lr", f"must be >= 0, got {t.teacher_lr}")
    check(0 <= t.mirror <= 1, "train.mirror", f"must be in [0, 1], got {t.mirror}")
    check(0 <= t.rotate <= 1, "train.rotate", f"must be in [0, 1], got {t.rotate}")
    check(t.warmup_steps >= 0, "train.warmup_steps", f"must be >= 0, got {t.warmup_steps}")
    check(t.weight_decay >= 0, "train.weight_decay", f"must be >= 0, got {t.weight_decay}")
    check(t.grad_clip > 0, "train.grad_clip", f"must be > 0, got {t.grad_clip}")
    check(t.cpus_per_worker > 0, "train.cpus_per_worker", f"must be > 0, got {t.cpus_per_worker}")
    check(t.max_failures >= 0, "train.max_failures", f"must be >= 0, got {t.max_failures}")
    check(t.max_parallel >= 0, "train.max_parallel", f"must be >= 0, got {t.max_parallel}")
    check(e.tau > 0, "ensemble.tau", f"must be > 0, got {e.tau}")
    check(
        not e.weights or len(e.weights) == cfg.K,
        "ensemble.weights",
        f"need K={cfg.K} weights, got {len(e.weights)}",
    )
    check(
        all(w >= 0 for w in e.weights) and (not e.weights or sum(e.weights) > 0),
        "ensemble.weights",
        f"must be non-negative and not all 0, got {e.weights}",
    )
    n_all = sum(m.output_modes for m in models)
    check(
        1 <= e.num_modes <= n_all,
        "ensemble.num_modes",
        f"M_T={e.num_modes} must be in [1, {n_all}] (the K teachers' modes)",
    )
    check(
        e.method in ENSEMBLE_METHODS,
        "ensemble.method",
        f"must be one of {', '.join(ENSEMBLE_METHODS)}, got {e.method!r}",
    )
    check(e.threshold > 0, "ensemble.threshold", f"must be > 0, got {e.threshold}")
    check(e.iterations >= 0, "ensemble.iterations", f"must be >= 0, got {e.iterations}")
    for key, value, allowed in (
        ("refine", e.refine, REFINES),
        ("variance", e.variance, VARIANCES),
        ("select", e.select, SELECTS),
    ):
        check(
            value in allowed,
            f"ensemble.{key}",
            f"must be one of {', '.join(allowed)}, got {value!r}",
        )
    for sec, name in ((e, "ensemble"), (ev, "eval")):
        check(sec.actors >= 1, f"{name}.actors", f"must be >= 1, got {sec.actors}")
        check(
            sec.cpus_per_actor > 0,
            f"{name}.cpus_per_actor",
            f"must be > 0, got {sec.cpus_per_actor}",
        )
        check(sec.batch_size >= 1, f"{name}.batch_size", f"must be >= 1, got {sec.batch_size}")
    check(
        s.form in DISTILL_FORMS,
        "distill.form",
        f"must be one of {', '.join(DISTILL_FORMS)}, got {s.form!r}",
    )
    check(
        s.form != "one_to_one" or cfg.student.num_modes == e.num_modes,
        "distill.form",
        f"one_to_one needs student.num_modes (N_S={cfg.student.num_modes}) == "
        f"ensemble.num_modes (M_T={e.num_modes})",
    )
    check(s.w_gt >= 0, "distill.w_gt", f"must be >= 0, got {s.w_gt}")
    check(s.w_var >= 0, "distill.w_var", f"must be >= 0, got {s.w_var}")
    check(s.num_samples >= 1, "distill.num_samples", f"must be >= 1, got {s.num_samples}")
    check(ev.tau > 0, "eval.tau", f"must be > 0, got {ev.tau}")
    check(
        ev.select in SELECTS,
        "eval.select",
        f"must be one of {', '.join(SELECTS)}, got {ev.select!r}",
    )
    check(
        cfg.student.ensemble_heads == 1,
        "student.ensemble_heads",
        f"must be 1 (multi-head models are teachers; the student and baseline are distilled "
        f"or trained as one head), got {cfg.student.ensemble_heads}",
    )
    smallest = min(cfg.model.num_modes, cfg.student.num_modes)
    check(
        1 <= ev.num_modes <= smallest,
        "eval.num_modes",
        f"must be in [1, {smallest}] (the fewest modes a scored model has), got {ev.num_modes}",
    )
    check(
        ev.iterations >= -1,
        "eval.iterations",
        f"must be >= 0 (or -1: ensemble.iterations), got {ev.iterations}",
    )
    check(ev.best_of >= 0, "eval.best_of", f"must be >= 0, got {ev.best_of}")
    check(ev.val_seed >= -1, "eval.val_seed", f"must be >= 0 (or -1: off), got {ev.val_seed}")
    check(
        ev.val_seed == -1 or cfg.data.name == "synthetic",
        "eval.val_seed",
        f"draws the synthetic world again; data={cfg.data.name} has its own splits",
    )
    check(ev.figures >= 0, "eval.figures", f"must be >= 0, got {ev.figures}")
    check(
        ev.split.replace("_", "").isalnum(), "eval.split", f"must be a split name, got {ev.split!r}"
    )
    _check_study(cfg)


def _check_study(cfg: Config) -> None:
    """The scaling study's sizes and the ablations' values."""
    sc, n_all = cfg.scaling, sum(m.output_modes for m in cfg.teacher_models())
    for key, sizes in (("scaling.sizes", sc.sizes), ("distill.from_sizes", cfg.distill.from_sizes)):
        check(
            all(1 <= k <= cfg.K for k in sizes),
            key,
            f"sizes must be in [1, K={cfg.K}], got {sizes}",
        )
    check(
        bool(sc.scenes) and set(sc.scenes) <= set(ETH_UCY_SCENES),
        "scaling.scenes",
        f"must be among {', '.join(ETH_UCY_SCENES)}, got {sc.scenes}",
    )
    check(sc.subsets >= 1, "scaling.subsets", f"must be >= 1, got {sc.subsets}")
    check(sc.seeds >= 1, "scaling.seeds", f"must be >= 1, got {sc.seeds}")
    check(all(t > 0 for t in sc.taus), "scaling.taus", f"must be > 0, got {sc.taus}")
    check(all(w >= 0 for w in sc.w_vars), "scaling.w_vars", f"must be >= 0, got {sc.w_vars}")
    check(
        all(t > 0 for t in sc.thresholds), "scaling.thresholds", f"must be > 0, got {sc.thresholds}"
    )
    check(
        all(i >= 0 for i in sc.iterations),
        "scaling.iterations",
        f"must be >= 0, got {sc.iterations}",
    )
    for key, values, allowed in (
        ("refines", sc.refines, REFINES),
        ("variances", sc.variances, VARIANCES),
        ("selects", sc.selects, SELECTS),
    ):
        check(
            set(values) <= set(allowed),
            f"scaling.{key}",
            f"must be among {', '.join(allowed)}, got {values}",
        )
    for text in sc.mappings:
        m_t, n_s, one = parse_mapping(text)
        too_many = f"{text!r}: M_T={m_t} > the K teachers' {n_all} modes"
        check(m_t <= n_all, "scaling.mappings", too_many)
        check(not one or m_t == n_s, "scaling.mappings", f"{text!r}: 1:1 needs M_T == N_S")
        check(
            n_s >= cfg.eval.num_modes,
            "scaling.mappings",
            f"{text!r}: N_S={n_s} < eval.num_modes={cfg.eval.num_modes}",
        )


def _check_export(x: ExportSettings) -> None:
    check(x.tolerance >= 0, "export.tolerance", f"must be >= 0, got {x.tolerance}")
    check(
        bool(x.batch_sizes) and all(b >= 1 for b in x.batch_sizes),
        "export.batch_sizes",
        f"must be >= 1 (at least one), got {x.batch_sizes}",
    )
    check(x.warmup >= 0, "export.warmup", f"must be >= 0, got {x.warmup}")
    check(x.repeats >= 1, "export.repeats", f"must be >= 1, got {x.repeats}")
