"""Shared fixtures, and the test tiers (docs/testing.md).

Every test has exactly one tier:

- ``unit``: in-process only.  No process, no Zenoh session, no socket, no live server; while
  one runs (its fixtures included) those are refused, so a test in the wrong tier fails at
  once and says so.
- ``system``: starts real processes (``fleet up``, agents, the CLI, ruff), opens Zenoh
  sessions or TCP sockets.

``slow`` (> ~5 s on the 2-core CI machine) is additional, by ``@pytest.mark.slow`` on the test
(or on its module, ``pytestmark``), or a row in ``SLOW`` for a file that does not import pytest.

A test's tier is, first, its own ``@pytest.mark.unit`` / ``@pytest.mark.system``; then
``system`` if it takes the ``fleet_cmd`` fixture (it runs the CLI as a process); then its
file's tier in ``FILE_TIERS``.  A test file not in the table is a collection error: give it a
row.  ``python -m pytest`` runs every tier; ``-m unit`` or ``-m "not slow"`` select.
"""

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"

TIERS = ("unit", "system")

# The tier of each file's tests.  "(mixed)": the file's other tier is marked on its tests.
FILE_TIERS = {
    "test_animate.py": "unit",  # (mixed) the CLI test takes fleet_cmd
    "test_batch.py": "unit",
    "test_chains.py": "unit",
    "test_chains_fleet.py": "slow",
    "test_compare_cli.py": "unit",  # the CLI's main() in-process
    "test_compose.py": "unit",
    "test_control.py": "unit",
    "test_convergence.py": "unit",
    "test_display.py": "unit",
    "test_dynamics.py": "unit",  # the CLI's main() in-process
    "test_follower_logic.py": "unit",  # agents' runtime on a fake Zenoh session
    "test_foxglove.py": "unit",
    "test_gcs_failsafe.py": "unit",
    "test_geo.py": "unit",
    "test_laws.py": "unit",
    "test_layers.py": "unit",  # (mixed) an agent process's imports: system
    "test_live_view.py": "system",
    "test_mavlink_failsafe.py": "system",
    "test_mavlink_emulator.py": "unit",  # (mixed) the emulator over TCP and as a process: system
    "test_mavlink_fleet.py": "system",
    "test_mavlink_link.py": "system",  # (mixed) LinkState, pose, AckRetry and Commander alone: unit
    "test_mavlink_scenario.py": "unit",  # (mixed) the CLI's exit codes: system
    "test_mavlink_signing.py": "system",
    "test_measure.py": "unit",
    "test_model.py": "unit",
    "test_multihost.py": "system",  # network namespaces, a proxy, fleets over them
    "test_multihost_proxy.py": "system",  # the proxy as a process on loopback
    "test_multihost_secure.py": "system",
    "test_record_memory.py": "unit",
    "test_reconfig.py": "unit",
    "test_reconfig_fleet.py": "system",
    "test_report.py": "unit",
    "test_scenario_errors.py": "unit",  # (mixed) the CLI tests take fleet_cmd
    "test_scenario_fuzz.py": "unit",
    "test_secure.py": "system",
    "test_secure_keys.py": "unit",  # (mixed) the process test takes fleet_cmd
    "test_safety.py": "unit",
    "test_safety_fleet.py": "system",
    "test_schedule.py": "unit",
    "test_sitl_homes.py": "unit",
    "test_supervision.py": "system",  # one mixed fleet under fleet up (emulated rover, sim robots), two short ones
    "test_supervision_unit.py": "unit",
    "test_sim.py": "unit",  # (mixed) the CLI test takes fleet_cmd
    "test_style.py": "system",  # runs ruff
    "test_transport.py": "system",  # (mixed) the key layout alone: unit
    "test_untrusted_unit.py": "unit",
    "test_untrusted_fleet.py": "system",
    "test_lost_counts.py": "unit",
    "test_lost_messages.py": "system",
    "test_repair.py": "system",
    "test_repair_cut.py": "unit",
    "test_zenoh_config.py": "unit",  # (mixed) the CLI's errors take fleet_cmd
    "test_zenoh_fleet.py": "system",
}

# Slow tests in files that do not import pytest (elsewhere: @pytest.mark.slow on the test).
SLOW = {
    "tests/test_animate.py::test_fleet_plot_animate_cli",  # renders a GIF in a CLI process: ~14 s
}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    untiered: set[str] = set()
    for item in items:
        if item.nodeid.split("[")[0] in SLOW:
            item.add_marker("slow")
        own = {m.name for m in item.iter_markers() if m.name in TIERS}
        if len(own) > 1:
            raise pytest.UsageError(f"{item.nodeid}: marked both unit and system; a test has one tier")
        if own:
            continue
        tier = "system" if "fleet_cmd" in getattr(item, "fixturenames", ()) else FILE_TIERS.get(item.path.name)
        if tier is None:
            untiered.add(item.path.name)
            continue
        item.add_marker(tier)
    if untiered:
        raise pytest.UsageError(
            f"no test tier for {', '.join(sorted(untiered))}: add a row to FILE_TIERS in tests/conftest.py "
            "(unit: in-process only; system: processes, Zenoh sessions, sockets; see docs/testing.md)"
        )


# --------------------------------------------------------------------------- the unit tier starts nothing


def _refuse(item: pytest.Item, what: str):
    def refused(*_a, **_k):
        pytest.fail(
            f"{item.nodeid} is a unit test but {what}: mark it @pytest.mark.system "
            "(or move it to a system file; docs/testing.md)",
            pytrace=False,
        )

    return refused


def _guard(item: pytest.Item) -> pytest.MonkeyPatch:
    mp = pytest.MonkeyPatch()
    mp.setattr(subprocess.Popen, "__init__", _refuse(item, "starts a process"))
    mp.setattr(os, "system", _refuse(item, "starts a process"))
    mp.setattr(os, "fork", _refuse(item, "forks"))
    for name in ("bind", "connect", "connect_ex"):
        orig = getattr(socket.socket, name)
        refused = _refuse(item, f"opens a network socket (socket.{name})")

        def check(self, *a, _orig=orig, _refused=refused, **k):
            if self.family in (socket.AF_INET, socket.AF_INET6):
                _refused()
            return _orig(self, *a, **k)

        mp.setattr(socket.socket, name, check)
    zenoh = sys.modules.get("zenoh")
    if zenoh is not None:
        mp.setattr(zenoh, "open", _refuse(item, "opens a Zenoh session"))
    fox = sys.modules.get("foxglove")
    if fox is not None and hasattr(fox, "start_server"):
        mp.setattr(fox, "start_server", _refuse(item, "starts a live server"))
    return mp


def _guarded(item):
    """Around a unit test's setup and call: what it may not start is refused (``_guard``)."""
    mp = _guard(item) if item.get_closest_marker("unit") else None
    try:
        yield
    finally:
        if mp is not None:
            mp.undo()


pytest_runtest_setup = pytest.hookimpl(hookwrapper=True)(_guarded)
pytest_runtest_call = pytest.hookimpl(hookwrapper=True)(_guarded)


# --------------------------------------------------------------------------- fixtures


@pytest.fixture
def fleet_cmd():
    """The `fleet` CLI as a subprocess argv prefix, using this interpreter (a test that takes it is ``system``)."""
    return [sys.executable, "-m", "fleet.cli"]


@pytest.fixture
def env():
    e = dict(os.environ)
    e.setdefault("MPLBACKEND", "Agg")
    return e
