"""A requested stop: Ctrl-C (SIGINT) or SIGTERM (`kill`, `ray job stop`, a Kubernetes pod
eviction) ends a job within seconds and leaves nothing of it running.

The first signal raises `Stopped` in the main thread, wherever the job waits there (on its
trainers' threads, a Ray Data pass, a `ray.get`, which raises a plain `KeyboardInterrupt`
instead: `stopped` finds the stop again), so the stack unwinds with each layer ending its own
part: the display's stage line says "stopped", an MLflow run that ends on the way ends as
KILLED. A signal that lands while the main thread is inside SQLAlchemy (an MLflow write) comes
again 50 ms later: raised there it would leave the write's transaction open, and its lock on a
sqlite store would hold every later write (the runs' KILLED among them) for MLflow's 20 s busy
timeout. `end` then runs the cleanups registered with `on_stop`, newest first (the tracker ends
the runs still open as KILLED), prints one line on stderr, ends the processes the job owns and
exits with 128 + the signal's number (130 for SIGINT, 143 for SIGTERM).

Python runs a signal's handler only once the main thread is back in Python, and a call into
Ray's core can hold it in C++ for as long as Ray's GCS does not answer: one that is going down
with the rest of a Ctrl-C'd process group, or one too busy to (a run whose GCS was frozen sat in
`ray.cluster_resources()` for as long as it stayed frozen). So a watch thread hears the signals
too, off the wakeup fd that Python's C-level handler writes each signal's number to: a second
signal exits at once, giving the cleanups a second, and a stop still running `GRACE_S` after its
signal is ended the same way, its line saying so.

The processes a job owns are its descendants and those whose command line or open files lie in a
folder registered with `own`: a local Ray's session folder, where its workers and agents keep
their logs open (the init process adopts them when their raylet goes; its dashboard and runtime-
env agents then live on). They are all stopped (SIGSTOP), so that none reacts to another's end,
then killed, and the job exits at once. Not `ray.shutdown()`: the trainers' threads still call
Ray, and one that does once the driver's core worker is shut down makes Ray end the process
(exit code 1) halfway through; nor the processes' end while the driver runs on: it exits the
same way once its raylet's object store is gone. A driver that joined a cluster owns none of its
processes: its exit ends the job there, its actors (trainers, Ray Data's pools) with it, and
nothing else. The processes are read off `/proc`; where there is none, Ray's end of a job whose
driver exits is all there is.

It exits with `os._exit`: the trainers wait in executor threads, which Python would join at exit.
This module imports neither Ray nor MLflow: the commands arm it before their heavy imports.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable
from types import FrameType
from typing import NoReturn

# The most a stop may take from its signal before the watch ends it. A stop of the default run
# in its teachers stage takes 0.2-2.3 s on 2 CPUs (2 s of it the wait for the workers' last
# reports); 8 s leaves the cleanups room on a remote tracking server.
GRACE_S = 8.0

_armed = False
_stop: Stopped | None = None  # the first signal's
_raised = False  # whether `_stop` was raised in the main thread
_cleanups: list[Callable[[], None]] = []
_folders: list[str] = []
_place: tuple[str, list[str]] | None = None  # the display's stage and the stages done
_wakeup = -1  # the pipe's end Python's C-level handler writes each signal's number to
# Re-entrant: a second signal's handler may run inside the first's, where it holds the lock.
_lock = threading.RLock()  # over what follows
_heard = 0  # the signals the watch has heard, our own re-sends aside
_resent = 0  # our re-sends (see `_on_signal`) whose wakeup byte the watch has not read yet
_grace: threading.Timer | None = None
_exiting = threading.Lock()  # held by the one thread that exits


class Stopped(KeyboardInterrupt):
    """A stop the user or the system asked for, raised in the main thread.

    Attributes:
        signum: The signal that asked for it.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def code(self) -> int:
        """The exit code a shell gives a process this signal ended."""
        return 128 + self.signum

    def message(self, waited: float = 0.0) -> str:
        """The job's last line: what stopped it, where, what was done, how to go on; `waited`,
        the seconds after which the watch ended a stop still under way."""
        stage, done = _place if _place is not None else ("", None)
        where = f" in {stage}" if stage else ""
        finished = "" if done is None else f" (done: {', '.join(done) or 'nothing'})"
        late = f", its work still stopping {waited:g} s later" if waited else ""
        return f"stopped by {self.args[0]}{where}{finished}{late}; the same command resumes the run"


