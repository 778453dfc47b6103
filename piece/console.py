"""The console the commands print their tables on: stdout at the terminal's width, or 100 columns.

Written to a file or a pipe, rich renders at 80 columns, which wraps a table's cells, and wider
lines run past what a log, a CI page or a review shows. Keeping the width here keeps `kites run`
and the benchmarks alike.
"""

from __future__ import annotations

from rich.console import Console

WIDTH = 100  # columns of a table when stdout is not a terminal


def stdout_console() -> Console:
    """A Console on stdout: the terminal's own width, else WIDTH."""
    console = Console()
    return console if console.is_terminal else Console(width=WIDTH)
