"""The fleet as a Foxglove 3D scene: robots, their slots and trails.

Builds messages with the schemas as Foxglove publishes them (the ``foxglove-sdk``
package's ``foxglove.messages``, protobuf-encoded), so opening a recording in
Foxglove's 3D panel shows the formation with no set-up:

- ``/fleet/scene`` (``foxglove.SceneUpdate``): per robot an oriented box with a
  heading arrow and a name label, its trail (a line strip of recent positions), and
  per follower a translucent sphere at its slot (eq. 3 placed in the world by the
  leader's pose) with a thin line to it;
- ``/fleet/tf`` (``foxglove.FrameTransforms``): ``world`` -> ``<robot>`` per robot.

Frames: ``world`` is the fleet's ENU frame (x east, y north, z up) [m]; a robot's
frame has x forward.  No I/O and no clock here: the caller passes times and poses.

Never dies on a value: the poses and slots it is fed come from messages (the recorder, the live
view), so a position that is not a finite number within ``messages.POS_MAX`` (1e6 m), a heading
that is not finite within ``messages.ANGLE_MAX``, a string, a missing field, is skipped (counted
in ``skipped``), and the rest of the scene is drawn.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping

from foxglove import messages as fm

from fleet.messages import ANGLE_MAX, POS_MAX

WORLD = "world"
SCENE_TOPIC = "scene"
TF_TOPIC = "tf"

_PALETTE = [
    (0.12, 0.47, 0.71),
    (1.00, 0.50, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.40, 0.74),
    (0.55, 0.34, 0.29),
    (0.89, 0.47, 0.76),
    (0.50, 0.50, 0.50),
    (0.74, 0.74, 0.13),
    (0.09, 0.75, 0.81),
]


def schemas() -> dict[str, fm.Schema]:  # type: ignore[name-defined]
    """Foxglove's own schemas (name, encoding, FileDescriptorSet) for the two channels."""
    return {SCENE_TOPIC: fm.SceneUpdate.get_schema(), TF_TOPIC: fm.FrameTransforms.get_schema()}


def _stamp(t_ns: int) -> fm.Timestamp:
    return fm.Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)


def _yaw_quat(theta: float) -> fm.Quaternion:
    """Rotation about z (up) by theta [rad; CCW from east]."""
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _coord(v: object, bound: float = POS_MAX) -> float | None:
    """``v`` as a float if it is a finite number within +-``bound`` (what can be drawn), else None."""
    if type(v) is not float and type(v) is not int:
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if math.isfinite(f) and -bound <= f <= bound else None


def _pose3(x: object, y: object, th: object) -> tuple[float, float, float] | None:
    """(x, y, theta) when all three can be drawn, else None."""
    fx, fy, fth = _coord(x), _coord(y), _coord(th, ANGLE_MAX)
    return None if fx is None or fy is None or fth is None else (fx, fy, fth)


def _color(i: int, a: float = 1.0) -> fm.Color:
    r, g, b = _PALETTE[i % len(_PALETTE)]
    return fm.Color(r=r, g=g, b=b, a=a)