def arm() -> None:
    """Makes SIGINT and SIGTERM stop the job (main thread only; a command calls it once)."""
    global _armed, _wakeup
    if _armed:
        return
    _armed = True
    heard, _wakeup = os.pipe()
    os.set_blocking(_wakeup, False)  # as `signal.set_wakeup_fd` wants it
    threading.Thread(target=_watch, args=(heard,), name="stop-watch", daemon=True).start()
    os.register_at_fork(after_in_child=_unwatch)
    reinstall()


def _unwatch() -> None:
    """In a forked child: its signals are not the job's (a Ctrl-C to the process group would
    reach the watch twice, as a second signal)."""
    with contextlib.suppress(ValueError):  # not forked from the main thread
        signal.set_wakeup_fd(-1)


def reinstall() -> None:
    """Puts the handlers and the wakeup fd back once `ray.init` has put its own in place (a C++
    handler of Ray's core dumps a stack trace on SIGTERM and aborts). Does nothing unless `arm`
    was called."""
    if _armed:
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, _on_signal)
        signal.set_wakeup_fd(_wakeup, warn_on_full_buffer=False)


def at(stage: str, done: list[str]) -> None:
    """Where the job is, for its last line: the stage it runs ("" between two) and the stages
    done. The display says it; a job without one has neither in its line."""
    global _place
    _place = (stage, list(done))


def requested() -> bool:
    """Whether a stop was asked for: work that ends now ends because of it."""
    return _stop is not None


def stopped(err: BaseException | None) -> Stopped | None:
    """The stop that `err` unwinds the job for, if it does: the `Stopped` itself, or the
    `KeyboardInterrupt` a `ray.get` raises in its place."""
    return _stop if isinstance(err, KeyboardInterrupt) else None


def on_stop(cleanup: Callable[[], None]) -> None:
    """Registers `cleanup` to run in `end`, before the cleanups registered earlier. Does nothing
    unless `arm` was called: a program that did not arm the handlers has no stop."""
    if _armed:
        _cleanups.append(cleanup)


def own(folder: str) -> None:
    """Marks the processes that use `folder` (command line or open files) as the job's own
    (unless `arm` was not called, as `on_stop`)."""
    if _armed:
        _folders.append(os.path.realpath(folder))


def end(stop: Stopped) -> NoReturn:
    """Ends a stopped job: the cleanups, its last line, its processes, then the exit code."""
    _clean_up()
    _exit_with(stop.message(), stop.code)


def _clean_up() -> None:
    for cleanup in reversed(_cleanups):
        try:
            cleanup()
        except Exception as err:  # the others and the processes' end still have to happen
            print(f"while stopping: {type(err).__name__}: {err}", file=sys.stderr)


def _end_now(line: str, code: int) -> NoReturn:
    """Ends the job from the watch: the cleanups get a second, in a thread of their own (the
    thread the stop could not reach may hold what they need)."""
    cleaning = threading.Thread(target=_clean_up, daemon=True)
    cleaning.start()
    cleaning.join(timeout=1.0)
    _exit_with(line, code)


def _first(signum: int) -> Stopped:
    """The stop (made by the first signal) and its grace timer, started once."""
    global _stop, _grace
    with _lock:
        _stop = _stop or Stopped(signum)
        if _grace is None:
            _grace = threading.Timer(GRACE_S, _overdue)
            _grace.daemon = True
            _grace.start()
        return _stop


