"""fleet.schedule on a FakeClock: every timing rule of its docstring, one test (or more) each.

Most tests use a period of 0.25 s and a start of 1000 s, so every instant they name is exact in
binary floating point and a rule's boundary ("more than half a period") is tested exactly.
"""

from __future__ import annotations

import itertools
import math

import pytest

from fleet.clock import FakeClock
from fleet.schedule import (
    EARLY_PERIODS,
    FALLBACK_PERIODS,
    GAP_PERIODS,
    MISSED_PERIODS,
    RATE_WEIGHT,
    SAME_POSE_PERIODS,
    Every,
    FixedRate,
    FollowerSchedule,
    StatusEvery,
)

T0 = 1000.0  # run start [s since the epoch]
P = 0.25  # control period [s]


def _after_ticks(*ticks: tuple[float, bool, bool]) -> FollowerSchedule:
    """A schedule that has ticked at each (t [s after T0], fresh, ok), each on time."""
    s = FollowerSchedule(T0, P)
    for t, fresh, ok in ticks:
        s.on_tick(T0 + t, T0 + t, fresh, T0 + t if fresh else None, ok)
    return s


# --------------------------------------------------------------------------- when a tick is due


def test_the_constants_are_the_documented_ones():
    assert (EARLY_PERIODS, FALLBACK_PERIODS, MISSED_PERIODS, GAP_PERIODS, RATE_WEIGHT) == (0.5, 1.4, 0.5, 1.5, 0.1)
    assert FALLBACK_PERIODS < GAP_PERIODS  # a timer tick on time is no gap
    assert SAME_POSE_PERIODS == 0.25


def test_a_pose_stamped_within_a_quarter_period_after_the_one_answered_is_not_new():
    s = FollowerSchedule(T0, P)
    assert s.new_pose(True, T0) and not s.new_pose(False, T0)  # nothing answered yet; nothing arrived
    s.on_tick(T0 + 0.01, T0, True, T0 + 0.01, True, src=T0)
    assert not s.new_pose(True, T0)  # the same pose
    assert not s.new_pose(True, T0 + 0.125 * P)  # a robot's timer pose, then its command's: the same moment
    assert s.new_pose(True, T0 + 0.25 * P)  # exactly a quarter period: new
    assert s.new_pose(True, T0 - 0.01)  # stamped before it: a restarted robot, or another one followed
    assert s.new_pose(True, None)  # no stamp to judge by: new
    assert not s.new_pose(False, T0 + P)
    s.on_tick(T0 + P, T0 + P, False, None, True, src=T0 + P)
    assert s.last_src == T0  # a tick without a new pose answered none


def test_the_first_tick_is_due_at_the_start_with_or_without_a_pose():
    s = FollowerSchedule(T0, P)
    assert s.deadline(new_pose=False) == T0
    assert s.deadline(new_pose=True) == T0


def test_a_new_pose_after_a_tick_with_a_new_pose_is_due_half_a_period_after_it():
    s = _after_ticks((0.0, True, True))
    assert s.deadline(new_pose=True) == T0 + 0.5 * P
    s = _after_ticks((0.0, True, False))  # also when not ok: the pose comes first
    assert s.deadline(new_pose=True) == T0 + 0.5 * P


def test_a_new_pose_after_a_tick_without_one_is_due_at_once():
    s = _after_ticks((0.0, True, True), (2 * P, False, True))  # the second tick was the timer's
    assert s.deadline(new_pose=True) == -math.inf  # before any instant: the loop ticks at once


def test_without_a_new_pose_the_timer_is_due_1_4_periods_after_an_ok_tick():
    s = _after_ticks((0.0, True, True))
    assert s.deadline(new_pose=False) == T0 + 1.4 * P


def test_without_a_new_pose_the_timer_is_due_one_period_after_a_tick_that_was_not_ok():
    s = _after_ticks((0.0, True, True), (0.5 * P, True, False))
    assert s.deadline(new_pose=False) == T0 + 1.5 * P


