"""Rich progress bars for long work; quiet when asked or when not attached to a terminal."""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

console = Console(stderr=True, width=None if sys.stderr.isatty() else 160)
out = Console(width=None if sys.stdout.isatty() else 160)  # command results (stdout); progress and errors go to stderr


def enabled() -> bool:
    if os.environ.get("METRICNET_PROGRESS", "") == "0":
        return False
    return sys.stderr.isatty() or os.environ.get("METRICNET_PROGRESS", "") == "1"


class _NullBar:
    def advance(self, n: float = 1) -> None:
        pass

    def update(self, **kw) -> None:
        pass


class _Bar:
    def __init__(self, progress: Progress, task):
        self.progress, self.task = progress, task

    def advance(self, n: float = 1) -> None:
        self.progress.advance(self.task, n)

    def update(self, **kw) -> None:
        self.progress.update(self.task, **kw)


@contextmanager
def bar(description: str, total: float | None):
    """``with bar("ingest", total=n) as b: ... b.advance()``"""
    if not enabled():
        yield _NullBar()
        return
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    ) as p:
        yield _Bar(p, p.add_task(description, total=total))
