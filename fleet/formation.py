"""The leader→follower graph: chains, trees and forests of pairs.

Each robot names at most one leader; roots have none.  ``order`` returns the
robots leaders-first, so one pass computes every follower's command after its
leader's (a follower of a follower uses its leader's current command as v_L, w_L).
Pure: no I/O.
"""

from __future__ import annotations

from collections.abc import Mapping


class FormationError(ValueError):
    """A graph problem, with the robot it concerns."""

    def __init__(self, robot: str, reason: str) -> None:
        super().__init__(reason)
        self.robot = robot
        self.reason = reason


def depths(leaders: Mapping[str, str | None]) -> dict[str, int]:
    """Each robot's number of leaders up to its root; FormationError for an unknown leader, a self-loop or a
    cycle.  Linear time: each robot is walked once."""
    for name, lead in leaders.items():
        if lead is None:
            continue
        if lead not in leaders:
            raise FormationError(name, f"unknown robot {lead!r}")
        if lead == name:
            raise FormationError(name, f"robot {name!r} cannot follow itself")
    depth: dict[str, int] = {}
    for start in leaders:
        if start in depth:
            continue
        path: list[str] = []
        on_path: dict[str, int] = {}
        cur: str | None = start
        while cur is not None and cur not in depth:
            if cur in on_path:
                cycle = " -> ".join([*path[on_path[cur] :], cur])
                raise FormationError(start, f"cycle in the formation: {cycle}")
            on_path[cur] = len(path)
            path.append(cur)
            cur = leaders[cur]
        d = -1 if cur is None else depth[cur]
        for n in reversed(path):
            d += 1
            depth[n] = d
    return depth


def check_graph(leaders: Mapping[str, str | None]) -> None:
    """Raise FormationError for an unknown leader, a self-loop or a cycle."""
    depths(leaders)


def order(leaders: Mapping[str, str | None]) -> list[str]:
    """Robots in leaders-first (topological) order, stable in the given order."""
    depth = depths(leaders)
    index = {n: i for i, n in enumerate(leaders)}
    return sorted(leaders, key=lambda n: (depth[n], index[n]))


def children(leaders: Mapping[str, str | None]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {n: [] for n in leaders}
    for n, lead in leaders.items():
        if lead is not None:
            out[lead].append(n)
    return out


def tree_text(leaders: Mapping[str, str | None], label: Mapping[str, str] | None = None) -> str:
    """The formation as an indented tree, one robot a line (roots first)."""
    kids = children(leaders)
    lines: list[str] = []

    def walk(n: str, prefix: str, last: bool, root: bool) -> None:
        extra = f"  {label[n]}" if label and n in label else ""
        if root:
            lines.append(f"{n}{extra}")
            child_prefix = ""
        else:
            lines.append(f"{prefix}{'└── ' if last else '├── '}{n}{extra}")
            child_prefix = prefix + ("    " if last else "│   ")
        for i, c in enumerate(kids[n]):
            walk(c, child_prefix, i == len(kids[n]) - 1, False)

    for n, lead in leaders.items():
        if lead is None:
            walk(n, "", True, True)
    return "\n".join(lines)