def test_the_deadline_follows_the_last_tick_not_the_first():
    s = _after_ticks((0.0, True, True), (P, True, True), (2 * P, True, True))
    assert s.deadline(new_pose=True) == T0 + 2.5 * P
    assert s.deadline(new_pose=False) == T0 + 2 * P + 1.4 * P


# --------------------------------------------------------------------------- missed deadlines


def test_the_trigger_is_the_later_of_the_deadline_and_the_new_poses_arrival():
    assert FollowerSchedule.trigger(T0 + 1.0, True, T0 + 1.5) == T0 + 1.5  # the pose came after the due instant
    assert FollowerSchedule.trigger(T0 + 1.0, True, T0 + 0.5) == T0 + 1.0  # it came early: the tick waited for EARLY
    assert FollowerSchedule.trigger(-math.inf, True, T0 + 0.5) == T0 + 0.5  # due at once: the pose is the trigger
    assert FollowerSchedule.trigger(T0 + 1.0, False, T0 + 1.5) == T0 + 1.0  # no new pose: the timer's instant


def test_a_tick_more_than_half_a_period_after_the_timer_is_missed_and_exactly_half_is_not():
    s = _after_ticks((0.0, True, True))
    due = s.deadline(new_pose=False)
    s.on_tick(due + 0.5 * P, due, False, None, True)
    assert s.missed == 0
    due = s.deadline(new_pose=False)
    s.on_tick(due + 0.625 * P, due, False, None, True)
    assert s.missed == 1


def test_a_late_pose_is_not_a_missed_deadline_here_when_it_is_answered_at_once():
    """The upstream robot was late; this follower answered its pose within half a period: not missed here."""
    s = _after_ticks((0.0, True, True))
    due = s.deadline(new_pose=True)
    s.on_tick(T0 + 3 * P + 0.25 * P, due, True, T0 + 3 * P, True)
    assert s.missed == 0


def test_a_pose_answered_more_than_half_a_period_after_it_arrived_is_missed():
    s = _after_ticks((0.0, True, True))
    due = s.deadline(new_pose=True)
    s.on_tick(T0 + 3 * P + 0.625 * P, due, True, T0 + 3 * P, True)
    assert s.missed == 1


def test_a_pose_that_came_before_the_early_instant_counts_from_that_instant():
    s = _after_ticks((0.0, True, True))
    due = s.deadline(new_pose=True)  # T0 + P/2
    s.on_tick(due + 0.5 * P, due, True, T0 + 0.125 * P, True)  # 0.875 P after the pose, 0.5 P after the due instant
    assert s.missed == 0


def test_the_first_tick_counts_from_the_start():
    s = FollowerSchedule(T0, P)
    s.on_tick(T0 + 0.75 * P, T0, False, None, False)
    assert s.missed == 1 and s.ticks == 1


# --------------------------------------------------------------------------- gaps


def test_a_gap_is_more_than_one_and_a_half_periods_between_ticks():
    s = _after_ticks((0.0, True, True))
    assert s.gaps == 0  # the first tick has no previous one
    s.on_tick(T0 + 1.5 * P, T0 + 1.5 * P, True, T0 + 1.5 * P, True)
    assert s.gaps == 0  # exactly 1.5 periods is not a gap
    s.on_tick(T0 + 3.125 * P, T0 + 3.125 * P, True, T0 + 3.125 * P, True)
    assert s.gaps == 1


def test_a_gap_is_not_a_missed_deadline():
    """A pose 1.6 periods after the last tick, answered as it comes: a gap (the timer's tick due at 1.4 periods did
    not run first, its process not scheduled), and no missed deadline (the pose was answered at once)."""
    s = _after_ticks((0.0, True, True))
    due = s.deadline(new_pose=False)
    assert due == T0 + 1.4 * P
    s.on_tick(T0 + 1.6 * P, due, True, T0 + 1.6 * P, True, src=T0 + 1.6 * P)
    assert (s.gaps, s.missed) == (1, 0)


def test_the_timers_tick_on_time_is_no_gap_and_no_missed_deadline():
    s = _after_ticks((0.0, True, True))
    due = s.deadline(new_pose=False)
    s.on_tick(due, due, False, None, True)
    assert (s.gaps, s.missed) == (0, 0)


