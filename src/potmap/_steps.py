"""Progress of the command line's long steps (used by :mod:`potmap.cli` only: the library never
draws progress, it calls back).

Each step is one line on stderr: a spinner and the elapsed time while it runs, a bar with its
count once the step reports ``done / total``, and a tick with the time it took when it ends::

    ✓ simulate town1 (source) and town2 (target)              0:00:04
    ⠙ fit the source map (abhm) where atoms need it  ━━━╸━━━  0:01:12
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import TracebackType

from rich.console import Console
from rich.progress import (
    BarColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    Task,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)
from rich.table import Column
from rich.text import Text

__all__ = ["Steps", "steps_from_log"]


class _Count(ProgressColumn):
    """``done/total`` once a step has reported a total, else nothing."""

    def render(self, task: Task) -> Text:
        if task.total is None or not task.fields.get("counted"):
            return Text("")
        return Text(f"{int(task.completed)}/{int(task.total)}", style="progress.download")


class Steps:
    """Lines of progress, one per step, on stderr.

    >>> with Steps(console=Console(file=open("/dev/null", "w"))) as steps:  # doctest: +SKIP
    ...     steps.step("fit")
    ...     steps.update(3, 10)
    """

    def __init__(self, console: Console | None = None) -> None:
        self.console = console or Console(stderr=True)
        fixed = {"no_wrap": True}
        self._progress = Progress(
            SpinnerColumn(finished_text="[green]✓[/green]", table_column=Column(**fixed)),
            TextColumn("{task.description}",
                       table_column=Column(no_wrap=True, overflow="ellipsis", ratio=1)),
            BarColumn(bar_width=12, table_column=Column(**fixed)),
            _Count(table_column=Column(min_width=7, justify="right", **fixed)),
            TimeElapsedColumn(table_column=Column(min_width=7, **fixed)),
            console=self.console, expand=True, redirect_stdout=False, redirect_stderr=False)
        self._current: TaskID | None = None
        #: on a terminal the lines update in place; elsewhere (a log file, CI) each step's line
        #: is printed once, when the step ends
        self._live = self.console.is_terminal

    def __enter__(self) -> Steps:
        if self._live:
            self._progress.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self._finish()
        elif self._current is not None:
            # the step that failed leaves no line: the error the CLI prints stands for it
            self._progress.remove_task(self._current)
            self._current = None
            if not self._progress.tasks:
                self._progress.live.transient = True
        if self._live:
            self._progress.stop()

    def _finish(self) -> None:
        if self._current is not None:
            task = self._progress.tasks[self._index(self._current)]
            total = task.total if task.total is not None else 1
            self._progress.update(self._current, total=total, completed=total)
            self._progress.stop_task(self._current)
            if not self._live:
                self.console.print(self._progress.make_tasks_table([task]))
            self._current = None

    def _index(self, tid: TaskID) -> int:
        return next(i for i, t in enumerate(self._progress.tasks) if t.id == tid)

    def step(self, name: str) -> None:
        """End the running step (if any) and start ``name``: a spinner and its elapsed time."""
        self._finish()
        self._current = self._progress.add_task(name, total=None, counted=False)

    def update(self, done: int, total: int) -> None:
        """``done`` of ``total`` of the running step: a bar (a step starts if none runs)."""
        if self._current is None:
            self.step("working")
        self._progress.update(self._current, total=total, completed=done, counted=True)

    def callback(self) -> Callable[[int, int], None]:
        """A ``progress(done, total)`` callback for the library, moving the running step."""
        return self.update


class _StepPerRecord(logging.Handler):
    def __init__(self, steps: Steps) -> None:
        super().__init__(logging.INFO)
        self.steps = steps

    def emit(self, record: logging.LogRecord) -> None:
        if record.levelno >= logging.WARNING:  # printed above the steps, as the log prints it
            self.steps.console.print(f"{record.levelname} {record.name}: "
                                     f"{record.getMessage()}", markup=False, highlight=False)
        else:
            self.steps.step(record.getMessage())


@contextmanager
def steps_from_log(steps: Steps, logger: str) -> Iterator[None]:
    """While it runs, each INFO message of ``logger`` starts a step of that text (the
    experiments say what they do through logging); warnings print above the steps."""
    log = logging.getLogger(logger)
    handler, level, propagate = _StepPerRecord(steps), log.level, log.propagate
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False
    try:
        yield
    finally:
        log.removeHandler(handler)
        log.setLevel(level)
        log.propagate = propagate
