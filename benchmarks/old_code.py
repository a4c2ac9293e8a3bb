"""The "before" side of an old-vs-new benchmark: a module's source at a pinned commit, from git."""

from __future__ import annotations

import subprocess
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def module_at(commit: str, path: str) -> types.ModuleType | None:
    """The module at `path` (e.g. `models/aggregate.py`) as it was at `commit`, executed with
    today's imports; None outside a git checkout that has the commit."""
    try:
        source = subprocess.run(
            ["git", "show", f"{commit}:{path}"],
            cwd=ROOT, capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    module = types.ModuleType(f"{Path(path).stem}_{commit[:7]}")
    exec(compile(source, f"{path}@{commit[:7]}", "exec"), module.__dict__)
    return module
