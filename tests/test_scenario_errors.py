"""Broken scenarios: `fleet check` and `fleet sim` exit 2 with one line naming file, field and reason."""

import copy
import math
import subprocess

import pytest
import yaml

from conftest import CONFIGS
from fleet import scenario

BASE = yaml.safe_load((CONFIGS / "chain5.yaml").read_text())


def mutate(fn):
    d = copy.deepcopy(BASE)
    fn(d)
    return yaml.safe_dump(d, sort_keys=False)


def _set(path, value):
    def f(d):
        node = d
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value

    return f


def _cycle(d):
    d["robots"][0]["leader"] = "f4"
    d["robots"][0].pop("motion")
    d["robots"][0]["offset"] = {"l": 1.5, "phi": 0.0}


def _dup(d):
    d["robots"][2]["name"] = "f1"


CASES = [
    # (id, file text or None for a missing file, expected substrings of the message)
    ("missing", None, ["no such file"]),
    ("empty", "", ["empty"]),
    ("not-yaml", "robots: [a, b\n  step: : :\n", ["not valid YAML"]),
    ("list-doc", "- 1\n- 2\n", ["want a mapping"]),
    ("scalar-doc", "just a string\n", ["want a mapping"]),
    ("unknown-top-key", mutate(_set(["stepp"], 0.01)), ["stepp", "unknown key"]),
    ("unknown-robot-key", mutate(_set(["robots", 1, "offest"], {"l": 1})), ["robots.1.offest", "unknown key"]),
    ("unknown-gain-key", mutate(_set(["control", "gains", "k4"], 1.0)), ["control.gains.k4", "unknown key"]),
    ("nan-gain", mutate(_set(["control", "gains", "k1"], math.nan)), ["control.gains.k1", "finite"]),
    ("negative-gain", mutate(_set(["control", "gains", "k3"], -1.0)), ["control.gains.k3", "greater than 0"]),
    ("k2-le-k3", mutate(_set(["control", "gains", "k2"], 1.5)), ["control.gains", "k2 must be greater than k3"]),
    ("ld-zero", mutate(_set(["robots", 2, "offset", "l"], 0.0)), ["robots.2.offset.l", "greater than 0"]),
    ("ld-negative", mutate(_set(["robots", 3, "offset", "l"], -1.5)), ["robots.3.offset.l", "greater than 0"]),
    ("unknown-leader", mutate(_set(["robots", 2, "leader"], "f9")), ["robots.2.leader", "unknown robot 'f9'"]),
    ("cycle", mutate(_cycle), ["leader", "cycle"]),
    ("duplicate-name", mutate(_dup), ["robots.2.name", "duplicate robot name 'f1'"]),
    ("bad-number", mutate(_set(["robots", 1, "offset", "phi"], "5*pie/4")), ["robots.1.offset.phi", "not a number"]),
]


@pytest.mark.parametrize("command", ["check", "sim"])
@pytest.mark.parametrize(("case_id", "text", "expect"), CASES, ids=[c[0] for c in CASES])
def test_broken_scenario_exits_2_with_one_clear_line(tmp_path, fleet_cmd, env, command, case_id, text, expect):
    path = tmp_path / f"{case_id}.yaml"
    if text is not None:
        path.write_text(text)
    argv = [*fleet_cmd, command, str(path)]
    if command == "sim":
        argv += ["--out", str(tmp_path / "out")]
    p = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    msg = lines[0]
    assert "Traceback" not in p.stderr and "Traceback" not in p.stdout
    assert str(path) in msg
    for s in expect:
        assert s in msg, msg
    assert not (tmp_path / "out" / "run.mcap").exists()


def test_error_names_the_line():
    text = (CONFIGS / "chain5.yaml").read_text().replace("leader: f1\n", "leader: f9\n", 1)
    with pytest.raises(scenario.ScenarioError) as ei:
        scenario.parse(text, "chain5.yaml")
    line = next(i for i, ln in enumerate(text.splitlines(), 1) if "leader: f9" in ln)
    assert str(ei.value) == f"chain5.yaml:{line}: robots.2.leader: unknown robot 'f9'"


