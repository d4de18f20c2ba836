"""`fleet keys init`: the files it writes, their modes, the access policy it derives from the scenario, and the
checks a certificate passes before an agent uses it (in-process: no session is opened)."""

from __future__ import annotations

import datetime
import json
import stat
from pathlib import Path

import pytest
import zenoh

from conftest import CONFIGS
from fleet import keys, scenario, transport


@pytest.fixture(scope="module")
def chain5() -> scenario.Scenario:
    return scenario.load(CONFIGS / "chain5.yaml")


@pytest.fixture(scope="module")
def ks(chain5, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ks") / "keys"
    keys.init(chain5, out, hosts=["10.0.0.5", "base.local"])
    return out


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_one_certificate_key_and_config_per_agent_keys_0600_folder_0700(ks, chain5):
    assert _mode(ks) == 0o700
    cns = {g.cn for g in keys.grants(chain5)}
    want = {f"{r}.sim_robot" for r in ("leader", "f1", "f2", "f3", "f4")}
    want |= {"leader.leader", "f1.follower", "f2.follower", "f3.follower", "f4.follower"}
    want |= {"_run.recorder", "_run.foxglove_live", "_run.supervisor", keys.OPERATOR, keys.ROUTER}
    assert cns == want
    for cn in cns:
        for ext in ("pem", "key", "json5"):
            assert (ks / f"{cn}.{ext}").is_file(), (cn, ext)
        assert _mode(ks / f"{cn}.key") == 0o600
        keys.check(ks, cn)
    assert _mode(ks / keys.CA_KEY) == 0o600
    for p in ks.iterdir():
        if _mode(p) & 0o077:  # readable by others: only what holds no secret
            assert p.suffix in (".pem", ".json5"), p


def test_every_config_is_a_zenoh_config_of_the_right_mode(ks, chain5):
    for g in keys.grants(chain5):
        conf = zenoh.Config.from_file(str(ks / f"{g.cn}.json5"))
        assert json.loads(conf.get_json("mode")) == ("router" if g.cn in (keys.SUPERVISOR, keys.ROUTER) else "client")
        assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    router = zenoh.Config.from_file(str(ks / "router.json5"))
    assert json.loads(router.get_json("access_control/enabled")) is True
    assert json.loads(router.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]


def _rules(chain5, cn: str) -> dict[str, set[str]]:
    """message -> key expressions the policy lets ``cn`` send the router (ingress)."""
    acl = keys.acl(chain5)
    pol = next(p for p in acl["policies"] if p["subjects"] == [cn])
    out: dict[str, set[str]] = {}
    for r in acl["rules"]:
        if r["id"] in pol["rules"]:
            assert r["flows"] == ["ingress"] and r["permission"] == "allow"
            for m in r["messages"]:
                out.setdefault(m, set()).update(r["key_exprs"])
    return out


def test_policy_is_derived_from_the_scenario(chain5):
    acl = keys.acl(chain5)
    assert acl["default_permission"] == "deny"
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]}["f1.follower"] == ["f1.follower"]
    # a robot's agent: its own pose and robot status; it hears its own commands and run control
    r = _rules(chain5, "f1.sim_robot")
    assert r["put"] == {"fleet/f1/pose", "fleet/f1/beacon", "fleet/f1/status/robot"}
    assert r["declare_subscriber"] == {"fleet/f1/cmd_vel", "fleet/_run/**"}
    assert r["liveliness_token"] == {"fleet/f1/alive/sim_robot"}
    # a follower's controller: its own robot's cmd_vel, formation, status, reference
    r = _rules(chain5, "f1.follower")
    assert r["put"] == {"fleet/f1/cmd_vel", "fleet/f1/formation", "fleet/f1/status", "fleet/f1/reference"}
    assert r["liveliness_token"] == {"fleet/f1/alive/follower"}
    # the root's controller: no formation record
    assert _rules(chain5, "leader.leader")["put"] == {
        "fleet/leader/cmd_vel",
        "fleet/leader/status",
        "fleet/leader/reference",
    }
    # the recorder and the live view only subscribe (and hold their own token)
    for cn, kind in (("_run.recorder", "recorder"), ("_run.foxglove_live", "foxglove_live")):
        r = _rules(chain5, cn)
        assert "put" not in r and r["liveliness_token"] == {f"fleet/_run/alive/{kind}"}
    # run control only from the supervisor
    assert _rules(chain5, "_run.supervisor")["put"] == {"fleet/_run/**"}
    for g in keys.grants(chain5):
        if g.cn != keys.SUPERVISOR:
            assert not any("_run" in k for k in g.put), g