def _on_signal(signum: int, frame: FrameType | None) -> None:
    global _raised, _resent
    stop = _first(signum)
    if _raised:  # a second signal: the watch exits at once
        return
    if _in_database(frame):
        with _lock:
            _resent += 1
        threading.Timer(0.05, os.kill, (os.getpid(), signum)).start()
        return
    _raised = True
    raise stop


def _watch(heard: int) -> None:
    """Reads the signals off the wakeup fd, whatever the main thread is doing: the first starts
    the stop (and its grace), a second exits at once."""
    global _heard, _resent
    while True:
        for signum in os.read(heard, 64):
            if signum not in (signal.SIGINT, signal.SIGTERM):
                continue
            with _lock:
                if _resent:
                    _resent -= 1
                    continue
                _heard += 1
                again = _heard > 1
            if again:
                name = signal.Signals(signum).name
                line = f"stopped at once by a second signal ({name})"
                _end_now(f"{line}; the same command resumes the run", 128 + signum)
            _first(signum)


def _overdue() -> None:
    """Ends a stop still under way `GRACE_S` after its signal: its main thread held in a call
    that does not return, or a cleanup waiting on what will not come."""
    assert _stop is not None
    _end_now(_stop.message(waited=GRACE_S), _stop.code)


def _in_database(frame: FrameType | None) -> bool:
    """Whether the main thread is inside SQLAlchemy."""
    while frame is not None:
        if frame.f_globals.get("__name__", "").partition(".")[0] == "sqlalchemy":
            return True
        frame = frame.f_back
    return False


def _exit_with(line: str, code: int) -> NoReturn:
    if not _exiting.acquire(blocking=False):  # another thread exits: its `os._exit` ends this one
        threading.Event().wait()
    sys.stdout.flush()
    print(line, file=sys.stderr, flush=True)  # before the processes go: nothing can follow it
    _kill_owned()
    os._exit(code)


# -- the owned processes, off /proc; a process is (pid, start time): a reused pid is another ----
def _stat(pid: int) -> tuple[int, str, int] | None:
    """The parent pid, the state and the start time of `pid`, if it runs."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rpartition(")")[2].split()
    except OSError:
        return None
    return int(fields[1]), fields[0], int(fields[19])


def _uses(pid: int) -> bool:
    """Whether `pid`'s command line or an open file lies in a folder of `own`."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmdline = f.read().decode(errors="replace")
        if any(folder in cmdline for folder in _folders):
            return True
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return False
    for fd in fds:
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if any(target.startswith(folder + os.sep) for folder in _folders):
            return True
    return False


def _owned() -> set[tuple[int, int]]:
    """The running processes of the job (see the module docstring) but this one."""
    if not os.path.isdir("/proc"):
        return set()
    table = {}
    for name in os.listdir("/proc"):
        if name.isdigit() and (stat := _stat(int(name))) is not None:
            table[int(name)] = stat
    me = os.getpid()
    roots = {me} | {pid for pid in table if _folders and pid != me and _uses(pid)}
    children: dict[int, list[int]] = {}
    for pid, (ppid, _, _) in table.items():
        children.setdefault(ppid, []).append(pid)
    owned, todo = set(), list(roots)
    while todo:
        pid = todo.pop()
        if pid not in owned:
            owned.add(pid)
            todo += children.get(pid, [])
    owned.discard(me)
    return {(pid, table[pid][2]) for pid in owned if table[pid][1] != "Z"}


def _send(procs: set[tuple[int, int]], signum: int) -> None:
    for pid, _ in procs:
        with contextlib.suppress(OSError):  # ended in between
            os.kill(pid, signum)


def _kill_owned() -> None:
    """Stops the owned processes (and those they start meanwhile), then kills them."""
    stopped: set[tuple[int, int]] = set()
    for _ in range(5):  # a process forked while the others were stopped
        new = _owned() - stopped
        if not new:
            break
        _send(new, signal.SIGSTOP)
        stopped |= new
    _send(stopped, signal.SIGKILL)
