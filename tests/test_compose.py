"""docker-compose.yml cannot run here (no Docker), so it is read: its wiring must match
configs/sitl_rovers3.yaml and every `fleet` command in it must parse with the real CLI."""

import math
import re

import yaml

from conftest import ROOT
from fleet import geo, scenario
from fleet.cli import build_parser


def _compose():
    text = (ROOT / "docker-compose.yml").read_text()
    # Compose's ${VAR:-default} interpolation, with every variable unset (the defaults).
    text = re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", text)
    assert "${" not in text, "a variable without a default"
    return yaml.safe_load(text)["services"]


def _arg(cmd, flag):
    return cmd[cmd.index(flag) + 1]


def test_every_robot_has_its_sitl_bridge_and_controller_and_every_command_parses():
    services = _compose()
    sc = scenario.load(ROOT / "configs/sitl_rovers3.yaml")
    parser = build_parser()
    kinds = {}
    for svc in services.values():
        if svc.get("build") != ".":
            continue
        cmd = [str(c) for c in svc["command"]]
        args = parser.parse_args(cmd)  # argparse exits (a test failure) on a bad flag
        assert (ROOT / args.scenario).is_file()
        if cmd[0] == "agent":
            kinds[(args.name, cmd[1])] = svc
            assert _arg(cmd, "--connect") == "tcp/zenoh:7447" and "zenoh" in svc["depends_on"]
    for r in sc.robots:
        assert (r.name, "mavlink_bridge") in kinds
        assert (r.name, "follower" if r.leader else "leader") in kinds


def test_each_sitl_home_is_where_the_scenario_puts_its_robot():
    services = _compose()
    sc = scenario.load(ROOT / "configs/sitl_rovers3.yaml")
    o = sc.mavlink.origin
    origin = geo.Geodetic(o.lat, o.lon, o.alt)
    bridges = {
        str(_arg(svc["command"], "--name")): svc
        for svc in services.values()
        if svc.get("build") == "." and svc["command"][:2] == ["agent", "mavlink_bridge"]
    }
    for r in sc.robots:
        url = _arg(bridges[r.name]["command"], "--url")
        host, port = re.fullmatch(r"tcp:([\w-]+):(\d+)", url).groups()
        assert port == "5760"  # each container runs instance 0
        sitl = services[host]
        assert host in bridges[r.name]["depends_on"]
        env = sitl["environment"]
        assert env["VEHICLE"] == "APMrover2" and env["MODEL"] == "rover-skid"
        home = geo.geodetic_to_enu(geo.Geodetic(float(env["LAT"]), float(env["LON"]), float(env["ALT"])), origin)
        assert math.hypot(home.e - r.initial.x, home.n - r.initial.y) < 0.05  # m
        # DIR is the heading clockwise from north [deg]; theta is CCW from east.
        assert geo.yaw_ned_to_theta_enu(math.radians(float(env["DIR"]))) == r.initial.theta


# --------------------------------------------------------------------------- hardening, the secure variant


def _fleet_services(services):
    return {n: s for n, s in services.items() if s.get("build") == "."}


def test_zenoh_image_is_the_python_packages_version():
    from importlib.metadata import version

    services = _compose()
    for name in ("zenoh", "zenoh-rest"):
        assert services[name]["image"] == f"eclipse/zenoh:{version('eclipse-zenoh')}", name


def test_published_ports_are_on_loopback_and_rest_only_in_its_profile():
    services = _compose()
    for name, svc in services.items():
        for port in svc.get("ports", []):
            assert str(port).startswith("127.0.0.1:"), (name, port)
        if any(":8000" in str(p) for p in svc.get("ports", [])) or "--rest-http-port" in svc.get("command", []):
            assert svc.get("profiles") == ["rest"], name


def _listen_port(svc) -> int:
    m = re.search(r":([0-9A-F]{4}) \[0-9A-F\]\+:0000 0A", " ".join(svc["healthcheck"]["test"]))
    assert m, svc["healthcheck"]
    return int(m.group(1), 16)


def test_agents_start_once_the_router_and_their_rovers_are_healthy():
    services = _compose()
    assert _listen_port(services["zenoh"]) == 7447
    for n in ("sitl0", "sitl1", "sitl2"):
        assert _listen_port(services[n]) == 5760
    for name, svc in _fleet_services(services).items():
        assert svc["depends_on"]["zenoh"] == {"condition": "service_healthy"}, name
        cmd = [str(c) for c in svc["command"]]
        if "--url" in cmd:
            sitl = re.fullmatch(r"tcp:([\w-]+):\d+", _arg(cmd, "--url")).group(1)
            assert svc["depends_on"][sitl] == {"condition": "service_healthy"}, name


def _secure():
    """docker-compose.yml with docker-compose.secure.yml over it (compose's merge: command and working_dir
    replaced, volumes added)."""
    services = _compose()
    over = yaml.safe_load((ROOT / "docker-compose.secure.yml").read_text())["services"]
    for name, o in over.items():
        svc = dict(services[name])
        for k, v in o.items():
            svc[k] = [*svc.get(k, []), *v] if k == "volumes" else v
        services[name] = svc
    return services


def test_secure_variant_runs_every_agent_with_its_certificate_through_the_tls_router(tmp_path):
    from fleet import keys

    services = _secure()
    parser = build_parser()
    z = services["zenoh"]
    assert z["command"] == ["-c", "/keys/router.json5"] and z["working_dir"] == "/keys"
    assert "./keys:/keys:ro" in z["volumes"]
    for name, svc in _fleet_services(services).items():
        cmd = [str(c) for c in svc["command"]]
        args = parser.parse_args(cmd)
        assert args.secure == "/keys" and args.connect == ["tls/zenoh:7447"], name
        assert "./keys:/keys:ro" in svc["volumes"], name
    # the router config `fleet keys init` writes is the one the router service reads: TLS on 7447
    sc = scenario.load(ROOT / "configs/sitl_rovers3.yaml")
    keys.init(sc, tmp_path / "keys", hosts=["zenoh"])
    router = (tmp_path / "keys" / "router.json5").read_text()
    assert '"tls/0.0.0.0:7447"' in router and '"access_control"' in router


def test_dockerfile_runs_as_non_root_with_dependencies_in_their_own_layer():
    text = re.sub(r"\\\n\s*", " ", (ROOT / "Dockerfile").read_text())  # one line per instruction
    lines = [x.strip() for x in text.splitlines() if x.strip() and not x.startswith("#")]
    users = [x.split()[1] for x in lines if x.startswith("USER ")]
    assert users and users[-1] not in ("root", "0")
    first = next(i for i, x in enumerate(lines) if x.startswith("COPY fleet"))
    deps = next(i for i, x in enumerate(lines) if x.startswith("RUN") and "pip install -r" in x)
    assert lines.index("COPY pyproject.toml ./") < deps < first
    assert any("pip install --no-deps ." in x for x in lines[first:])
