"""A local-pool worker killed mid-run (SIGKILL, as the OOM killer does): the run goes on
to the table a serial run gives; a run that keeps killing its process is named, exit 1."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safelsvi.running import backends

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def _workers(pid: int) -> list[int]:
    """The pool's worker processes among the children of ``pid`` (not its resource
    tracker)."""
    out = []
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        try:
            cmd = Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if "spawn_main" in cmd:
            out.append(int(child))
    return out


def _cli(*args):
    return [sys.executable, "-m", "safelsvi", *args]


RUN = ("run", "LinearMDP-v0", "ncs-lsvi", "--episodes", "400", "--k-prime", "10",
       "--update-schedule", "doubling", "--seeds", "0-5", "--quiet")


def test_a_killed_worker_is_replaced_and_the_table_is_the_serial_one(tmp_path):
    pooled, serial = tmp_path / "pool", tmp_path / "serial"
    proc = subprocess.Popen(_cli(*RUN, "--backend", "local", "--workers", "2", "--out",
                                 str(pooled)), stderr=subprocess.PIPE, text=True)
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and time.monotonic() < deadline and proc.poll() is None:
        workers = _workers(proc.pid)
        runs = list((pooled / "runs").glob("*.parquet")) if (pooled / "runs").exists() else []
        if workers and runs:  # mid-experiment: one run done, others under way
            killed = workers[0]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.05)
    _, err = proc.communicate(timeout=300)
    assert killed is not None, "no worker was seen to kill"
    assert proc.returncode == 0, err
    res = subprocess.run(_cli(*RUN, "--backend", "serial", "--out", str(serial)),
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    same = subprocess.run(_cli("compare", str(pooled), str(serial)), capture_output=True,
                          text=True)
    assert same.returncode == 0, same.stdout + same.stderr


def _die(task, callback=None):  # a run that kills its own process, every time
    os.kill(os.getpid(), signal.SIGKILL)


def test_a_run_that_keeps_killing_its_worker_is_named(monkeypatch):
    class Progress:
        def __init__(self):
            self.finished = []

        def run_finished(self, task, result):
            self.finished.append(task["run_id"])

    # the workers import this module by name and find the same function there
    monkeypatch.setattr(backends, "execute_run", _die)
    monkeypatch.setattr(backends, "POOL_RESTARTS", 0)
    monkeypatch.setattr(backends, "RUN_RETRIES", 1)
    with pytest.raises(backends.RunFailedError, match="run r0 lost its worker process 2 times"):
        backends.run_local([{"run_id": "r0"}], workers=1, progress=Progress())