def test_a_namespace_and_a_mavlink_robot_change_the_keys_and_kinds():
    sc = scenario.load(CONFIGS / "sitl_rovers3.yaml")
    ns = sc.fleet.namespace
    cns = {g.cn for g in keys.grants(sc)}
    assert {f"{r.name}.mavlink_bridge" for r in sc.robots} <= cns
    r = _rules(sc, f"{sc.robots[0].name}.mavlink_bridge")
    n0 = sc.robots[0].name
    assert r["put"] == {f"{ns}/{n0}/pose", f"{ns}/{n0}/beacon", f"{ns}/{n0}/status/robot"}


def test_an_existing_keystore_is_never_overwritten(ks, chain5):
    with pytest.raises(keys.KeysError, match="never overwritten"):
        keys.init(chain5, ks)


def test_router_certificate_names_its_hosts_and_only_it_may_serve_tls(ks):
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID

    def load(cn):
        return x509.load_pem_x509_certificate((ks / f"{cn}.pem").read_bytes())

    router = load(keys.ROUTER)
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"localhost", "base.local"} <= set(san.get_values_for_type(x509.DNSName))
    assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} >= {"127.0.0.1", "10.0.0.5"}
    agent = load("f1.follower").extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert list(agent) == [ExtendedKeyUsageOID.CLIENT_AUTH]


def test_check_names_the_file_that_is_missing_wrong_or_foreign(ks, chain5, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(ks, bad)
    (bad / "f1.follower.pem").unlink()
    with pytest.raises(keys.KeysError, match=r"f1\.follower\.pem: missing"):
        keys.check(bad, "f1.follower")
    (bad / "f2.follower.pem").write_text("not a certificate\n")
    with pytest.raises(keys.KeysError, match=r"f2\.follower\.pem: not a PEM certificate"):
        keys.check(bad, "f2.follower")
    # another robot's certificate in f3's place
    shutil.copy(bad / "f4.follower.pem", bad / "f3.follower.pem")
    with pytest.raises(keys.KeysError, match=r"f3\.follower\.pem: certificate of 'f4\.follower'"):
        keys.check(bad, "f3.follower")
    # f4's key swapped for another's
    shutil.copy(bad / "leader.leader.key", bad / "f4.follower.key")
    with pytest.raises(keys.KeysError, match=r"f4\.follower\.key: not the key of"):
        keys.check(bad, "f4.follower")
    # a certificate of another keystore's CA
    other = tmp_path / "other"
    keys.init(chain5, other)
    shutil.copy(other / "leader.sim_robot.pem", bad / "leader.sim_robot.pem")
    with pytest.raises(keys.KeysError, match=r"leader\.sim_robot\.pem: not issued by this keystore's CA"):
        keys.check(bad, "leader.sim_robot")
    # a key others may read
    (bad / "f2.sim_robot.key").chmod(0o644)
    with pytest.raises(keys.KeysError, match=r"f2\.sim_robot\.key: readable by others \(mode 0644\)"):
        keys.check(bad, "f2.sim_robot")
    # out of date
    later = datetime.datetime.now(datetime.UTC) + datetime.timedelta(days=keys.DEFAULT_DAYS + 1)
    with pytest.raises(keys.KeysError, match="not valid now"):
        keys.check(ks, "f1.follower", now=later)
    with pytest.raises(keys.KeysError, match=r"no Zenoh config for agent f9\.follower"):
        keys.check(ks, "f9.follower")
    with pytest.raises(keys.KeysError, match="no such keystore"):
        keys.check(tmp_path / "nowhere", "f1.follower")


def test_secure_config_points_at_the_keystore_wherever_it_is(ks, tmp_path):
    import shutil

    moved = tmp_path / "moved"
    shutil.copytree(ks, moved)
    conf = transport.secure_config(moved, "f1.follower")
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")) == str(
        moved.resolve() / "f1.follower.pem"
    )
    assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) == str(moved.resolve() / "ca.pem")


def test_keys_init_command_refuses_a_bad_host_and_days(tmp_path):
    import argparse

    def args(**kw):
        d = {
            "scenario": str(CONFIGS / "chain5.yaml"),
            "out": str(tmp_path / "k"),
            "host": [],
            "connect": [],
            "days": 365,
        }
        return argparse.Namespace(**{**d, **kw})

    with pytest.raises(keys.KeysError, match="--host 'bad host'"):
        keys.cmd_keys_init(args(host=["bad host"]))
    with pytest.raises(keys.KeysError, match="--days"):
        keys.cmd_keys_init(args(days=0))
    assert not (tmp_path / "k").exists()  # nothing written for a refused command
    assert keys.cmd_keys_init(args(host=["10.0.0.5", "rover-base.local"], connect=["tls/10.0.0.5:7447"])) == 0
    conf = zenoh.Config.from_file(str(tmp_path / "k" / "f1.follower.json5"))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tls/10.0.0.5:7447"]
