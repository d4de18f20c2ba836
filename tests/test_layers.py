"""The direction of imports: the application (processes, CLI) uses the library, never the reverse,
and the pure modules import no I/O, no clock, no transport."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "fleet"

# The application layer: process loops, the supervisor and the command line.
APP = ("fleet.agents", "fleet.cli", "fleet.up", "fleet.rover_emulator")
# Pure math and logic: every engine runs these; they take time as an argument.
PURE = (
    "fleet.batch", "fleet.build", "fleet.chain", "fleet.control", "fleet.dynamics", "fleet.follower",
    "fleet.formation", "fleet.gcs_failsafe", "fleet.identify", "fleet.measure", "fleet.messages",
    "fleet.metric_defs", "fleet.model", "fleet.motion", "fleet.npops", "fleet.offset", "fleet.ops",
    "fleet.reconfig", "fleet.robot", "fleet.safety", "fleet.schedule", "fleet.sim", "fleet.supervise",
)  # fmt: skip
IO = {"zenoh", "socket", "time", "threading", "os", "subprocess", "selectors", "signal", "pathlib", "io",
      "foxglove", "mcap", "matplotlib", "pymavlink", "fleet.clock", "fleet.transport", "fleet.record"}  # fmt: skip


def _modules() -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for p in PKG.rglob("*.py"):
        rel = p.relative_to(PKG.parent).with_suffix("")
        name = ".".join(rel.parts).removesuffix(".__init__")
        found: set[str] = set()
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):  # function-level imports too
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add(node.module)
                found.update(f"{node.module}.{a.name}" for a in node.names)
        out[name] = found
    return out


MODULES = _modules()


def _is(mod: str, prefixes: tuple[str, ...] | set[str]) -> bool:
    return any(mod == p or mod.startswith(p + ".") for p in prefixes)


@pytest.mark.parametrize("name", sorted(n for n in MODULES if not _is(n, APP)))
def test_library_imports_nothing_of_the_application(name):
    bad = sorted(m for m in MODULES[name] if _is(m, APP))
    assert not bad, f"{name} imports the application layer: {bad}"


@pytest.mark.parametrize("name", PURE)
def test_pure_modules_do_no_io(name):
    bad = sorted(m for m in MODULES[name] if _is(m, IO))
    assert not bad, f"{name} is pure but imports {bad}"


def test_no_top_level_agents_package():
    assert not (PKG.parent / "agents").exists()  # the name of a published package; ours live in fleet.agents


def test_the_cli_knows_every_agent_kind():
    from fleet.agents.common import KINDS
    from fleet.cli import AGENT_KINDS

    assert AGENT_KINDS == KINDS  # `fleet agent KIND` takes its own parser for exactly these


@pytest.mark.system
def test_an_agent_process_imports_no_numpy_report_or_mavlink():
    """`fleet agent follower` (how fleet up starts an agent) loads only what it runs (docs/performance.md)."""
    import subprocess
    import sys

    probe = (
        "import sys, runpy, atexit\n"
        "heavy = ('numpy', 'matplotlib', 'pymavlink', 'fleet.report', 'fleet.record', 'fleet.rover_emulator')\n"
        "import fleet.agents.follower, fleet.build, fleet.scenario\n"  # what the agent then runs
        "atexit.register(lambda: print(sorted(m for m in heavy if m in sys.modules)))\n"
        "sys.argv = ['fleet', 'agent', 'follower', '--help']\n"
        "runpy.run_module('fleet.cli', run_name='__main__')\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout[-300:] + out.stderr[-300:]
