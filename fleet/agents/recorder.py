"""recorder: writes the fleet's pose and formation messages to ``DIR/run.mcap``.

Topic = ``/`` + Zenoh key, JSON payloads as received, log_time = wall-clock receive
time [ns since the Unix epoch] (kept non-decreasing per channel); the publisher's own
stamp stays in the payload (``stamp_ns``).  The callback only queues; the main loop
writes, adds the Foxglove scene (``/fleet/scene``, ``/fleet/tf``, fleet.foxglove) every
``SCENE_S`` and flushes the MCAP every ``FLUSH_S`` so a SIGKILLed recorder still leaves a
readable file (``record.read`` accepts one cut short).  On SIGINT/SIGTERM
(``Runtime.session``) it undeclares its token and subscribers, then drains the queue and
finishes the file.
"""

from __future__ import annotations

import collections
import contextlib
import sys
import time
from pathlib import Path

import orjson

from fleet import record
from fleet.agents.common import AgentConfig, ExitStep, Runtime, cli
from fleet.foxglove import SceneState

FLUSH_S = 0.25
SCENE_S = 0.1  # Foxglove scene (fleet.foxglove) at 10 Hz beside the contract's channels
CHUNK_BYTES = 64 * 1024


def main(cfg: AgentConfig) -> int:
    sc, clock = cfg.scenario, cfg.clock
    rt = Runtime(cfg)
    keys = rt.keys
    assert cfg.out is not None
    cfg.out.mkdir(parents=True, exist_ok=True)
    path = cfg.out / "run.mcap"
    inbox: collections.deque[tuple[str, bytes, int]] = collections.deque()

    def on_msg(sample) -> None:  # tiny: stamp and queue
        inbox.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    written = 0
    with rt.session("for the recorder") as s:
        rt.undeclare_at_exit(s.declare_subscriber(keys.all_pose, on_msg))
        rt.undeclare_at_exit(s.declare_subscriber(keys.all_formation, on_msg))
        rt.stats_at_exit(lambda: {"written": written, "path": str(path)})
        rt.declare_token(s)
        start = rt.wait_start()
        if start is None:
            return 0
        meta = {
            "source": "fleet up",
            "scenario": sc.name,
            "scenario_path": cfg.scenario_path,
            "start_ns": str(round(start * 1e9)),
            "namespace": sc.fleet.namespace,
            "control_rate_hz": repr(sc.fleet.control_rate_hz),
            "latency_compensation": str(sc.fleet.latency_compensation).lower(),
        }
        with contextlib.suppress(OSError):
            meta["scenario_yaml"] = Path(cfg.scenario_path).read_text(encoding="utf-8")
        last_log: dict[str, int] = {}
        w = record.McapWriter(path, namespace=sc.fleet.namespace, metadata=meta, chunk_size=CHUNK_BYTES)
        scene = SceneState()

        def write(key: str, data: bytes, log_ns: int) -> tuple[str, str]:
            """Write one message (log_time kept non-decreasing per channel); its robot and kind."""
            nonlocal written
            robot, kind = keys.split(key)
            log_ns = max(log_ns, last_log.get(key, 0))
            last_log[key] = log_ns
            w.write(robot, kind, data, log_ns)
            written += 1
            return robot, kind

        def finish() -> None:  # after the subscribers are gone: what arrived before, then the file's end
            while inbox:
                write(*inbox.popleft())
            w.close()

        rt.on_exit(ExitStep.CLOSE, finish)
        next_flush = clock.now() + FLUSH_S
        next_scene = clock.now()
        while rt.check():
            rt.wake.wait(0.02)
            rt.wake.clear()
            while inbox:
                key, data, log_ns = inbox.popleft()
                robot, kind = write(key, data, log_ns)
                with contextlib.suppress(ValueError, KeyError, TypeError):
                    d = orjson.loads(data)
                    if kind == "pose":
                        scene.pose(robot, d)
                    else:
                        scene.formation(robot, d)
            if clock.now() >= next_scene:
                t_ns = max(time.time_ns(), last_log.get("_scene", 0))
                built = scene.build(t_ns)
                if built is not None:
                    w.foxglove(t_ns, *built)
                    last_log["_scene"] = t_ns
                next_scene = clock.now() + SCENE_S
            if clock.now() >= next_flush:
                w.flush()
                next_flush = clock.now() + FLUSH_S
        return 0


if __name__ == "__main__":
    sys.exit(cli("recorder"))
