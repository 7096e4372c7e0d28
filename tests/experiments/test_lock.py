"""One writer per results directory, tested with real processes."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

import safelsvi
from safelsvi.running.lock import LOCK_FILE, DirectoryLock, LockHeldError, live_holder

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX flock and signals")

SRC = str(Path(safelsvi.__file__).resolve().parents[1])
ENV = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}
TINY = ["run", "LinearMDP-v0", "ncs-lsvi", "--episodes", "6", "--k-prime", "2",
        "--backend", "serial"]

#: holds a directory's lock until its stdin closes (or it is killed)
HOLDER = """
import sys
from safelsvi.running.lock import DirectoryLock
lock = DirectoryLock(sys.argv[1])
lock.acquire()
print("locked", flush=True)
sys.stdin.read()
lock.release()
"""


def _cli(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "safelsvi", *argv], env=ENV, timeout=timeout,
                          capture_output=True, text=True)


def _holder(directory: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(directory)], env=ENV,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def _tree(root: Path) -> dict[str, tuple[int, bytes]]:
    """Every file under ``root``: (mtime_ns, bytes); directories by their mtime."""
    out = {}
    for path in sorted(root.rglob("*")):
        stat = path.stat()
        out[str(path.relative_to(root))] = (stat.st_mtime_ns,
                                            path.read_bytes() if path.is_file() else b"")
    out["."] = (root.stat().st_mtime_ns, b"")
    return out


def _wait_for(predicate, seconds: float = 90.0) -> None:
    deadline = time.monotonic() + seconds
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.05)


def test_a_second_writer_refuses_at_once_and_touches_nothing(tmp_path):
    out = tmp_path / "results"
    assert _cli(*TINY, "--quiet", "--out", str(out)).returncode == 0  # a finished directory
    holder = _holder(out)
    try:
        before = _tree(out)
        for argv in (TINY, [*TINY[:4], "7", *TINY[5:]]):  # the same experiment, another one
            start = time.monotonic()
            done = _cli(*argv, "--out", str(out))
            assert done.returncode == 2
            lines = done.stderr.strip().splitlines()
            assert len(lines) == 1, done.stderr
            assert lines[0].startswith(f"safelsvi: error: another process is writing {out} ")
            assert f"pid {holder.pid} on {socket.gethostname()}" in lines[0]
            assert time.monotonic() - start < 60  # refused, not waiting for the lock
        done = _cli("plot", str(out))  # the figures and the report are writes too
        assert done.returncode == 2 and "another process is writing" in done.stderr
        assert _tree(out) == before
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    assert not (out / LOCK_FILE).exists()  # a clean exit removes the lock
    assert _cli(*TINY, "--quiet", "--out", str(out)).returncode == 0


def test_a_running_command_line_writer_holds_its_directory(tmp_path):
    out = tmp_path / "long"
    long_run = ["run", "Merge-v0", "ncs-lsvi", "--episodes", "3000", "--k-prime", "5",
                "--seeds", "0-3", "--backend", "serial", "--quiet", "--out", str(out)]
    first = subprocess.Popen([sys.executable, "-m", "safelsvi", *long_run], env=ENV,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        lock = out / LOCK_FILE
        _wait_for(lambda: lock.exists() and f'"pid": {first.pid}' in lock.read_text())
        assert first.poll() is None
        second = _cli(*long_run)
        assert second.returncode == 2
        assert f"another process is writing {out} (pid {first.pid}" in second.stderr
        assert len(second.stderr.strip().splitlines()) == 1
    finally:
        first.kill()
        first.wait(timeout=30)
    # killed: its lock file stays behind, names a dead process, and is taken over
    assert json.loads((out / LOCK_FILE).read_text())["pid"] == first.pid
    assert live_holder(out) is None
    lock = DirectoryLock(out)
    assert lock.acquire()["pid"] == first.pid
    lock.release()


def test_a_killed_holders_lock_is_taken_over_by_the_command_line(tmp_path):
    out = tmp_path / "stale"
    out.mkdir()
    holder = _holder(out)
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait(timeout=30)
    assert (out / LOCK_FILE).exists()
    done = _cli(*TINY, "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert f"took over the lock of pid {holder.pid}" in done.stderr
    assert (out / "episodes.parquet").is_file() and not (out / LOCK_FILE).exists()


def test_liveness_of_a_recorded_holder(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    lock_file = tmp_path / LOCK_FILE
    host = socket.gethostname()

    def record(**fields):
        lock_file.write_text(json.dumps({"host": host, **fields}))

    record(pid=int(dead.stdout))
    assert live_holder(tmp_path) is None  # the pid is gone
    lock = DirectoryLock(tmp_path)
    with lock:  # held by this process: live, with its start time
        me = live_holder(tmp_path)
        assert me["pid"] == os.getpid() and me["host"] == host
        with pytest.raises(LockHeldError):  # flock is per open file: a second one fails
            DirectoryLock(tmp_path).acquire()
        record(pid=os.getpid(), start=me["start"])
        assert live_holder(tmp_path) is not None
        if me["start"] is not None:  # /proc: a live pid started at another time is reused
            record(pid=os.getpid(), start="1")
            assert live_holder(tmp_path) is None
    record(pid=os.getpid(), host="elsewhere")
    assert live_holder(tmp_path) is None  # cannot be judged from here: the flock decides
    lock_file.write_text("not json")
    assert live_holder(tmp_path) is None


def test_the_api_raises_a_typed_error_and_writes_nothing(tmp_path):
    from safelsvi.running import ResultsDirBusyError, RunSpec, run_experiment
    from safelsvi.running.spec import ExperimentSpec

    out = tmp_path / "held"
    out.mkdir()
    holder = _holder(out)
    try:
        before = _tree(out)
        spec = ExperimentSpec("x", [RunSpec("LinearMDP-v0", {}, "lsvi-ucb", {}, 0, 2)])
        with pytest.raises(ResultsDirBusyError, match=f"another process is writing {out} "):
            run_experiment(spec, out, backend="serial", quiet=True)
        assert _tree(out) == before
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
