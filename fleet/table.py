"""Tables for the terminal (rich), shared by `fleet report`, `fleet compare` and `fleet up`."""

from __future__ import annotations


def print_table(headers: list[str], rows: list[list[str]], title: str = "") -> None:
    """One table; text columns (follower, leader, law) left-aligned, numbers right-aligned."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title or None)
    for h in headers:
        table.add_column(h, justify="left" if h in ("follower", "leader", "law") else "right")
    for r in rows:
        table.add_row(*r)
    Console(width=max(120, sum(len(h) + 3 for h in headers))).print(table)
