"""Progress of long commands: a live display on a terminal, one line per stage otherwise.

Library calls report through plain callbacks (``step(stage, i, n)``) or a timings dict filled as
stages complete (``processing.process``'s ``timings``); this module turns both into output on
standard error, so standard output keeps only the command's result. On a terminal a transient
rich display shows the stage in hand (and, with ``-v``, a line per finished stage stays); in a
log or a pipe each stage is one line when it finishes: ``  merge 0.41 s``.
"""
from __future__ import annotations

import sys
import time
from contextlib import AbstractContextManager


class Progress(AbstractContextManager):
    """Report stages and counted steps of one command on standard error.

    Parameters
    ----------
    title : what the command is doing, shown beside the spinner on a terminal.
    verbose : with ``-v`` finished stages are listed on a terminal too.
    stream : where to write (standard error by default; tests pass their own).
    """

    def __init__(self, title: str = "", verbose: int = 0, stream=None):
        self.title = title
        self._title_task = None
        self.stream = stream if stream is not None else sys.stderr
        self.verbose = verbose
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar = None
        self._tasks: dict[str, int] = {}
        self._started: dict[str, float] = {}
        self._done: set[str] = set()

    def __enter__(self):
        if self.tty:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, SpinnerColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                     MofNCompleteColumn(), TimeElapsedColumn(),
                                     console=Console(file=self.stream), transient=True)
            self._bar.__enter__()
            if self.title:
                self._title_task = self._bar.add_task(self.title, total=None)
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)
            self._bar = None

    def _line(self, text: str) -> None:
        if self._bar is not None:
            self._bar.console.print(text, highlight=False, markup=False)
        else:
            print(text, file=self.stream, flush=True)

    def step(self, stage: str, i: int, n: int) -> None:
        """Step ``i`` of ``n`` of ``stage`` is done (0 announces it); the last step ends the stage."""
        self._started.setdefault(stage, time.perf_counter())
        if self._bar is not None:
            if stage not in self._tasks:
                self._tasks[stage] = self._bar.add_task(stage, total=max(n, 1))
            self._bar.update(self._tasks[stage], completed=i, total=max(n, 1))
        if i >= n and stage not in self._done:
            self.stage_done(stage, time.perf_counter() - self._started[stage], f"{n} of {n}" if n > 1 else "")

    def stage_done(self, stage: str, seconds: float, detail: str = "") -> None:
        """``stage`` finished in ``seconds``: a line in a log or pipe (or on a terminal with -v)."""
        self._done.add(stage)
        if self._title_task is not None:
            # stages reported only when done: the display says which finished last
            self._bar.update(self._title_task, description=f"{self.title} ({stage} done)")
        if not self.tty or self.verbose:
            self._line(f"  {stage} {seconds:.2f} s" + (f" ({detail})" if detail else ""))

    def timings(self) -> StageTimings:
        """A dict for a library call's ``timings`` argument that reports each stage as it is set."""
        return StageTimings(self)


class StageTimings(dict):
    """A ``{stage: seconds}`` dict that reports each new stage to a ``Progress`` as it is set."""

    def __init__(self, progress: Progress):
        super().__init__()
        self._progress = progress

    def __setitem__(self, key: str, value: float) -> None:
        new = key not in self
        super().__setitem__(key, value)
        if new:
            self._progress.stage_done(key, float(value))

    def update(self, *args, **kwargs) -> None:
        for k, v in dict(*args, **kwargs).items():
            self[k] = v
