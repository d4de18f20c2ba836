"""foxglove_live: serves the running fleet to Foxglove over its WebSocket protocol.

Subscribes to every robot's pose and every follower's formation record over Zenoh
and, through the ``foxglove-sdk`` WebSocket server (loopback by default), publishes

- ``/fleet/scene`` and ``/fleet/tf``: the 3D scene of fleet.foxglove (robots, slots,
  trails), 10 times a second;
- ``/fleet/<robot>/pose`` and ``/fleet/<follower>/formation``: the JSON messages as
  they arrive, with the recording's jsonschema, so Foxglove's Plot panel plots any field.

Open Foxglove, "Open connection", ``ws://127.0.0.1:8765``.  The Zenoh callbacks only
store the latest message; the loop does the encoding and sending.

Only the contract is passed on: a message of a robot not in the scenario, or one that does not
decode (``messages.decode_pose`` / ``decode_formation``: types, finite, ranges), is dropped and
counted (``rejected`` in the stats, a log line at most every 5 s); the scene skips what it
cannot draw.
"""

from __future__ import annotations

import collections
import contextlib
import sys
import time

import foxglove
import orjson

from fleet import messages, record
from fleet.agents.common import AgentConfig, ExitStep, Runtime, cli
from fleet.foxglove import SceneState, schemas

SCENE_S = 0.1


def main(cfg: AgentConfig) -> int:
    sc = cfg.scenario
    rt = Runtime(cfg)
    keys = rt.keys
    ns = sc.fleet.namespace
    inbox: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=10_000)

    def on_msg(sample) -> None:  # tiny: queue only
        inbox.append((str(sample.key_expr), sample.payload.to_bytes()))

    json_schemas = record.json_schemas()
    server = foxglove.start_server(name=f"fleet {sc.name}", host=cfg.host, port=cfg.port)
    print(f"foxglove_live: serving ws://{cfg.host}:{server.port}", flush=True)
    fox = {t: foxglove.Channel(f"/{ns}/{t}", schema=s, message_encoding="protobuf") for t, s in schemas().items()}
    chans: dict[str, foxglove.Channel] = {}
    scene = SceneState()
    sent = 0
    robots = {r.name for r in sc.robots}
    decode = {"pose": messages.decode_pose, "formation": messages.decode_formation}
    rt.on_exit(ExitStep.CLOSE, server.stop)
    rt.stats_at_exit(lambda: {"scenes_sent": sent, "port": server.port, "rejected": rt.rejects.count})
    with rt.session("for the Foxglove live view") as s:
        rt.undeclare_at_exit(s.declare_subscriber(keys.all_pose, on_msg))
        rt.undeclare_at_exit(s.declare_subscriber(keys.all_formation, on_msg))
        rt.declare_token(s)
        next_scene = time.monotonic()
        while rt.check():
            rt.wake.wait(0.02)
            rt.wake.clear()
            while inbox:
                key, data = inbox.popleft()
                robot, kind = keys.split(key)
                if robot not in robots or kind not in decode:
                    rt.rejects(key[:100], "not a robot of the scenario")
                    continue
                try:
                    decode[kind](data)
                except messages.MessageError as e:
                    rt.rejects(key, str(e))
                    continue
                ch = chans.get(key)
                if ch is None:
                    ch = chans[key] = foxglove.Channel(f"/{key}", schema=json_schemas[kind], message_encoding="json")
                ch.log(data)
                with contextlib.suppress(ValueError, KeyError, TypeError):
                    d = orjson.loads(data)
                    scene.pose(robot, d) if kind == "pose" else scene.formation(robot, d)
            if time.monotonic() >= next_scene:
                t_ns = time.time_ns()
                built = scene.build(t_ns)
                if built is not None:
                    fox["scene"].log(built[0], log_time=t_ns)
                    fox["tf"].log(built[1], log_time=t_ns)
                    sent += 1
                next_scene += SCENE_S
        return 0


if __name__ == "__main__":
    sys.exit(cli("foxglove_live"))
