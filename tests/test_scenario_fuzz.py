"""Scenario fuzzing: random mutations of the shipped configs each end in exit 0 or exit 2 with one line.

Mutations (hypothesis, derandomized, no shrinking, so the test is bounded and repeatable): a value
set to an extreme or a wrong type, a key deleted, a key duplicated, a value nested deep, the text
truncated, garbage inserted.  Each mutated file goes through `fleet check` in-process (the CLI's
``main``); a valid one also runs a few steps of the simulator.  A handful go through a real process.
"""

import contextlib
import io
import math
import random
import subprocess
import tempfile
import time
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from conftest import CONFIGS
from fleet import cli, scenario, sim

SHIPPED = sorted(CONFIGS.rglob("*.yaml"))
TEXTS = {p: p.read_text() for p in SHIPPED}
EXTREMES = [
    1e308,
    -1e308,
    math.inf,
    -math.inf,
    math.nan,
    0,
    -1,
    1e-12,
    1e9,
    10**30,
    2**63,
    True,
    False,
    None,
    "",
    "x" * 5000,
    "-f1",
    "--help",
    "7*pi/4",
    "(" * 60 + "1" + ")" * 60,
    "9**9**9",
    "-" * 100 + "1",
    "1/0",
    "2",
    [],
    {},
    [[[[1]]]],
    {"a": {"b": {"c": 1}}},
    "nan",
    "inf",
    1.5,
    -0.0,
]
GARBAGE = ["\x00", ": : :", "- [", "{", "\t", "&a", "*a", "!!python/object:os.system", "'''", "\ufeff", "%YAML 9"]
TIME_BOUND = 10.0  # seconds per file through `fleet check` (~0.01 s here; generous for a loaded machine)


def _paths(node, prefix=()):
    """Every (path to a value) in a YAML document."""
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))


def _get(d, path):
    for p in path:
        d = d[p]
    return d


@st.composite
def mutated(draw):
    src = draw(st.sampled_from(SHIPPED))
    text = TEXTS[src]
    data = yaml.safe_load(text)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["set", "set", "set", "delete", "nest", "duplicate", "truncate", "garbage"]))
        if op in ("truncate", "garbage", "duplicate"):
            text = yaml.safe_dump(data, sort_keys=False) if data is not None else text
            lines = text.splitlines(keepends=True)
            if op == "truncate":
                text = text[: draw(st.integers(0, len(text)))]
            elif op == "garbage":
                at = draw(st.integers(0, len(text)))
                text = text[:at] + draw(st.sampled_from(GARBAGE)) + text[at:]
            elif lines:
                i = draw(st.integers(0, len(lines) - 1))
                lines.insert(i, lines[i])
                text = "".join(lines)
            try:
                data = yaml.safe_load(text)
            except yaml.YAMLError:
                return text  # broken YAML: no further structural mutation
            if not isinstance(data, dict | list):
                return text
            continue
        if not isinstance(data, dict | list):
            break
        paths = [p for p in _paths(data) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = _get(data, path[:-1])
        key = path[-1]
        if op == "set":
            parent[key] = draw(st.sampled_from(EXTREMES))
        elif op == "delete":
            del parent[key]
        else:  # nest
            v = parent[key]
            for _ in range(draw(st.integers(1, 40))):
                v = [v] if draw(st.booleans()) else {"k": v}
            parent[key] = v
    try:
        return yaml.safe_dump(data, sort_keys=False)
    except (yaml.YAMLError, RecursionError):
        return text


def _check(path: Path) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = cli.main(["check", str(path)])
    return rc, out.getvalue(), err.getvalue()


@settings(
    max_examples=200,
    derandomize=True,
    phases=[Phase.explicit, Phase.generate],  # no shrinking: bounded time
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)
@given(text=mutated())
def test_mutated_configs_exit_0_or_2_with_one_line(text):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "mutated.yaml"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        t0 = time.perf_counter()
        rc, out, err = _check(path)
        assert time.perf_counter() - t0 < TIME_BOUND
        if rc == 0:
            assert err == "" and "valid scenario" in out
            sc = scenario.load(path)  # and what check accepts, the simulator runs
            sim.Simulator(sc).run(duration=min(sc.duration, 20 * sc.step))
        else:
            lines = err.splitlines()
            assert rc == 2 and len(lines) == 1 and lines[0].startswith(f"error: {path}"), err
            assert len(lines[0]) < 2000


def _few(n: int) -> list[str]:
    """n deterministic mutations (plain random, seeded), for the process test."""
    rng = random.Random(12)
    out = []
    for i in range(n):
        data = yaml.safe_load(TEXTS[SHIPPED[i % len(SHIPPED)]])
        path = rng.choice([p for p in _paths(data) if p])
        _get(data, path[:-1])[path[-1]] = rng.choice(EXTREMES)
        out.append(yaml.safe_dump(data, sort_keys=False))
    out.append(TEXTS[SHIPPED[0]][: len(TEXTS[SHIPPED[0]]) // 2] + "\x00")
    return out


@pytest.mark.parametrize("i", range(6))
def test_mutated_configs_through_a_process(tmp_path, fleet_cmd, env, i):
    path = tmp_path / f"m{i}.yaml"
    path.write_text(_few(6)[i])
    p = subprocess.run([*fleet_cmd, "check", str(path)], capture_output=True, text=True, env=env, timeout=90)
    assert "Traceback" not in p.stderr
    if p.returncode != 0:
        assert p.returncode == 2 and len(p.stderr.splitlines()) == 1, p.stderr
