"""Progress reporting of an experiment, on stderr.

* stderr a terminal and tqdm installed: a bar over the runs (already finished runs
  counted from the start) and, for the serial backend, a second bar over the episodes
  of the run in flight;
* otherwise: one plain line per finished run (``[3/10] Merge-v0 ncs-lsvi k_prime=30
  seed 2: 40 episodes, cumulative regret 12.345, 0 violations, 1.2 s``) and one per
  message;
* ``quiet=True``: nothing at all.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping
from typing import Any, TextIO

__all__ = ["NullProgress", "PlainProgress", "Progress", "TqdmProgress", "make_progress"]


def describe_run(task: Mapping[str, Any]) -> str:
    run = task["run"]
    return f"{run['env']} {run['algorithm']} {task['setting']} seed {run['seed']}"


def describe_result(result: Mapping[str, Any]) -> str:
    return (f"{result['episodes']} episodes, cumulative regret "
            f"{result['final_cumulative_regret']:.3f}, {result['total_violations']} "
            f"violations, {result['seconds']:.1f} s")


class Progress:
    """Interface (and the silent implementation)."""

    def __init__(self, total: int, done: int = 0) -> None:
        self.total, self.done = total, done

    def message(self, text: str) -> None:
        pass

    def run_started(self, task: Mapping[str, Any],
                    per_episode: bool = False) -> Callable[[int, Any], None] | None:
        """Called before a run (serial backend: returns a per-episode callback or None)."""
        return None

    def run_finished(self, task: Mapping[str, Any], result: Mapping[str, Any]) -> None:
        self.done += 1

    def close(self) -> None:
        pass

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


NullProgress = Progress


class PlainProgress(Progress):
    """One line per finished run and per message."""

    def __init__(self, total: int, done: int = 0, stream: TextIO | None = None) -> None:
        super().__init__(total, done)
        self.stream = stream if stream is not None else sys.stderr

    def _print(self, text: str) -> None:
        print(text, file=self.stream, flush=True)

    def message(self, text: str) -> None:
        self._print(text)

    def run_finished(self, task: Mapping[str, Any], result: Mapping[str, Any]) -> None:
        super().run_finished(task, result)
        self._print(f"[{self.done}/{self.total}] {describe_run(task)}: "
                    f"{describe_result(result)}")


class TqdmProgress(Progress):
    """A tqdm bar over runs, and one over the episodes of the run in flight (serial)."""

    def __init__(self, total: int, done: int = 0, stream: TextIO | None = None) -> None:
        from tqdm.auto import tqdm

        super().__init__(total, done)
        self._tqdm = tqdm
        self.stream = stream if stream is not None else sys.stderr
        self.bar = tqdm(total=total, initial=done, desc="runs", unit="run",
                        file=self.stream, dynamic_ncols=True)
        self.inner: Any = None

    def message(self, text: str) -> None:
        self._tqdm.write(text, file=self.stream)

    def run_started(self, task: Mapping[str, Any],
                    per_episode: bool = False) -> Callable[[int, Any], None] | None:
        if not per_episode:
            return None
        self._close_inner()
        self.inner = self._tqdm(total=task["run"]["episodes"], desc=describe_run(task),
                                unit="ep", leave=False, position=1, file=self.stream,
                                dynamic_ncols=True)
        inner = self.inner

        def callback(k: int, row: Any) -> None:
            inner.update(1)

        return callback

    def _close_inner(self) -> None:
        if self.inner is not None:
            self.inner.close()
            self.inner = None

    def run_finished(self, task: Mapping[str, Any], result: Mapping[str, Any]) -> None:
        super().run_finished(task, result)
        self._close_inner()
        self.bar.set_postfix_str(f"last: {describe_run(task)}", refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self._close_inner()
        self.bar.close()


def make_progress(total: int, done: int = 0, quiet: bool = False,
                  stream: TextIO | None = None) -> Progress:
    """The reporter for the current stderr (see the module docstring)."""
    if quiet:
        return Progress(total, done)
    stream = stream if stream is not None else sys.stderr
    isatty = getattr(stream, "isatty", None)
    if isatty is not None and isatty():
        try:
            return TqdmProgress(total, done, stream)
        except ModuleNotFoundError:
            pass
    return PlainProgress(total, done, stream)