# --------------------------------------------------------------------------- rates


def test_the_rate_is_zero_until_two_ticks_and_then_one_over_the_period():
    s = _after_ticks((0.0, True, True))
    assert s.rate_hz == 0.0
    for k in range(1, 20):
        s.on_tick(T0 + k * P, T0 + k * P, True, T0 + k * P, True)
        assert s.rate_hz == 1.0 / P


def test_the_rate_averages_the_period_not_its_inverse():
    s = _after_ticks((0.0, True, True), (P, True, True))  # averaged period: P
    s.on_tick(T0 + P + P / 8, T0 + P + P / 8, True, T0 + P + P / 8, True)  # a tick 1/8 period after the last
    avg = (1 - RATE_WEIGHT) * P + RATE_WEIGHT * P / 8
    assert s.rate_hz == pytest.approx(1.0 / avg, rel=1e-12)
    # A mean of 1/dt would have jumped by a tenth of 8 / P - 1 / P, 2.8 times as much.
    assert s.rate_hz < 1.0 / P + 0.1 * (8.0 / P - 1.0 / P)


def test_ticks_at_one_instant_leave_the_rate_alone_but_count():
    s = _after_ticks((0.0, True, True), (P, True, True))
    s.on_tick(T0 + P, T0 + P, False, None, True)
    assert s.rate_hz == 1.0 / P and s.ticks == 3


def test_the_ok_rate_spans_the_ok_ticks_only():
    s = FollowerSchedule(T0, P)
    assert s.ok_rate_hz == 0.0
    s.on_tick(T0, T0, False, None, False)  # waiting
    s.on_tick(T0 + P, T0 + P, True, T0 + P, True)
    assert s.ok_rate_hz == 0.0  # one ok tick spans no time
    for k in range(2, 6):
        s.on_tick(T0 + k * P, T0 + k * P, True, T0 + k * P, True)
    s.on_tick(T0 + 10 * P, T0 + 10 * P, False, None, False)  # stopped
    assert s.ok_ticks == 5 and s.ticks == 7
    assert s.ok_rate_hz == 4 / (4 * P)


def test_stats_are_the_figures_of_the_stats_file():
    s = _after_ticks((0.0, True, True), (P, True, True))
    assert s.stats() == {
        "ticks": 2, "missed": 0, "gaps": 0, "period_s": P, "ok_ticks": 2, "ok_rate_hz": 1.0 / P,
    }  # fmt: skip


# --------------------------------------------------------------------------- the follower loop on a FakeClock


def _run(
    arrivals: list[float], until: float, ok_until: float = math.inf, period: float = P
) -> tuple[list[float], FollowerSchedule]:
    """The follower agent's loop around the schedule on a FakeClock, with leader poses arriving at ``arrivals``
    [s after the start] and the tick ``ok`` before ``ok_until``: the tick instants [s after the start], the schedule."""
    clock = FakeClock(T0)
    s = FollowerSchedule(T0, period)
    pending = sorted(T0 + a for a in arrivals)  # each pose stamped when it arrives
    count = seen = 0
    received: float | None = None
    ticks = []
    while clock.now() < T0 + until:
        while pending and pending[0] <= clock.now():
            received = pending.pop(0)
            count += 1
        deadline = s.deadline(s.new_pose(count != seen, received, received))
        if clock.now() < deadline:
            # sleep_until with a wake: the next pose's arrival cuts the wait short
            clock.sleep_until(min(deadline, pending[0]) if pending else deadline)
            continue
        now = clock.now()
        came = count != seen
        fresh = s.new_pose(came, received, received)
        seen = count
        s.on_tick(now, deadline, fresh, received, now - T0 < ok_until, received, came)
        ticks.append(now - T0)
        clock.advance(1e-3 * period)  # the tick's own work
    return ticks, s


def _run_follower(arrivals: list[float], until: float, ok_until: float = math.inf) -> list[float]:
    return _run(arrivals, until, ok_until)[0]


