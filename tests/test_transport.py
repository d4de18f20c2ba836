"""Key expressions and session configuration (no network needed except the one refused connect)."""

from __future__ import annotations

import pytest

from fleet import transport


@pytest.mark.unit
def test_keys_follow_the_design_and_split_back():
    k = transport.Keys("lab/fleet")
    assert k.pose("f1") == "lab/fleet/f1/pose"
    assert k.cmd_vel("f1") == "lab/fleet/f1/cmd_vel"
    assert k.formation("f1") == "lab/fleet/f1/formation"
    assert k.alive("f1", "follower") == "lab/fleet/f1/alive/follower"
    assert k.start == "lab/fleet/_run/start"
    assert k.split("lab/fleet/f1/pose") == ("f1", "pose")
    assert k.split(k.alive("f1", "sim_robot")) == ("f1", "alive")


@pytest.mark.slow
def test_malformed_endpoint_is_a_one_line_transport_error():
    conf = transport.make_config("peer", ["nonsense/1.2.3.4:1"])
    with pytest.raises(transport.TransportError, match=r"nonsense") as e:
        transport.open_session(conf, "for a test").close()
    assert "\n" not in str(e.value) and " at /" not in str(e.value)


def test_unreachable_endpoint_fails_after_the_connect_timeout_instead_of_retrying():
    port = transport.free_port()
    conf = transport.make_config("peer", [f"tcp/127.0.0.1:{port}"], connect_timeout=0.5)
    with pytest.raises(transport.TransportError, match=str(port)):  # raising at all: a peer would retry forever
        transport.open_session(conf).close()


@pytest.mark.slow
def test_a_robots_beacon_goes_at_the_neighbour_rate_and_the_pose_book_reads_it(tmp_path):
    """Real Zenoh (one peer session): PoseOut puts every pose and, every 0.125 s, the same payload as the beacon a
    PoseBook reads; the final pose at rest goes on both; a malformed beacon is counted, never taken."""
    import time

    import zenoh

    from fleet import messages

    keys = transport.Keys("t_beacon")
    conf = transport.make_config("peer", [])
    with transport.open_session(conf, "for a test") as s:
        poses = s.declare_subscriber(keys.pose("r1"), zenoh.handlers.FifoChannel(1000))
        beacons = s.declare_subscriber(keys.beacon("r1"), zenoh.handlers.FifoChannel(1000))
        book = transport.PoseBook(keys, ["r1"], time.time)
        book.declare(s)
        out = transport.PoseOut(s, keys, "r1", 0.125)
        t0 = float(int(time.time()) - 2)  # in the past (no stamp in the future), binary fractions from it exact
        for k in range(32):  # 1 s of poses at 32 Hz, with the instants they are stamped at
            now = t0 + k / 32
            out.put(messages.encode_pose_stamped(k / 32, 0.01 * k, 0.0, 0.0, 0.5, 0.0, round(now * 1e9), k), now)
        now = t0 + 1.0
        out.put(messages.encode_pose_stamped(1.0, 0.5, 0.0, 0.0, 0.0, 0.0, round(now * 1e9), 32), now, last=True)
        time.sleep(0.5)

        def drain(sub) -> list:
            got = []
            while (x := sub.try_recv()) is not None:
                got.append(messages.decode_pose(x.payload.to_bytes()))
            return got

        p, b = drain(poses), drain(beacons)
        assert len(p) == 33
        assert [x.seq for x in b] == [0, 4, 8, 12, 16, 20, 24, 28, 32] and out.beacons == 9  # 8 Hz, and the last
        book.refresh()
        assert book.others()[0].seq == 32 and book.others()[0].v == 0.0  # the newest: the final pose at rest
        s.put(keys.beacon("r1"), b'{"x": "nan"}')
        time.sleep(0.2)
        book.refresh()
        assert book.bad == 1 and book.others()[0].seq == 32


@pytest.mark.unit
def test_a_timed_beacon_goes_only_from_the_agents_timer_on_the_runs_grid():
    """PoseOut(timed=True) (a sim_robot): put never sends a beacon but the final one; put_beacon sends one per instant
    of the grid start + k * period (next_beacon), whatever the calls in between."""

    class Pub:
        def __init__(self) -> None:
            self.sent: list[bytes] = []

        def put(self, payload: bytes) -> None:
            self.sent.append(payload)

    class Session:
        def __init__(self) -> None:
            self.pubs: dict[str, Pub] = {}

        def declare_publisher(self, key: str, express: bool = False) -> Pub:
            return self.pubs.setdefault(key, Pub())

    s = Session()
    keys = transport.Keys("t")
    out = transport.PoseOut(s, keys, "r", 0.125, timed=True)  # type: ignore[arg-type]
    start = 1000.0
    out.start_at(start)
    assert out.next_beacon == start
    for k in range(16):  # poses at 16 Hz for 1 s: none is a beacon
        out.put(b"p%d" % k, start + k / 16)
    assert s.pubs[keys.beacon("r")].sent == []
    sent = [k for k in range(64) if out.put_beacon(b"b%d" % k, start + k / 64)]  # the timer, called at 64 Hz
    assert sent == [0, 8, 16, 24, 32, 40, 48, 56] and out.next_beacon == start + 1.0
    out.put(b"last", start + 1.0, last=True)
    assert s.pubs[keys.beacon("r")].sent[-1] == b"last" and len(s.pubs[keys.pose("r")].sent) == 17
    assert transport.PoseOut(s, keys, "q", None).next_beacon == float("inf")  # no beacons: the timer never wakes
