"""One writer per results directory: an exclusive lock file, ``DIR/.safelsvi.lock``.

The process that writes into a results directory (:func:`safelsvi.running.
run_experiment`, the figures and the report) holds the lock for as long as it writes; a
second process that would write there refuses at once (:class:`LockHeldError`) without
touching any file of the first.

How it is held: an advisory ``fcntl.flock`` on the lock file, which the kernel releases
when the holder exits for any reason, so a lock left by a killed process is never in the
way (its file remains, names a dead process, and the next writer takes it over).  The
file holds the holder's pid, host and process start time, for the message and for the
check made before anything else is read (:func:`live_holder`): a holder on this host
whose pid is gone, or whose pid now belongs to a process started at another time (pid
reuse), is stale.  Where ``fcntl`` is missing (Windows) the file is created exclusively
and that same liveness check decides whether an existing one is stale.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

try:  # POSIX
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK_FILE", "DirectoryLock", "LockHeldError", "describe_holder", "live_holder"]

#: name of the lock file inside a results directory
LOCK_FILE = ".safelsvi.lock"


class LockHeldError(RuntimeError):
    """Another live process holds the directory's lock; ``holder`` says who (may be {})."""

    def __init__(self, path: Path, holder: dict[str, Any]) -> None:
        self.path, self.holder = path, holder
        super().__init__(f"{path} is held by {describe_holder(holder)}")


def _start_time(pid: int) -> str | None:
    """The start time of process ``pid`` (Linux /proc, field 22), or None if unknown."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rfind(")") + 2:].split()  # the command name may hold spaces
    return fields[19] if len(fields) > 19 else None


def _me() -> dict[str, Any]:
    pid = os.getpid()
    return {"pid": pid, "host": socket.gethostname(), "start": _start_time(pid),
            "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def describe_holder(holder: dict[str, Any]) -> str:
    if not holder.get("pid"):
        return "a process that has not written its pid yet"
    return f"pid {holder['pid']} on {holder.get('host', '?')}, since {holder.get('since', '?')}"


def _read(path: Path) -> dict[str, Any] | None:
    """The holder recorded in a lock file, {} if unreadable or empty, None if no file."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    except OSError:
        return {}
    try:
        data = json.loads(text)
    except ValueError:
        return {}
    return data if isinstance(data, dict) else {}


def _alive(holder: dict[str, Any], unknown: bool = True) -> bool:
    """Whether the recorded holder still runs; ``unknown`` when it cannot be told (a
    holder on another host, or one that has not written its pid yet)."""
    pid, host = holder.get("pid"), holder.get("host")
    if not isinstance(pid, int) or pid <= 0 or host != socket.gethostname():
        return unknown
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # alive, another user's
    start = _start_time(pid)
    return not (start is not None and holder.get("start") not in (None, start))


def live_holder(directory: str | Path) -> dict[str, Any] | None:
    """Who writes into ``directory`` now, judged from its lock file (reads only).

    The holder's record when it names a running process of this host, else None (no
    lock file, a stale one, or one that cannot be judged from its content, such as a
    holder on another host): :meth:`DirectoryLock.acquire` has the final word.
    """
    holder = _read(Path(directory) / LOCK_FILE)
    if not holder or not _alive(holder, unknown=False):
        return None
    return holder


class DirectoryLock:
    """The exclusive writer lock of one directory (which must exist to acquire it).

    ``acquire`` returns the record of a stale holder it took over (or None); ``release``
    removes the lock file.  Also a context manager.
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.path = self.directory / LOCK_FILE
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> dict[str, Any] | None:
        if self._fd is not None:
            raise RuntimeError(f"{self.path} is already held by this object")
        previous = _read(self.path)
        if fcntl is None:  # pragma: no cover - Windows
            fd = self._acquire_exclusive_create(previous)
        else:
            fd = self._acquire_flock()
        me = json.dumps(_me()).encode()
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, me)
        os.fsync(fd)
        self._fd = fd
        return previous if previous and previous.get("pid") != os.getpid() else None

    def _acquire_flock(self) -> int:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise LockHeldError(self.path, _read(self.path) or {}) from None
                raise
            # the file may have been removed by a releasing holder after we opened it
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                return fd
            os.close(fd)

    def _acquire_exclusive_create(self, previous: dict[str, Any] | None
                                  ) -> int:  # pragma: no cover - Windows
        for _ in range(2):
            try:
                return os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                holder = _read(self.path) or {}
                if _alive(holder):
                    raise LockHeldError(self.path, holder) from None
                self.path.unlink(missing_ok=True)  # stale: take it over
        raise LockHeldError(self.path, _read(self.path) or {})

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self._fd)  # closing releases the flock
            self._fd = None

    def __enter__(self) -> DirectoryLock:
        self.acquire()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()
