"""Ctrl-C and SIGTERM stop `python -m orchestration.run` in its teachers stage within seconds: one
line on stderr, exit code 130 or 143, no process of the run left (its local Ray included), no
MLflow run left RUNNING; and the same command then resumes to the results of a run never stopped.
So does a stop while Ray's GCS does not answer, and a job whose main thread is held in C code
ends `GRACE_S` after one signal, at once after a second.
"""

import contextlib
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from orchestration.runtime.interrupt import GRACE_S

pytestmark = [pytest.mark.ray, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[1]
# Teachers of EPOCHS epochs (about 10 s of training on 2 CPUs: a stop lands inside the stage),
# and an otherwise short DAG: one-epoch students, no figures.
EPOCHS = 6
OVERRIDES = ["preset=tiny", f"train.epochs={EPOCHS}", "train.student_epochs=1", "eval.figures=0"]
STOP_S = 15  # the most a stop may take, from the signal to the exit
# a stop whose work is not over GRACE_S after its signal is ended by the watch, and says so
LATE = f", its work still stopping {GRACE_S:g} s later"
LAST_LINE = re.compile(
    r"stopped by SIG(INT|TERM) in 2/5 teachers \(done: 1/5 prepare\)"
    rf"({re.escape(LATE)})?; the same command resumes the run"
)


def command(output: Path) -> list[str]:
    return [sys.executable, "-m", "orchestration.run", *OVERRIDES, f"output={output}"]


def job_env() -> dict[str, str]:
    """A local Ray of the run's own, its MLflow store in its output folder."""
    drop = ("RAY_ADDRESS", "MLFLOW_TRACKING_URI")
    return {k: v for k, v in os.environ.items() if k not in drop}


class Run:
    """The main job as a terminal starts it: the leader of its own process group."""

    def __init__(self, output: Path) -> None:
        self.output = output
        self.proc = subprocess.Popen(
            command(output),
            cwd=REPO,
            env=job_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.stdout: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line)

    def wait_for(self, pattern: str, timeout: float = 240) -> re.Match:
        """The first stdout line from now on that matches `pattern`."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=1)
            except queue.Empty:
                assert self.proc.poll() is None, "".join(self.stdout) + self.proc.stderr.read()
                continue
            self.stdout.append(line)
            if match := re.search(pattern, line):
                return match
        pytest.fail(f"no line matching {pattern!r} in {timeout} s:\n{''.join(self.stdout)}")

    def stop(self, signum: int, group: bool) -> tuple[int, float, str]:
        """Sends `signum` to the run (or to its process group, as a terminal's Ctrl-C does).

        Returns:
            The exit code, the seconds from the signal to the exit, and stderr.
        """
        sent = time.monotonic()
        (os.killpg if group else os.kill)(self.proc.pid, signum)
        try:
            code = self.proc.wait(timeout=STOP_S)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            pytest.fail(f"still running {STOP_S} s after {signal.Signals(signum).name}")
        return code, time.monotonic() - sent, self.proc.stderr.read()


# -- the process table, off /proc ------------------------------------------------------------
def processes() -> dict[int, tuple[int, int]]:
    """Every running process: pid -> (parent pid, start time)."""
    table = {}
    for name in os.listdir("/proc"):
        try:
            with open(f"/proc/{name}/stat") as f:
                fields = f.read().rpartition(")")[2].split()
        except (OSError, ValueError):
            continue
        if name.isdigit() and fields[0] != "Z":
            table[int(name)] = (int(fields[1]), int(fields[19]))
    return table


def uses(pid: int, folder: str) -> bool:
    """Whether a process's command line or one of its open files is in `folder`."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            if folder.encode() in f.read():
                return True
        links = [os.readlink(f"/proc/{pid}/fd/{fd}") for fd in os.listdir(f"/proc/{pid}/fd")]
    except OSError:
        return False
    return any(link.startswith(folder) for link in links)


def started_by(root: int, session: str) -> set[tuple[int, int]]:
    """The processes of a run: its descendants and those of its Ray session (whose workers the
    init process adopts when their raylet goes)."""
    table = processes()
    mine = {root} | {pid for pid in table if uses(pid, session)}
    grew = True
    while grew:
        more = {pid for pid, (ppid, _) in table.items() if ppid in mine} - mine
        mine |= more
        grew = bool(more)
    return {(pid, table[pid][1]) for pid in mine if pid in table}


def left_running(procs: set[tuple[int, int]], session: str, wait: float = 5.0) -> list[str]:
    """Those of `procs` or of the Ray session still running after `wait` seconds at most."""
    deadline = time.monotonic() + wait
    while True:
        table = processes()
        alive = {pid for pid, start in procs if table.get(pid, (0, start))[1] == start}
        alive &= set(table)
        alive |= {pid for pid in table if uses(pid, session)}
        if not alive or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    return [f"{pid}: {cmdline(pid)}" for pid in sorted(alive)]


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()[:80].decode(errors="replace")
    except OSError:
        return "(gone)"


def comm(pid: int) -> str:
    """The process's executable name (its command line may be a long path)."""
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


def mlflow_runs(output: Path) -> dict[str, object]:
    """Every MLflow run of the output's store: run name -> its `RunInfo`."""
    client = MlflowClient(f"sqlite:///{output}/mlflow.db")
    ids = [e.experiment_id for e in client.search_experiments()]
    return {r.info.run_name: r.info for r in client.search_runs(ids)}


def stop_in_teachers(
    run: Run, signum: int, group: bool, once: str = "", freeze: float = 0.0
) -> dict[str, str]:
    """Stops `run` in its teachers stage (once `once` is on disk, if given; `freeze` seconds
    after its GCS stops answering, if given) and checks how it ended.

    Returns:
        The status of every MLflow run it left.
    """
    try:
        session = run.wait_for(r"its logs: (\S+)/logs").group(1)
        run.wait_for(r"^\[2/5 teachers\] \.\.\.")
        deadline = time.monotonic() + 180
        while once and not list(run.output.glob(once)):
            assert time.monotonic() < deadline, f"no {once} in 180 s"
            time.sleep(0.1)
        procs = started_by(run.proc.pid, session)
        if freeze:  # as a GCS too busy to answer, or one going down, holds the calls made to it
            (gcs,) = [pid for pid, _ in procs if comm(pid) == "gcs_server"]
            os.kill(gcs, signal.SIGSTOP)
            time.sleep(freeze)
    except BaseException:  # not stopped: it must not run on beside the tests that follow
        with contextlib.suppress(ProcessLookupError):  # it ended by itself
            os.killpg(run.proc.pid, signal.SIGKILL)
        raise
    code, took, stderr = run.stop(signum, group)
    assert code == 128 + signum, stderr
    assert took < STOP_S
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and LAST_LINE.fullmatch(lines[0]), stderr
    assert not left_running(procs, session)
    status = {name: info.status for name, info in mlflow_runs(run.output).items()}
    assert set(status.values()) <= {"KILLED", "FINISHED"}, status  # none RUNNING
    assert [s for n, s in status.items() if n.startswith("pipeline")] == ["KILLED"]
    return status


def test_ctrl_c_to_the_process_group_stops_the_run_at_once(tmp_path):
    """As a terminal sends it, to the run and every process of its group (Ray's among them),
    as soon as the teachers stage begins."""
    stop_in_teachers(Run(tmp_path), signal.SIGINT, group=True)


def test_a_stop_ends_the_run_in_time_while_rays_gcs_does_not_answer(tmp_path):
    """The main thread held in a call to the GCS (`ray.cluster_resources()` as the queues are
    planned) runs no Python signal handler: the watch ends the run."""
    stop_in_teachers(Run(tmp_path), signal.SIGINT, group=False, freeze=1.0)


def test_sigterm_stops_the_run_and_the_rerun_resumes_to_the_same_results(tmp_path):
    """Stopped once a teacher has an epoch's checkpoint: the same command resumes the teachers
    from their checkpoints in their MLflow runs, and its results equal those of a run never
    stopped (which runs meanwhile, in another output folder)."""
    whole = subprocess.Popen(
        command(tmp_path / "whole"),
        cwd=REPO,
        env=job_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    stopped = tmp_path / "stopped"
    # a checkpoint is Ray Train's to restore once its run's checkpoint manager has recorded it
    snapshot = "ray/*/checkpoint_manager_snapshot.json"
    status = stop_in_teachers(Run(stopped), signal.SIGTERM, group=False, once=snapshot)
    assert status["teacher#0"] == status["teacher#1"] == "KILLED"
    checkpointed = {p.parent.name.split("-")[0] for p in stopped.glob(snapshot)}
    before = mlflow_runs(stopped)
    rerun = subprocess.run(
        command(stopped), cwd=REPO, env=job_env(), capture_output=True, text=True, timeout=600
    )
    assert rerun.returncode == 0, rerun.stderr
    after = mlflow_runs(stopped)
    for name, info in before.items():  # the same runs, finished now
        assert after[name].run_id == info.run_id and after[name].status == "FINISHED", name
    client = MlflowClient(f"sqlite:///{stopped}/mlflow.db")
    for name in checkpointed:  # every epoch trained once: resumed after its checkpoint's
        steps = [m.step for m in client.get_metric_history(after[name].run_id, "train_loss")]
        assert steps == list(range(EPOCHS)), (name, steps)
    assert whole.wait(timeout=600) == 0, whole.stderr.read()
    results = "results/results.csv"
    assert (stopped / results).read_text() == (tmp_path / "whole" / results).read_text()


# The main thread in C code that does not return to Python, as in a call to a GCS that does not
# answer: a query that counts for ever (sqlite lets other threads run meanwhile).
HELD = """
import sqlite3
from orchestration.runtime import interrupt
interrupt.arm()
interrupt.on_stop(lambda: print("cleaned up", flush=True))
print("held", flush=True)
count = "WITH RECURSIVE n(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM n) SELECT count(*) FROM n"
sqlite3.connect(":memory:").execute(count)
"""


@pytest.mark.parametrize("signals", [1, 2])
def test_a_job_held_in_c_code_ends_after_the_grace_or_at_a_second_signal(signals):
    proc = subprocess.Popen(
        [sys.executable, "-c", HELD],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline() == "held\n"
    time.sleep(1.0)  # into the query: a signal before it would be raised in Python
    sent = time.monotonic()
    for _ in range(signals):
        proc.send_signal(signal.SIGINT)
        time.sleep(0.2)
    try:
        code = proc.wait(timeout=GRACE_S + 5)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"still running {GRACE_S + 5:g} s after {signals} SIGINT")
    took = time.monotonic() - sent
    out, err = proc.communicate()
    assert code == 130 and out == "cleaned up\n", (code, out, err)
    if signals == 1:  # the handler never ran: the watch ended it at the grace
        assert GRACE_S <= took < GRACE_S + 2
        assert err == f"stopped by SIGINT{LATE}; the same command resumes the run\n"
    else:
        assert took < GRACE_S / 2
        assert (
            err == "stopped at once by a second signal (SIGINT); the same command resumes the run\n"
        )
