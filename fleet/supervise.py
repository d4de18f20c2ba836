"""What `fleet up` does when one of its agents dies while the run is on (pure: no I/O, no clock).

The policy is the scenario's ``fleet.restart`` (``scenario.RestartCfg``; docs/design.md, "Supervision"):
``on-failure`` restarts a robot's agent that failed (an exit status other than 0, or a signal) after a
back-off that doubles with each restart, at most ``max_restarts`` times; past that, or with ``never``, it gives
up and the robot stays stopped.  The recorder and the live view are never restarted: a new recorder would
start a new ``run.mcap`` over the one being written.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

RESTARTABLE = ("sim_robot", "mavlink_bridge", "leader", "follower")  # a robot's agents (agents.common.KINDS)


class Policy(Protocol):
    """``scenario.RestartCfg``'s part the decision reads."""

    policy: str
    max_restarts: int

    def backoff(self, attempt: int) -> float: ...


class Decision(NamedTuple):
    """``restart``: start the agent again after ``wait_s`` [s] as restart number ``attempt``; ``gave_up``: it
    stays dead (``why`` says so); neither: a death that is not the supervisor's to mend (a clean exit, the
    recorder)."""

    restart: bool
    gave_up: bool
    attempt: int
    wait_s: float
    why: str


def decide(policy: Policy, kind: str, restarts: int, rc: int) -> Decision:
    """The supervisor's answer to the death (return code ``rc``) of an agent of ``kind`` restarted ``restarts``
    times so far, while the run is on (a run that stops restarts nothing: the caller does not ask)."""
    if kind not in RESTARTABLE:
        return Decision(False, False, restarts, 0.0, f"a {kind} is not restarted")
    if rc == 0:
        return Decision(False, False, restarts, 0.0, "it exited cleanly (status 0): on-failure does not restart it")
    if policy.policy != "on-failure":
        return Decision(False, True, restarts, 0.0, f"fleet.restart.policy is {policy.policy}")
    if restarts >= policy.max_restarts:
        return Decision(False, True, restarts, 0.0, f"restarted {restarts} times (fleet.restart.max_restarts)")
    attempt = restarts + 1
    return Decision(True, False, attempt, policy.backoff(attempt), "")
