"""Progress of a stage: one rich bar per stage on a terminal, plain lines otherwise.

The runner talks to a :class:`Progress`; the CLI picks the kind with :func:`make_progress`.
Library callers get :class:`NullProgress` unless they pass one.
"""

from __future__ import annotations

import sys
import time
from typing import Protocol, TextIO

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichBar, ProgressColumn, Task, TextColumn, \
    TimeElapsedColumn, TimeRemainingColumn
from rich.text import Text


class Progress(Protocol):
    def start(self, stage: str, total: int, done: int) -> None: ...
    def advance(self, unit: str) -> None: ...
    def note(self, message: str) -> None: ...
    def finish(self) -> None: ...


class NullProgress:
    """Reports nothing."""

    def start(self, stage: str, total: int, done: int) -> None:
        pass

    def advance(self, unit: str) -> None:
        pass

    def note(self, message: str) -> None:
        pass

    def finish(self) -> None:
        pass


class _RateColumn(ProgressColumn):
    """Units per second over this run (rich's own speed column counts bytes)."""

    def render(self, task: Task) -> Text:
        speed = task.finished_speed or task.speed
        return Text(f"{speed:.2f} units/s" if speed else "- units/s", style="cyan")


class RichProgress:
    """A rich progress bar with counts, rate, elapsed time and ETA, on stderr."""

    def __init__(self, console: Console | None = None):
        self.console = console or Console(stderr=True)
        self.bar: RichBar | None = None

    def start(self, stage: str, total: int, done: int) -> None:
        self.bar = RichBar(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                           _RateColumn(), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                           console=self.console, transient=False)
        self.bar.start()
        self.task = self.bar.add_task(stage, total=total, completed=done)

    def advance(self, unit: str) -> None:
        if self.bar is not None:
            self.bar.advance(self.task)

    def note(self, message: str) -> None:
        self.console.print(message, style="yellow", highlight=False)

    def finish(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None


class PlainProgress:
    """One line at start, then at most one every ``every_s`` seconds, and one at the end."""

    def __init__(self, stream: TextIO | None = None, every_s: float = 5.0):
        self.stream = stream or sys.stderr
        self.every_s = every_s

    def start(self, stage: str, total: int, done: int) -> None:
        self.stage, self.total, self.done, self.done_at_start = stage, total, done, done
        self.started = self.last_line = time.monotonic()
        self._line("starting" if done == 0 else f"resuming, {done} already done")

    def advance(self, unit: str) -> None:
        self.done += 1
        if time.monotonic() - self.last_line >= self.every_s:
            self._line()

    def note(self, message: str) -> None:
        print(message, file=self.stream, flush=True)

    def finish(self) -> None:
        self._line("finished" if self.done == self.total else "stopped")

    def _line(self, event: str = "") -> None:
        self.last_line = time.monotonic()
        elapsed = self.last_line - self.started
        computed = self.done - self.done_at_start
        rate = computed / elapsed if elapsed > 0 and computed else 0.0
        eta = f", ETA {(self.total - self.done) / rate:.0f}s" if rate and self.done < self.total else ""
        suffix = f" ({event})" if event else ""
        print(f"{self.stage}: {self.done}/{self.total} units, {rate:.2f} units/s, {elapsed:.0f}s elapsed{eta}{suffix}",
              file=self.stream, flush=True)


def make_progress(quiet: bool = False) -> Progress:
    """A rich bar when stdout is a terminal, plain lines when it is not, nothing when quiet."""
    if quiet:
        return NullProgress()
    return RichProgress() if sys.stdout.isatty() else PlainProgress()