class SceneBuilder:
    """Keeps each robot's trail and turns one instant of the fleet into encoded Foxglove messages."""

    def __init__(
        self,
        robots: list[str],
        trail_points: int = 150,
        trail_spacing_m: float = 0.1,
        robot_size_m: tuple[float, float] = (0.45, 0.3),
    ):
        self.index: dict[str, int] = {}
        self.trails: dict[str, deque[tuple[float, float]]] = {}
        self.trail_points = trail_points
        # A trail point only every few centimetres: the trail costs the same however fast we sample.
        self.spacing2 = trail_spacing_m**2
        self.size = robot_size_m
        self.skipped = 0  # poses and slots that could not be drawn (not finite numbers in range)
        for name in robots:
            self._idx(name)

    def _idx(self, name: str) -> int:
        if name not in self.index:
            self.index[name] = len(self.index)
            self.trails[name] = deque(maxlen=self.trail_points)
        return self.index[name]

    def update(
        self,
        t_ns: int,
        poses: Mapping[str, tuple[float, float, float]],
        slots: Mapping[str, tuple[str, float, float]] | None = None,
    ) -> tuple[bytes, bytes]:
        """Encoded (SceneUpdate, FrameTransforms) at time ``t_ns`` [ns].

        ``poses``: robot -> (x [m], y [m], theta [rad]) in the world ENU frame;
        ``slots``: follower -> (leader, x [m], y [m]) of its slot in the world frame.
        """
        stamp = _stamp(t_ns)
        entities = []
        transforms = []
        length, width = self.size
        good: dict[str, tuple[float, float, float]] = {}
        for name, p in poses.items():
            q = _pose3(*p) if isinstance(p, tuple) and len(p) == 3 else None
            if q is None or not isinstance(name, str):
                self.skipped += 1
                continue
            good[name] = q
        for name, (x, y, th) in good.items():
            i = self._idx(name)
            trail = self.trails[name]
            if not trail or (x - trail[-1][0]) ** 2 + (y - trail[-1][1]) ** 2 >= self.spacing2:
                trail.append((x, y))
            pose = fm.Pose(position=fm.Vector3(x=x, y=y, z=0.1), orientation=_yaw_quat(th))
            entities.append(
                fm.SceneEntity(
                    timestamp=stamp,
                    frame_id=WORLD,
                    id=f"robot/{name}",
                    cubes=[fm.CubePrimitive(pose=pose, size=fm.Vector3(x=length, y=width, z=0.2), color=_color(i))],
                    arrows=[
                        fm.ArrowPrimitive(
                            pose=pose,
                            shaft_length=0.35,
                            shaft_diameter=0.04,
                            head_length=0.12,
                            head_diameter=0.1,
                            color=fm.Color(r=0.1, g=0.1, b=0.1, a=1.0),
                        )
                    ],
                    texts=[
                        fm.TextPrimitive(
                            pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=0.5), orientation=_yaw_quat(0.0)),
                            billboard=True,
                            font_size=14.0,
                            scale_invariant=True,
                            color=fm.Color(r=1.0, g=1.0, b=1.0, a=1.0),
                            text=name,
                        )
                    ],
                    lines=[
                        fm.LinePrimitive(
                            type=fm.LinePrimitiveLineType.LineStrip,
                            thickness=2.0,
                            scale_invariant=True,
                            points=[*(fm.Point3(x=px, y=py, z=0.02) for px, py in trail), fm.Point3(x=x, y=y, z=0.02)],
                            color=_color(i, 0.7),
                        )
                    ],
                )
            )
            transforms.append(
                fm.FrameTransform(
                    timestamp=stamp,
                    parent_frame_id=WORLD,
                    child_frame_id=name,
                    translation=fm.Vector3(x=x, y=y, z=0.0),
                    rotation=_yaw_quat(th),
                )
            )
        for follower, slot in (slots or {}).items():
            q = _pose3(slot[1], slot[2], 0.0) if isinstance(slot, tuple) and len(slot) == 3 else None
            if q is None or not isinstance(follower, str):
                self.skipped += 1
                continue
            sx, sy, _ = q
            i = self._idx(follower)
            fx, fy, _ = good.get(follower, (sx, sy, 0.0))
            entities.append(
                fm.SceneEntity(
                    timestamp=stamp,
                    frame_id=WORLD,
                    id=f"slot/{follower}",
                    spheres=[
                        fm.SpherePrimitive(
                            pose=fm.Pose(position=fm.Vector3(x=sx, y=sy, z=0.1), orientation=_yaw_quat(0.0)),
                            size=fm.Vector3(x=0.25, y=0.25, z=0.25),
                            color=_color(i, 0.35),
                        )
                    ],
                    lines=[
                        fm.LinePrimitive(
                            type=fm.LinePrimitiveLineType.LineStrip,
                            thickness=1.0,
                            scale_invariant=True,
                            points=[fm.Point3(x=fx, y=fy, z=0.1), fm.Point3(x=sx, y=sy, z=0.1)],
                            color=_color(i, 0.6),
                        )
                    ],
                )
            )
        return fm.SceneUpdate(entities=entities).encode(), fm.FrameTransforms(transforms=transforms).encode()


class SceneState:
    """The latest pose of every robot and the slot of every follower, fed message by message.

    For the processes that see the fleet only through its messages (the recorder,
    the live view): ``pose`` and ``formation`` take decoded payloads, ``build`` gives
    the encoded scene at one instant.  Slots come from each follower's last formation
    record (l_x^d, l_y^d: eq. 3) placed by its leader's latest pose.
    """

    def __init__(self) -> None:
        self.poses: dict[str, tuple[float, float, float]] = {}
        self.offsets: dict[str, tuple[str, float, float]] = {}
        self.builder = SceneBuilder([])

        self.skipped = 0  # messages not drawn (not a mapping, a field missing, not a finite number in range)

    def pose(self, robot: str, d: object) -> bool:
        """Take a pose message's fields (x, y, theta); False (and skipped) when they cannot be drawn."""
        q = _pose3(d.get("x"), d.get("y"), d.get("theta")) if isinstance(d, Mapping) else None
        if q is None:
            self.skipped += 1
            return False
        self.poses[robot] = q
        return True

    def formation(self, follower: str, d: object) -> bool:
        """Take a formation record's slot (leader, lx_d, ly_d); False (and skipped) when it cannot be drawn."""
        if not isinstance(d, Mapping) or not isinstance(d.get("leader"), str):
            self.skipped += 1
            return False
        lxd, lyd = _coord(d.get("lx_d")), _coord(d.get("ly_d"))
        if lxd is None or lyd is None:
            self.skipped += 1
            return False
        self.offsets[follower] = (str(d["leader"]), lxd, lyd)
        return True

    def build(self, t_ns: int) -> tuple[bytes, bytes] | None:
        if not self.poses:
            return None
        slots = {}
        for f, (lead, lxd, lyd) in self.offsets.items():
            if lead in self.poses:
                xl, yl, thl = self.poses[lead]
                c, s = math.cos(thl), math.sin(thl)
                slots[f] = (lead, xl + lxd * c - lyd * s, yl + lxd * s + lyd * c)
        return self.builder.update(t_ns, dict(self.poses), slots)
