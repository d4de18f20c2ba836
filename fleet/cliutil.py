"""What every `fleet` subcommand shares: its one-line error, its output folder, its progress bar.

In the library layer (no subcommand imports `fleet.cli`, which imports them all): `fleet.cli`,
`fleet.compare` and `fleet.up` use it alike.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path


class CliError(Exception):
    """A bad option or output path: `fleet` prints ``error: <message>`` (one line) and exits 2."""


def out_dir(path: str | Path, flag: str = "--out") -> Path:
    """An output folder: created if missing; a clear error when it names an existing file."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise CliError(f"{flag} {p}: exists and is not a directory (give a folder, or remove the file)")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CliError(f"{flag} {p}: cannot create the folder: {e.strerror}") from None
    return p


# Work below this many robot-steps takes about two seconds or less (fleet sim): no progress bar.
PROGRESS_MIN_WORK = 50_000


@contextmanager
def progress_bar(label: str, total: int, work: int | None = None) -> Iterator[Callable[[int, int], None] | None]:
    """A ``progress(done, total)`` callback drawing rich's progress bar on stderr, or None when stderr is not
    a terminal or the work (default: total) is small."""
    if not sys.stderr.isatty() or (work if work is not None else total) < PROGRESS_MIN_WORK:
        yield None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=True,
    ) as prog:
        task = prog.add_task(label, total=max(total, 1))

        def update(done: int, _total: int) -> None:
            prog.update(task, completed=done)

        yield update