def test_poses_every_period_are_answered_as_they_come():
    ticks = _run_follower([k * P for k in range(1, 40)], 10.0)
    assert ticks[:40] == pytest.approx([k * P for k in range(40)])
    assert ticks[40:] == pytest.approx([39 * P + 0.001 * P + 2 * P * k for k in range(1, len(ticks) - 39)])


def test_poses_at_four_times_the_rate_tick_every_half_period():
    arrivals = [k * P / 4 for k in range(1, 80)]
    ticks = _run_follower(arrivals, 79 * P / 4)
    # The first tick (at the start) had no pose, so the first pose is answered at once; then every half period.
    assert ticks[:2] == [0.0, P / 4]
    assert [round((b - a) / P, 2) for a, b in itertools.pairwise(ticks[1:])][:30] == [0.5] * 30


def test_without_poses_the_timer_ticks_every_1_4_periods_while_ok_then_every_period():
    ticks = _run_follower([], 20 * P, ok_until=8 * P)
    dts = [round((b - a) / P, 2) for a, b in itertools.pairwise(ticks)]
    # ok at 0, 1.4, ..., 7.0 periods; the tick just after 8 periods (8.4) is not ok: every period from it on
    assert dts[:6] == [1.4] * 6 and set(dts[6:]) == {1.0} and len(dts) > 10


def test_a_fake_50_hz_chain_link_misses_nothing_and_runs_at_50_hz():
    period = 0.02
    ticks, s = _run([k * period + 0.003 for k in range(1, 501)], 500 * period + 0.004, period=period)
    assert len(ticks) == 501 and s.ticks == 501
    assert s.missed == 0 and s.gaps == 0
    assert s.rate_hz == pytest.approx(50.0, rel=1e-6)


def test_a_timer_pose_and_a_command_pose_a_moment_apart_are_answered_once_each_period():
    """Every third period the leader's robot sends its timer pose and then, 0.05 periods later, its command's
    pose: the follower answers the first and leaves the second to its next tick (the next period's pose), so it
    ticks once a period and its own robot's poses, which the next follower answers, stay one a period."""
    arrivals = [k * P for k in range(1, 40)] + [k * P + 0.05 * P for k in range(3, 40, 3)]
    ticks, s = _run(arrivals, 39 * P + 0.01)
    assert ticks == pytest.approx([k * P for k in range(40)], abs=0.002 * P)
    assert (s.gaps, s.missed) == (0, 0)


def test_a_late_pose_and_the_next_on_time_are_each_answered():
    """The pose due at 10 periods comes 0.35 periods late, before the timer: it is answered at once, and the next
    one (0.65 periods after it: another upstream tick) half a period after that tick."""
    arrivals = [k * P for k in range(1, 10)] + [10.35 * P] + [k * P for k in range(11, 20)]
    ticks, s = _run(arrivals, 19 * P + 0.01)
    late = [round(t / P, 2) for t in ticks if 9.5 * P < t < 12.5 * P]
    assert late == [10.35, 11.0, 12.0]
    assert (s.gaps, s.missed) == (0, 0)


def test_a_late_leader_pose_is_bridged_by_the_timer_and_used_by_the_next_tick():
    """The pose due at 5 periods comes 0.75 periods late (an upstream hiccup) and the one due at 6 not at all: the
    timer ticks 1.4 periods after the last tick, before the follower's robot goes a gap without a command; the
    late pose, coming less than half a period after that tick, is not answered on its own (answered, it made two
    ticks a moment apart, which doubled down a chain): the timer's next tick uses it, and the pose at 7 periods
    is answered as it comes."""
    arrivals = [k * P for k in range(1, 5)] + [5.75 * P] + [k * P for k in range(7, 10)]
    ticks, s = _run(arrivals, 9 * P + 0.01)
    got = [round(t / P, 3) for t in ticks if 4.5 * P < t < 7.5 * P]
    assert got == [5.4, 6.8, 7.0]
    assert (s.gaps, s.missed) == (0, 0)


