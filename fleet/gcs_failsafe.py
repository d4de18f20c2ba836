"""ArduPilot Rover's GCS failsafe: the parameters, what the bridge wants them to be, and Rover's rule (pure).

Read in ArduPilot's source (docs/sitl.md, "A rover whose bridge dies", quotes the files):

- ``Rover/Parameters.cpp``: ``FS_GCS_ENABLE`` (0 Disabled, 1 Enabled, 2 Enabled Continue with Mission in
  Auto; default 0), ``FS_ACTION`` (0 Nothing, 1 RTL, 2 Hold, 3 SmartRTL or RTL, 4 SmartRTL or Hold, 5
  Terminate; default 2 = Hold), ``FS_TIMEOUT`` (1.5 s: how long a failsafe condition must persist before
  the action), ``SYSID_MYGCS`` (255), ``FS_OPTIONS`` bit 0 (failsafe also active in HOLD), and in
  ``ParametersG2`` ``FS_GCS_TIMEOUT`` (5 s, range 2-120; added in Rover 4.4, ArduPilot PR #22794).
- ``Rover/Rover.cpp`` ``gcs_failsafe_check`` (10 Hz): nothing when FS_GCS_ENABLE is 0 or the GCS was never
  seen; else the GCS failsafe condition is ``now - last_seen >= FS_GCS_TIMEOUT``.
- ``Rover/failsafe.cpp`` ``failsafe_trigger``: the action runs once the condition has held for more than
  FS_TIMEOUT, not in RTL, not in HOLD (unless FS_OPTIONS bit 0), with STATUSTEXT "GCS Failsafe"; when the
  GCS is back, "GCS Failsafe Cleared", and the mode stays what the action made it.
- ``libraries/GCS_MAVLink/GCS_Common.cpp`` ``handle_heartbeat``: a HEARTBEAT whose system id is
  SYSID_MYGCS (newer firmware: any id ``GCS::sysid_is_gcs`` accepts, ``MAV_GCS_SYSID``) is "GCS seen".

``GcsFailsafe`` is that rule as a state machine fed times [s] and the heartbeats' arrival; the emulator
(``fleet.mavemu``) runs it, and the bridge's parameter check (``problems``) uses the same names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

# ArduPilot Rover FailsafeAction values (Rover/defines.h, FS_ACTION's @Values in Rover/Parameters.cpp).
FS_ACTION_NOTHING, FS_ACTION_RTL, FS_ACTION_HOLD = 0, 1, 2
FS_ACTION_SMARTRTL_RTL, FS_ACTION_SMARTRTL_HOLD, FS_ACTION_TERMINATE = 3, 4, 5
FS_ACTION_NAMES = {0: "Nothing", 1: "RTL", 2: "Hold", 3: "SmartRTL or RTL", 4: "SmartRTL or Hold", 5: "Terminate"}
FS_GCS_DISABLED, FS_GCS_ENABLED, FS_GCS_ENABLED_CONTINUE_MISSION = 0, 1, 2
FS_OPTION_ACTIVE_IN_HOLD = 1  # FS_OPTIONS bit 0

# The GCS id parameter's names: Rover 4.5/4.6 SYSID_MYGCS; ArduPilot 4.7 MAV_GCS_SYSID (PR #29617, 2025).
GCS_SYSID_PARAMS = ("SYSID_MYGCS", "MAV_GCS_SYSID")
# Before FS_GCS_TIMEOUT (Rover 4.4), Rover.cpp compared with a fixed 2000 ms.
LEGACY_GCS_TIMEOUT_S = 2.0
FS_GCS_TIMEOUT_RANGE_S = (2.0, 120.0)  # its @Range in Rover/Parameters.cpp


class Wanted(NamedTuple):
    """One parameter the bridge sets with ``--configure-failsafe``: ``name``, ``value``, and whether the
    bridge may go on without it (``optional``: FS_GCS_TIMEOUT, absent before it was added)."""

    name: str
    value: float
    optional: bool = False


def wanted(gcs_sysid_param: str, source_system: int, gcs_timeout_s: float) -> list[Wanted]:
    """What the bridge sets, in this order: the GCS id = the bridge's own system id (its heartbeat is then
    the one the failsafe watches), the failsafe on, Hold as its action, and its timeout [s] (optional:
    firmware before Rover 4.4 has none)."""
    return [
        Wanted(gcs_sysid_param, float(source_system)),
        Wanted("FS_GCS_ENABLE", float(FS_GCS_ENABLED)),
        Wanted("FS_ACTION", float(FS_ACTION_HOLD)),
        Wanted("FS_GCS_TIMEOUT", float(gcs_timeout_s), optional=True),
    ]


def same_value(a: float, b: float) -> bool:
    """Parameters travel as float32: compare to float32 precision."""
    return abs(a - b) <= 1e-6 * max(1.0, abs(a), abs(b))


def problems(values: dict[str, float | None], gcs_sysid_param: str | None, source_system: int) -> list[str]:
    """Why the rover's GCS failsafe would not stop it when this bridge (``source_system``) dies, from the
    values read (None: no answer).  Empty when it would: GCS id = ours, FS_GCS_ENABLE 1 or 2, FS_ACTION Hold
    (only Hold: RTL and SmartRTL drive it home by themselves)."""
    out: list[str] = []
    if gcs_sysid_param is None:
        out.append(f"neither {' nor '.join(GCS_SYSID_PARAMS)} could be read")
    else:
        v = values.get(gcs_sysid_param)
        if v is None:
            out.append(f"{gcs_sysid_param} could not be read")
        elif round(v) != source_system:
            out.append(f"{gcs_sysid_param} is {v:g}, not the bridge's system id {source_system}")
    en = values.get("FS_GCS_ENABLE")
    if en is None:
        out.append("FS_GCS_ENABLE could not be read")
    elif round(en) == FS_GCS_DISABLED:
        out.append("FS_GCS_ENABLE is 0 (the GCS failsafe is off)")
    act = values.get("FS_ACTION")
    if act is None:
        out.append("FS_ACTION could not be read")
    elif not math.isfinite(act) or round(act) != FS_ACTION_HOLD:
        # RTL and SmartRTL drive the rover home by themselves, through the formation and with no safety filter:
        # only Hold stops it where it is.
        name = FS_ACTION_NAMES.get(round(act), "unknown") if math.isfinite(act) else "not a number"
        out.append(f"FS_ACTION is {act:g} ({name}), not 2 (Hold)")
    return out


def stop_after_s(values: dict[str, float | None]) -> float | None:
    """[s] from the bridge's last heartbeat to the failsafe action: FS_GCS_TIMEOUT (2 s before it existed)
    plus FS_TIMEOUT, the persistence ``failsafe_trigger`` asks for; None when FS_TIMEOUT is unknown."""
    fs = values.get("FS_TIMEOUT")
    if fs is None:
        return None
    gcs = values.get("FS_GCS_TIMEOUT")
    return (LEGACY_GCS_TIMEOUT_S if gcs is None else gcs) + fs


# --------------------------------------------------------------------------- Rover's rule


class Action(NamedTuple):
    """What ``GcsFailsafe.update`` asks of the vehicle: ``texts`` to send (severity name, text), and
    ``fire``: carry out FS_ACTION now (once per episode)."""

    texts: list[tuple[str, str]]
    fire: bool = False


@dataclass
class GcsFailsafe:
    """Rover's GCS failsafe (``gcs_failsafe_check`` + ``failsafe_trigger`` for the GCS bit), times [s] on
    the vehicle's clock.  Parameters are passed to ``update`` each time, so a PARAM_SET takes effect at once."""

    last_seen: float | None = None  # when a heartbeat from the GCS id last came; None: never
    bit: bool = False  # the GCS failsafe condition (failsafe.bits & FAILSAFE_EVENT_GCS)
    triggered: bool = False  # the action ran for this episode (failsafe.triggered)
    start: float = 0.0  # when the condition began (failsafe.start_time)

    def seen(self, now: float) -> None:
        """A HEARTBEAT (or RC_CHANNELS_OVERRIDE / MANUAL_CONTROL) from the GCS id arrived."""
        self.last_seen = now

    def update(
        self,
        now: float,
        *,
        enable: int,
        gcs_timeout_s: float,
        fs_timeout_s: float,
        options: int,
        in_hold: bool,
        in_rtl: bool,
    ) -> Action:
        if enable == FS_GCS_DISABLED or self.last_seen is None:
            return Action([])  # as the source: returns before touching the failsafe bits
        on = now - self.last_seen >= gcs_timeout_s
        texts: list[tuple[str, str]] = []
        if on and not self.bit:
            self.start = now
        self.bit = on
        if self.triggered and not on:
            texts.append(("INFO", "GCS Failsafe Cleared"))
        self.triggered = self.triggered and on
        if (
            not self.triggered
            and on
            and now - self.start > fs_timeout_s
            and not in_rtl
            and (not in_hold or options & FS_OPTION_ACTIVE_IN_HOLD)
        ):
            self.triggered = True
            texts.append(("WARNING", "GCS Failsafe"))
            return Action(texts, True)  # the caller carries out FS_ACTION (AUTO may continue its mission)
        return Action(texts)
