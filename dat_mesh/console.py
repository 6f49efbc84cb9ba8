"""The terminal: consoles, progress bars, table fitting and number formatting (rich), quiet
when not a terminal.

A leaf: it imports nothing of the project, so every layer may print through it (the
supervisor's progress bar, the report's and compare's tables) without importing upward. The
tables of a run's summary are in :mod:`dat_mesh.results.tables`."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

console = Console(stderr=False)
err_console = Console(stderr=True)


@contextlib.contextmanager
def progress_bar(label: str, total: int, enabled: bool = True) -> Iterator:
    """Yields ``update(done, total, **fields)``; draws a bar on a terminal, nothing otherwise."""
    if not enabled or not sys.stderr.isatty():
        yield lambda done, total=total, **kw: None
        return
    prog = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                    TextColumn("{task.completed}/{task.total}"), TextColumn("{task.fields[info]}"),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=err_console,
                    transient=False)
    with prog:
        task = prog.add_task(label, total=total, info="")

        def update(done: int, total: int = total, info: str = "") -> None:
            prog.update(task, completed=done, total=total, info=info)

        yield update


def fit(t: Table) -> Table:
    """Make ``t`` at least as wide as its title and each caption line (up to the terminal's
    width), so that rich does not wrap them mid-phrase to the width of the columns."""
    from rich.text import Text

    texts = [t.title, *(str(t.caption).splitlines() if t.caption else [])]
    widest = max((Text.from_markup(x).cell_len for x in texts if isinstance(x, str)), default=0)
    t.min_width = min(console.width, max(t.min_width or 0, widest + 4))
    return t


def fmt(v: object, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)