def test_only_the_first_pose_after_a_timer_tick_with_none_is_bridged():
    s = _after_ticks((0.0, True, True))
    s.on_tick(T0 + 1.4 * P, T0 + 1.4 * P, False, None, True, arrived=False)  # the timer's, no pose since
    assert not s.new_pose(True, T0 + 1.7 * P, T0 + 1.7 * P)  # within half a period of it: bridged
    assert s.new_pose(True, T0 + 1.9 * P, T0 + 1.9 * P)  # half a period after it: new
    s.on_tick(T0 + 2.8 * P, T0 + 2.8 * P, False, T0 + 1.7 * P, True, arrived=True)  # the timer's, with that pose
    assert s.new_pose(True, T0 + 3.0 * P, T0 + 3.0 * P)  # not bridged again: answered
    t = _after_ticks((0.0, True, True))
    t.on_tick(T0 + P, T0 + P, False, None, False, arrived=False)  # a failsafe's timer tick (not ok)
    assert t.new_pose(True, T0 + 1.1 * P, T0 + 1.1 * P)  # a pose that comes is answered at once


# --------------------------------------------------------------------------- the leader's fixed rate


def test_fixed_rate_on_a_fake_clock_ticks_every_slot_once():
    """At 50 Hz about the epoch's 1.7e9 s, ``now == due`` can put (now - start) / period a hair below k."""
    clock = FakeClock()
    g = FixedRate(clock.now(), 0.02)
    for _ in range(5000):
        clock.sleep_until(g.due)
        assert g.on_tick(clock.now())
    assert (g.ticks, g.missed, g.k) == (5000, 0, 5000)
    assert g.rate_hz == pytest.approx(50.0)


def test_fixed_rate_skips_and_counts_the_slots_a_late_tick_overran():
    g = FixedRate(T0, P)
    assert g.on_tick(T0)
    assert g.on_tick(T0 + 3.5 * P)  # slot 1 was due; it is now slot 3: slots 1 and 2 missed
    assert (g.ticks, g.missed, g.due) == (2, 2, T0 + 4 * P)
    assert g.rate_hz == 2 / 4 / P


def test_fixed_rate_woken_early_counts_nothing():
    g = FixedRate(T0, P)
    assert g.on_tick(T0)
    assert not g.on_tick(T0 + 0.5 * P)
    assert (g.ticks, g.missed, g.due) == (1, 0, T0 + P)
    assert FixedRate(T0, P).rate_hz == 0.0


# --------------------------------------------------------------------------- status cadence


def test_status_on_every_change_and_at_least_once_a_period():
    st = StatusEvery(1.0)
    assert st.due(T0, "waiting")  # the first
    assert not st.due(T0 + 0.5, "waiting")
    assert st.due(T0 + 0.6, "ok")  # a change goes out at once ...
    assert not st.due(T0 + 1.5, "ok")  # ... and restarts the period
    assert st.due(T0 + 1.6, "ok")
    assert st.state == "ok" and st.next == T0 + 2.6


# --------------------------------------------------------------------------- a robot's beacon (Every)


def test_every_keeps_the_grid_rate_from_a_faster_jittered_stream():
    # poses at 50 Hz, each 0-4 ms late; a beacon at 10 Hz: one pose in five, the first at or after each 0.1 s
    g = Every(0.1)
    poses = [T0 + k * 0.02 + 0.001 * (k % 5) for k in range(500)]  # 10 s
    picked = [t for t in poses if g.due(t)]
    assert len(picked) == 100  # 10 Hz, not one event in two nor a burst
    gaps = [b - a for a, b in itertools.pairwise(picked)]
    assert max(gaps) < 0.1 + 0.02 + 0.005 and min(gaps) > 0.1 - 0.02 - 0.005  # at most one pose period off the grid


def test_every_takes_each_event_of_a_slower_stream_and_restarts_after_a_pause():
    g = Every(0.1)
    assert all(g.due(T0 + k * 0.25) for k in range(8))  # 4 Hz telemetry: every pose is a beacon
    g = Every(0.1)
    assert g.due(T0) and not g.due(T0 + 0.05) and g.due(T0 + 0.1)
    assert g.due(T0 + 5.0)  # after a pause: at once, then on a new grid from there (no catch-up burst)
    assert not g.due(T0 + 5.01) and not g.due(T0 + 5.09) and g.due(T0 + 5.1)
