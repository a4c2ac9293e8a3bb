"""One live display of a run: the stage, and per model its epoch, steps, train loss, val minADE,
elapsed time and ETA.

Training workers report to a small Ray actor (the board) through a `Progress` handle that
travels in their `TrainJob`; the driver polls the board and draws. On a terminal the display is
a block redrawn in place (other output goes above it); otherwise it prints plain lines: events
(a stage or a model starts or ends) at once, and every running model's line every `interval`
seconds, so a log file shows how far a run is.

    with Display() as display:
        with display.stage("2/5 teachers"):
            ...  # trainers.py: display.running(name), display.reporter(name), display.done(...)
"""

from __future__ import annotations

import math
import shutil
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, TextIO

import ray

from orchestration.runtime import interrupt

_CLEAR_BLOCK = "\x1b[{n}F\x1b[J"  # cursor up n lines to their start, clear to the end
_current: Display | None = None


class _Board:
    """The Ray actor holding the workers' latest reports, by model name."""

    def __init__(self) -> None:
        self._rows: dict[str, dict[str, Any]] = {}

    def put(self, name: str, fields: dict[str, Any]) -> None:
        self._rows.setdefault(name, {}).update(fields)

    def rows(self) -> dict[str, dict[str, Any]]:
        return self._rows


@dataclass
class Progress:
    """A training run's reporter (picklable: it travels to the Ray Train worker).

    Only rank 0 reports, at most every `every` seconds, without waiting for the board.
    With no board it reports nothing.
    """

    board: Any = None
    name: str = ""
    every: float = 2.0
    _per_epoch: int = field(default=1, repr=False)
    _epochs: int = field(default=1, repr=False)
    _last: float = field(default=0.0, repr=False)
    _on: bool = field(default=False, repr=False)

    def start(self, total_steps: int, epochs: int, first_epoch: int, rank: int) -> None:
        """Called once per attempt, before the first step (`first_epoch` > 0 after a restore);
        only `rank` 0 reports."""
        self._on = self.board is not None and rank == 0
        self._per_epoch, self._epochs = max(1, total_steps // max(epochs, 1)), epochs
        first = first_epoch * self._per_epoch
        t = time.time()
        # a queued model starts when the one before it in its worker group ends
        begun = {"started": t} if first_epoch == 0 else {}
        self._send(
            state="running",
            total=total_steps,
            epochs=epochs,
            epoch=first_epoch,
            step=first,
            s0=first,
            t0=t,
            **begun,
        )

    def step(self, epoch: int, steps: int, loss: float) -> None:
        """After `steps` optimizer steps of `epoch` (0-based); `loss`: the epoch's running mean."""
        now = time.monotonic()
        if self._on and now - self._last >= self.every:
            self._last = now
            self._send(epoch=epoch, step=epoch * self._per_epoch + steps, loss=loss)

    def epoch(self, epoch: int, metrics: dict[str, float]) -> None:
        """After `epoch`'s validation: its `train_loss` and `val_minADE`."""
        val = metrics.get("val_minADE", math.nan)
        step = (epoch + 1) * self._per_epoch
        # the last epoch: trained (the driver marks it done once its checkpoint is recorded)
        ended = {"state": "trained", "ended": time.time()} if epoch + 1 >= self._epochs else {}
        self._send(epoch=epoch + 1, step=step, loss=metrics["train_loss"], val_minADE=val, **ended)

    def _send(self, **fields: Any) -> None:
        if self._on:  # fire and forget: training never waits for the display
            self.board.put.remote(self.name, {**fields, "t": time.time()})


def clock(seconds: float) -> str:
    """`65` -> `1:05`, `3725` -> `1:02:05`."""
    s = int(max(seconds, 0))
    h, m = divmod(s // 60, 60)
    return f"{h}:{m:02d}:{s % 60:02d}" if h else f"{m}:{s % 60:02d}"


def model_line(name: str, row: dict[str, Any], now: float) -> str:
    """One model's state as a person reads it (`now`: time.time())."""
    state = row.get("state", "queued")
    parts = [f"{name:<24}"]
    if state in ("queued", "reused"):
        return "  ".join([*parts, state])
    if state == "running" and "total" in row:
        epoch = min(row["epoch"] + 1, row["epochs"])
        parts += [f"epoch {epoch}/{row['epochs']}", f"step {row['step']}/{row['total']}"]
    else:
        parts.append(state)
    if "loss" in row:
        parts.append(f"loss {row['loss']:.3f}")
    if math.isfinite(row.get("val_minADE", math.nan)):
        parts.append(f"val minADE {row['val_minADE']:.3f}")
    if "started" in row:
        parts.append(clock(row.get("ended", now) - row["started"]))
    if state == "running" and row.get("step", 0) > row.get("s0", 0):
        rate = (row["step"] - row["s0"]) / max(row["t"] - row["t0"], 1e-9)
        parts.append(f"ETA {clock((row['total'] - row['step']) / rate - (now - row['t']))}")
    return "  ".join(parts)


class Display:
    """The run's display (see the module docstring); a context manager, one per run."""

    def __init__(self, out: TextIO | None = None, interval: float = 20.0) -> None:
        self.out = out or sys.stdout
        self.tty = self.out.isatty()
        self.interval = interval
        self._lock = threading.RLock()
        self._rows: dict[str, dict[str, Any]] = {}
        self._stage = ""
        self._stage_t0 = 0.0
        self.finished: list[str] = []  # the stages done, in order
        self._board: Any = None
        self._board_lock = threading.Lock()  # apart from `_lock`: making the board calls Ray
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._drawn = 0
        self._last_plain = 0.0
        self._pending = ""
        self._saved: TextIO | None = None  # sys.stdout while ours stands in

    # -- lifecycle -------------------------------------------------------------------------
    def __enter__(self) -> Display:
        global _current
        _current = self
        interrupt.at("", self.finished)
        if self.tty:  # other prints go above the block
            self._saved, sys.stdout = sys.stdout, _Above(self)  # type: ignore[assignment]
        self._thread = threading.Thread(target=self._loop, name="progress", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, kind: object, exc: BaseException | None, tb: object) -> None:
        global _current
        self._stop.set()
        stopped = interrupt.stopped(exc) is not None
        if self._thread is not None and not stopped:  # a stop does not wait on the board
            self._thread.join(timeout=5)
        with self._lock:
            self._erase()
            if self._saved is not None:
                sys.stdout = self._saved
        _current = None

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """A stage: its start, its models (registered by the trainers) and how long it took."""
        interrupt.at(name, self.finished)  # before its first line: a stop's line says where
        with self._lock:
            self._stage, self._stage_t0, self._rows = name, time.monotonic(), {}
            self._last_plain = self._stage_t0
            self.note(f"[{name}] ...")
        ended = "failed after"
        try:
            yield
            ended = "done in"
            self.finished.append(name)
            interrupt.at("", self.finished)
        except KeyboardInterrupt as err:
            if interrupt.stopped(err) is not None:
                ended = "stopped after"
            raise
        finally:
            with self._lock:
                now, took = time.time(), clock(time.monotonic() - self._stage_t0)
                # on a terminal the block's last state stays on screen, as plain lines
                final = [f"  {model_line(m, r, now)}" for m, r in self._rows.items()]
                self._stage, self._rows = "", {}
                for line in final if self.tty else []:
                    self.note(line)
                self.note(f"[{name}] {ended} {took}")

    # -- what the trainers tell it -----------------------------------------------------------
    def queued(self, name: str) -> None:
        with self._lock:
            self._rows[name] = {"state": "queued"}

    def reused(self, name: str) -> None:
        with self._lock:
            self._rows[name] = {"state": "reused"}
            self._event(name)

    def running(self, name: str) -> None:
        with self._lock:
            self._rows[name] = {"state": "running", "started": time.time()}
            self._event(name, f"{name:<24}  started")

    def done(self, name: str, metrics: dict[str, float], failed: bool = False) -> None:
        with self._lock:
            row = self._rows.setdefault(name, {"started": time.time()})
            # a model that ended inside its queue keeps that time, not the queue's end
            ended = row.get("ended", time.time()) if row.get("state") == "trained" else time.time()
            row.update(state="failed" if failed else "done", ended=ended)
            if "train_loss" in metrics:
                row["loss"] = metrics["train_loss"]
            if "val_minADE" in metrics:
                row["val_minADE"] = metrics["val_minADE"]
            self._event(name)

    def reporter(self, name: str) -> Progress:
        """The handle a training run of `name` reports through (creates the board once, outside
        the display's lock: an actor's first creation waits on Ray's GCS, as long as it does not
        answer, and a stop's stage line must not wait on that)."""
        with self._board_lock:
            if self._board is None:
                self._board = ray.remote(num_cpus=0)(_Board).remote()
        return Progress(self._board, name)

    def note(self, line: str) -> None:
        """Prints a line (above the live block on a terminal)."""
        with self._lock:
            self._erase()
            print(line, file=self.out, flush=True)
            self._draw()

    # -- drawing -----------------------------------------------------------------------------
    def _event(self, name: str, line: str = "") -> None:
        """A model's change of state, as a plain line (a terminal shows it in the block)."""
        if not self.tty:
            self.note(f"  {line or model_line(name, self._rows[name], time.time())}")

    def _merge(self) -> None:
        """The board's reports into the rows of running models."""
        if self._board is None:
            return
        try:
            reports = ray.get(self._board.rows.remote(), timeout=5)
        except Exception:  # a busy or restarting cluster: draw what we have
            return
        with self._lock:
            for name, report in reports.items():
                row = self._rows.get(name)
                if row is None or row.get("state") not in ("queued", "running", "trained"):
                    continue
                was = row.get("state")
                row.update(report)
                if was == "queued":  # its turn in its queue
                    self._event(name, f"{name:<24}  started")
                if was != "trained" and row["state"] == "trained":
                    self._event(name)

    def _lines(self) -> list[str]:
        if not self._stage:
            return []
        now = time.time()
        head = f"[{self._stage}] {clock(time.monotonic() - self._stage_t0)}"
        # plain lines repeat only what changes: the running models
        shown = {n: r for n, r in self._rows.items() if self.tty or r.get("state") == "running"}
        return [head, *(f"  {model_line(n, r, now)}" for n, r in shown.items())]

    def _draw(self) -> None:
        if not self.tty:
            return
        width = max(20, shutil.get_terminal_size().columns - 1)
        lines = [ln[:width] for ln in self._lines()]
        self.out.write("".join(f"{ln}\n" for ln in lines))
        self.out.flush()
        self._drawn = len(lines)

    def _erase(self) -> None:
        if self.tty and self._drawn:
            self.out.write(_CLEAR_BLOCK.format(n=self._drawn))
            self._drawn = 0

    def _loop(self) -> None:
        while not self._stop.wait(1.0):
            self._merge()
            with self._lock:
                if self.tty:
                    self._erase()
                    self._draw()
                elif time.monotonic() - self._last_plain >= self.interval and self._stage:
                    self._last_plain = time.monotonic()
                    for line in self._lines():
                        print(line, file=self.out, flush=True)

    def write_above(self, text: str) -> None:
        """Whole lines of other output go above the block (used by the stdout stand-in)."""
        with self._lock:
            self._pending += text
            if "\n" not in self._pending:
                return
            done, _, self._pending = self._pending.rpartition("\n")
            self._erase()
            self.out.write(done + "\n")
            self._draw()


class _Above:
    """sys.stdout while a live block is on the terminal."""

    def __init__(self, display: Display) -> None:
        self._display = display

    def write(self, text: str) -> int:
        self._display.write_above(text)
        return len(text)

    def flush(self) -> None:
        self._display.out.flush()

    def isatty(self) -> bool:
        return True


def current() -> Display:
    """The display of the run in progress; outside a run, one that shows nothing."""
    return _current or _SILENT


class _Silent(Display):
    """Reports go nowhere: trainers called outside `orchestration.run` (tests, benchmarks)."""

    def note(self, line: str) -> None:
        pass

    def reporter(self, name: str) -> Progress:
        return Progress()

    def _event(self, name: str, line: str = "") -> None:
        pass


_SILENT = _Silent()