def test_valid_configs_load():
    for p in sorted(CONFIGS.rglob("*.yaml")):
        scenario.load(p)


def test_check_prints_the_tree(fleet_cmd, env):
    p = subprocess.run([*fleet_cmd, "check", str(CONFIGS / "chain5.yaml")], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    assert "└── f4" in p.stdout and "leader" in p.stdout.splitlines()[1]


# --------------------------------------------------------------------------- untrusted input (issue 12)


def _robots(n: int, chain: bool, safety: bool = True):
    def f(d):
        d["robots"] = [d["robots"][0]] + [
            {"name": f"r{i}", "leader": f"r{i - 1}" if chain and i else "leader", "offset": {"l": 1.0 + 0.01 * i}}
            for i in range(n - 1)
        ]
        d.setdefault("safety", {})["enabled"] = safety

    return f


def _append(text: str):
    return (CONFIGS / "chain5.yaml").read_text() + text


BOUND_CASES = [
    # (id, file text, expected substrings of the one line)
    ("duration-1e308", mutate(_set(["duration"], 1e308)), ["duration", "less than or equal to 100000"]),
    ("duration-minus-1e308", mutate(_set(["duration"], -1e308)), ["duration", "greater than 0"]),
    ("offset-l-1e308", mutate(_set(["robots", 1, "offset", "l"], 1e308)), ["robots.1.offset.l", "1000000"]),
    ("initial-x-1e308", mutate(_set(["robots", 0, "initial", "x"], -1e308)), ["robots.0.initial.x", "-1000000"]),
    ("phi-rate-1e308", mutate(_set(["robots", 1, "offset", "phi_rate"], 1e308)), ["offset.phi_rate", "100"]),
    (
        "motion-v-1e308",
        mutate(_set(["robots", 0, "motion"], {"kind": "constant", "v": 1e308})),
        ["robots.0.motion.v", "100"],
    ),
    ("nested-expression", mutate(_set(["robots", 1, "offset", "phi"], "(" * 500 + "1" + ")" * 500)), ["phi"]),
    ("deep-expression", mutate(_set(["robots", 1, "offset", "phi"], "-" * 150 + "1")), ["phi", "nested deeper"]),
    ("huge-power", mutate(_set(["robots", 1, "offset", "phi"], "9**9**9")), ["phi", "not a number"]),
    ("nested-yaml", "robots: " + "[" * 5000 + "]" * 5000 + "\n", ["nested deeper than"]),
    ("nested-yaml-block", "robots:\n" + "".join("  " * i + "- \n" for i in range(200)), ["nested deeper than"]),
    ("5000-digit-int", _append("record_every: " + "9" * 5000 + "\n"), ["more than 20 digits"]),
    (
        "neighbour-rate-too-slow",
        mutate(_set(["fleet"], {"neighbour_rate_hz": 3.0})),
        ["fleet", "neighbour_rate_hz 3 is too slow for stale_after 0.5 s", "at least 4 Hz"],
    ),
    ("10kB-name", mutate(_set(["robots", 0, "name"], "a" * 10_000)), ["robots.0.name", "at most 64"]),
    ("name-dash-f1", mutate(_set(["robots", 0, "name"], "-f1")), ["robots.0.name", "[A-Za-z][A-Za-z0-9_]*"]),
    ("name-help", mutate(_set(["robots", 0, "name"], "--help")), ["robots.0.name", "[A-Za-z][A-Za-z0-9_]*"]),
    ("name-newline", mutate(_set(["robots", 0, "name"], "f\n")), ["robots.0.name"]),
    ("duration-1e9", mutate(_set(["duration"], 1e9)), ["duration", "100000"]),
    ("step-1e-12", mutate(_set(["step"], 1e-12)), ["step", "0.00001"]),
    ("steps-per-run", mutate(lambda d: d.update(step=1e-5, duration=1e3)), ["duration", "at most 1e+07"]),
    ("chain-300", mutate(_robots(301, chain=True)), ["leader", "at most 100 deep"]),
    ("chain-3000", mutate(_robots(3001, chain=True)), ["robots", "at most 1000"]),
    ("step-true", mutate(_set(["step"], True)), ["step", "want a number, got true"]),
    ("record-every-string", mutate(_set(["record_every"], "2")), ["record_every", "valid integer"]),
    ("safety-enabled-string", mutate(_set(["safety"], {"enabled": "yes"})), ["safety.enabled", "boolean"]),
    ("seed-negative", mutate(_set(["measurement"], {"seed": -1})), ["measurement.seed", "greater than or equal"]),
    ("duplicate-key", _append("step: 0.01\n"), [": step: duplicate key (first on line"]),
    ("alias", "a: &x 1\nrobots: *x\n", ["aliases"]),
    ("namespace-dash", mutate(_set(["fleet"], {"namespace": "-f1"})), ["fleet.namespace", "pattern"]),
]


def _step_longer_than_duration():
    return mutate(lambda d: d.update(step=0.5, duration=0.1))


def _run_main(argv, capsys):
    from fleet import cli

    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize("command", ["check", "sim"])
@pytest.mark.parametrize(("case_id", "text", "expect"), BOUND_CASES, ids=[c[0] for c in BOUND_CASES])
def test_untrusted_scenario_exits_2_with_one_line(tmp_path, capsys, command, case_id, text, expect):
    """In-process through the CLI's main (fast); the subprocess tests below cover the real exit status."""
    path = tmp_path / f"{case_id}.yaml"
    path.write_text(text)
    argv = [command, str(path)] + (["--out", str(tmp_path / "out")] if command == "sim" else [])
    rc, _out, err = _run_main(argv, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1, err
    assert lines[0].startswith(f"error: {path}") and len(lines[0]) < 600, lines[0]
    for s in expect:
        assert s in lines[0], lines[0]
    assert not (tmp_path / "out" / "run.mcap").exists()


def test_step_longer_than_duration_blames_step(tmp_path, capsys):
    path = tmp_path / "s.yaml"
    path.write_text(_step_longer_than_duration())
    rc, _, err = _run_main(["check", str(path)], capsys)
    line = next(i for i, ln in enumerate(path.read_text().splitlines(), 1) if ln.startswith("step:"))
    assert rc == 2 and err.strip() == f"error: {path}:{line}: step: step 0.5 s is longer than the duration 0.1 s"


def test_number_strings_still_accepted():
    sc = scenario.parse(mutate(_set(["robots", 1, "offset", "phi"], "7*pi/4")))
    assert sc.robots[1].offset is not None and sc.robots[1].offset.phi == pytest.approx(7 * math.pi / 4)
    sc = scenario.parse(mutate(_set(["step"], "1/100")))
    assert sc.step == pytest.approx(0.01)


def test_graph_check_is_linear():
    import time

    from fleet import formation

    n = 100_000
    leaders = {f"r{i}": (f"r{i - 1}" if i else None) for i in range(n)}
    t0 = time.perf_counter()
    assert formation.depths(leaders)[f"r{n - 1}"] == n - 1
    assert formation.order(leaders)[-1] == f"r{n - 1}"
    assert time.perf_counter() - t0 < 10.0  # ~0.2 s; the old check took 22 s at 1000 deep
    leaders["r0"] = f"r{n - 1}"
    with pytest.raises(formation.FormationError, match="cycle"):
        formation.check_graph(leaders)


@pytest.mark.parametrize("command", ["sim", "compare", "sweep"])
def test_out_naming_a_file_is_one_line(tmp_path, capsys, command):
    f = tmp_path / "afile"
    f.write_text("keep me")
    extra = ["--samples", "2"] if command == "sweep" else []
    rc, _, err = _run_main([command, str(CONFIGS / "chain5.yaml"), "--out", str(f), *extra], capsys)
    assert rc == 2 and err.count("\n") == 1 and "exists and is not a directory" in err, err
    assert f.read_text() == "keep me"


def test_plot_out_naming_a_file_is_one_line(tmp_path, capsys):
    from fleet import cli

    assert cli.main(["sim", str(CONFIGS / "chain5.yaml"), "--out", str(tmp_path / "r"), "--no-figures"]) == 0
    f = tmp_path / "afile"
    f.write_text("x")
    capsys.readouterr()
    rc, _, err = _run_main(["plot", str(tmp_path / "r" / "run.mcap"), "--out", str(f)], capsys)
    assert rc == 2 and err.count("\n") == 1 and "exists and is not a directory" in err, err


@pytest.mark.parametrize("value", ["inf", "nan", "-1", "1e9"])
def test_duration_flag_bounded(tmp_path, capsys, value):
    rc, _, err = _run_main(["sim", str(CONFIGS / "chain5.yaml"), "--out", str(tmp_path), f"--duration={value}"], capsys)
    assert rc == 2 and err.count("\n") == 1 and "--duration" in err, err


def test_star_of_1000_refused_by_sim_not_by_check(tmp_path, capsys):
    path = tmp_path / "star.yaml"
    path.write_text(mutate(_robots(1000, chain=False)))
    assert _run_main(["check", str(path)], capsys)[0] == 0
    rc, _, err = _run_main(["sim", str(path), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and err.count("\n") == 1 and "pair-steps" in err, err


def test_simulator_progress_callback():
    from fleet import sim

    sc = scenario.load(CONFIGS / "chain5.yaml")
    calls: list[tuple[int, int]] = []
    sim.Simulator(sc).run(duration=1.0, progress=lambda k, n: calls.append((k, n)), progress_every=30)
    assert calls[0] == (0, 100) and calls[-1] == (100, 100)
    assert [k for k, _ in calls[:-1]] == list(range(0, 101, 30))


# The hangs and the non-regular files, through a real process with a time bound.
def _fifo(tmp_path):
    import os

    p = tmp_path / "fifo.yaml"
    os.mkfifo(p)
    return p


def _big(tmp_path):
    p = tmp_path / "big.yaml"
    with p.open("wb") as f:
        f.truncate(30_000_000)
    return p


def _text(text):
    def make(tmp_path):
        p = tmp_path / "s.yaml"
        p.write_text(text)
        return p

    return make


PROCESS_CASES = [
    ("duration-1e9", "sim", _text(mutate(_set(["duration"], 1e9))), "duration"),
    ("step-1e-12", "sim", _text(mutate(_set(["step"], 1e-12))), "step"),
    ("star-1000", "sim", _text(mutate(_robots(1000, chain=False))), "pair-steps"),
    ("chain-300", "sim", _text(mutate(_robots(301, chain=True))), "deep"),
    ("chain-3000", "check", _text(mutate(_robots(3001, chain=True))), "robots"),
    ("30MB", "check", _big, "at most 1000000 bytes"),
    ("fifo", "check", _fifo, "FIFO"),
    ("dir", "check", lambda tmp_path: tmp_path, "directory"),
]


@pytest.mark.parametrize(("case_id", "command", "make", "expect"), PROCESS_CASES, ids=[c[0] for c in PROCESS_CASES])
def test_no_hang_one_line(tmp_path, fleet_cmd, env, case_id, command, make, expect):
    import time

    path = make(tmp_path)
    argv = [*fleet_cmd, command, str(path)] + (["--out", str(tmp_path / "out")] if command == "sim" else [])
    t0 = time.monotonic()
    p = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=90)
    assert time.monotonic() - t0 < 60  # ~1-3 s; generous for a loaded 2-core machine
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and expect in lines[0], p.stderr
    assert "Traceback" not in p.stderr


def test_version(fleet_cmd, env):
    p = subprocess.run([*fleet_cmd, "--version"], capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 0 and p.stdout.startswith("fleet "), p.stdout + p.stderr


def test_check_into_a_closed_pipe_is_quiet(tmp_path, fleet_cmd, env):
    """`fleet check | head -1`: the reader goes away; no BrokenPipeError traceback."""
    path = tmp_path / "wide.yaml"
    path.write_text(mutate(_robots(1000, chain=False)))
    p = subprocess.Popen([*fleet_cmd, "check", str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    assert p.stdout is not None and p.stderr is not None
    p.stdout.readline()
    p.stdout.close()
    err = p.stderr.read().decode()
    assert p.wait(timeout=60) in (0, 141), err
    assert "Traceback" not in err and "BrokenPipe" not in err, err
