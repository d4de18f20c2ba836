"""A fleet's keystore (`fleet keys init`): a certificate authority, one certificate per agent, one Zenoh config each.

The anchor is ROS 2's SROS2 (`ros2 security create_keystore` / `create_enclave`); here the enclaves and the
access policy are derived from the scenario, so one command makes all of it.  Layout of ``KEYSTORE``
(folder mode 0700; every file with a private key mode 0600, created so, never chmod-ed after):

- ``ca.pem`` the CA's certificate (every agent trusts it), ``ca.key`` its key (keep it off the robots);
- per agent ``<cn>.pem``, ``<cn>.key``, ``<cn>.json5``: its certificate, its key, its Zenoh config (client
  mode, mutual TLS).  ``<cn>`` is ``<robot>.<kind>`` (``f1.follower``, ``leader.sim_robot``) or
  ``_run.<kind>`` for the run's agents (``_run.recorder``, ``_run.foxglove_live``, ``_run.supervisor``);
- ``router.pem``, ``router.key``: the router's certificate (serverAuth; names: localhost, 127.0.0.1, ::1 and
  every ``--host``), and ``router.json5``: a zenohd config that listens on TLS and enforces the access policy.
  ``_run.supervisor.json5`` is `fleet up`'s: its embedded router, with the same policy.

Paths inside the configs are relative to the keystore: ``--secure KEYSTORE`` resolves them there; zenohd
resolves them against its working folder (docker-compose.secure.yml runs it in the mounted keystore).

The access policy (``acl``): Zenoh's access control on the router, default deny, one subject per certificate
common name.  Only the router enforces it, so under ``--secure`` every agent is a client of the router (a
peer would also talk to other peers directly, past the router's checks).
"""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
import json
import os
import re
import stat
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fleet.cliutil import CliError

RUN = "_run"  # transport.RUN: the run-level agents' first chunk
SUPERVISOR = f"{RUN}.supervisor"
OPERATOR = f"{RUN}.operator"  # `fleet set --secure`: asks the supervisor to change the formation, nothing else
ROUTER = "router"
CA_CERT, CA_KEY = "ca.pem", "ca.key"
DEFAULT_DAYS = 365
# backend -> the agent that moves the robot (as fleet.agents.common.ROBOT_KIND; the library cannot import it)
ROBOT_KIND = {"sim": "sim_robot", "mavlink": "mavlink_bridge"}
_HOST = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9.-]{0,251}[A-Za-z0-9])?|[0-9A-Fa-f:.]+")  # a DNS name or an IP address
ROUTER_HOSTS = ("localhost", "127.0.0.1", "::1")  # the router certificate's names before any --host

# Zenoh's ACL messages (zenoh 1.x DEFAULT_CONFIG.json5, `access_control`).
_DELIVER = ["put", "delete", "declare_subscriber", "liveliness_token", "declare_liveliness_subscriber", "reply"]


class KeysError(CliError):
    """A keystore, certificate or key that cannot be used: one line naming the file (exit 2)."""


@dataclass(frozen=True)
class Grant:
    """What one agent may do on the router, as key expressions."""

    cn: str
    put: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    token: tuple[str, ...] = ()
    watch: tuple[str, ...] = ()  # liveliness subscribers and queries
    query: tuple[str, ...] = ()  # queries (gets) it may send


def cn_of(robot: str, kind: str) -> str:
    """The certificate common name of the agent ``kind`` of ``robot`` (``_run`` for the run's agents)."""
    return f"{robot}.{kind}"


def grants(sc: Any) -> list[Grant]:
    """Every agent of the scenario ``sc`` and what it may do (docs/zenoh.md, "Security")."""
    ns = sc.fleet.namespace
    out: list[Grant] = []
    for r in sc.robots:
        name = r.name
        robot_kind = ROBOT_KIND[sc.backend_of(name)]
        out.append(
            Grant(
                cn_of(name, robot_kind),
                put=(f"{ns}/{name}/pose", f"{ns}/{name}/beacon", f"{ns}/{name}/status/robot"),
                subscribe=(f"{ns}/{name}/cmd_vel", f"{ns}/{RUN}/**"),
                token=(f"{ns}/{name}/alive/{robot_kind}",),
            )
        )
        ctl = "leader" if r.leader is None else "follower"
        own = [f"{ns}/{name}/cmd_vel", f"{ns}/{name}/status", f"{ns}/{name}/reference"]
        if ctl == "follower":
            own.insert(1, f"{ns}/{name}/formation")
        # A controller reads every robot's pose (the safety filter), its leaders' status and reference.
        out.append(
            Grant(
                cn_of(name, ctl),
                put=tuple(own),
                subscribe=(f"{ns}/**",),
                token=(f"{ns}/{name}/alive/{ctl}",),
                watch=(f"{ns}/**",),
            )
        )
    for kind in ("recorder", "foxglove_live"):
        out.append(
            Grant(cn_of(RUN, kind), subscribe=(f"{ns}/**",), token=(f"{ns}/{RUN}/alive/{kind}",), watch=(f"{ns}/**",))
        )
    out.append(Grant(SUPERVISOR, put=(f"{ns}/{RUN}/**",), subscribe=(f"{ns}/**",), watch=(f"{ns}/**",)))
    # fleet set: one query, on the supervisor's formation-change key (its answer comes back as a reply)
    out.append(Grant(OPERATOR, query=(f"{ns}/{RUN}/set",)))
    # A separate router (zenohd, router.json5) that `fleet up` connects to forwards what its own policy let
    # through: `fleet up`'s router takes it (it would deny every message of a link whose end it cannot name).
    every = (f"{ns}/**",)
    out.append(Grant(ROUTER, put=every, subscribe=every, token=every, watch=every))
    return out


def acl(sc: Any) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for the scenario: deny by default; per agent, ingress (what it sends
    the router) only its grant; egress (what the router hands it) anything of the fleet, which it gets only
    where its subscriptions were allowed."""
    ns = sc.fleet.namespace
    rules: list[dict[str, Any]] = [
        {"id": "deliver", "messages": _DELIVER, "flows": ["egress"], "permission": "allow", "key_exprs": [f"{ns}/**"]}
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for g in grants(sc):
        ids = []
        for what, messages, kes in (
            ("put", ["put"], g.put),
            ("subscribe", ["declare_subscriber"], g.subscribe),
            ("token", ["liveliness_token"], g.token),
            ("watch", ["declare_liveliness_subscriber", "liveliness_query"], g.watch),
            ("query", ["query"], g.query),
        ):
            if kes:
                rid = f"{g.cn}/{what}"
                rules.append(
                    {
                        "id": rid,
                        "messages": messages,
                        "flows": ["ingress"],
                        "permission": "allow",
                        "key_exprs": list(kes),
                    }
                )
                ids.append(rid)
        subjects.append({"id": g.cn, "cert_common_names": [g.cn]})
        policies.append({"id": g.cn, "rules": ids, "subjects": [g.cn]})
    policies.append({"id": "deliver", "rules": ["deliver"], "subjects": [s["id"] for s in subjects]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def client_config(cn: str, connect: Iterable[str] = ()) -> dict[str, Any]:
    """An agent's Zenoh config: a client of the router, over mutual TLS (paths relative to the keystore)."""
    conf: dict[str, Any] = {
        "mode": "client",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": CA_CERT,
                    "enable_mtls": True,
                    "connect_certificate": f"{cn}.pem",
                    "connect_private_key": f"{cn}.key",
                    "verify_name_on_connect": True,
                }
            }
        },
    }
    if connect:
        conf["connect"] = {"endpoints": list(connect)}
    return conf


def router_config(sc: Any, cert: str, listen: Iterable[str]) -> dict[str, Any]:
    """A router that takes only clients with a certificate of the CA and enforces ``acl(sc)``."""
    tls = {
        "root_ca_certificate": CA_CERT,
        "enable_mtls": True,
        "listen_certificate": f"{cert}.pem",
        "listen_private_key": f"{cert}.key",
        "connect_certificate": f"{cert}.pem",
        "connect_private_key": f"{cert}.key",
        "verify_name_on_connect": True,
    }
    conf: dict[str, Any] = {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": tls}},
        "access_control": acl(sc),
    }
    if listen:
        conf["listen"] = {"endpoints": list(listen)}
    return conf


# --------------------------------------------------------------------------- certificates


def _write(path: Path, data: bytes, private: bool) -> None:
    # Created with its final mode (O_EXCL: never an old file's mode, never a moment readable by others).
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _name(cn: str) -> Any:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name(
        [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "fleet"), x509.NameAttribute(NameOID.COMMON_NAME, cn)]
    )


def _san(hosts: Iterable[str]) -> list[Any]:
    from cryptography import x509

    out: list[Any] = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def _pem_key(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _cert(
    cn: str, key: Any, issuer: Any, issuer_key: Any, days: int, ca: bool, server_names: Iterable[str] = ()
) -> Any:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    now = datetime.datetime.now(datetime.UTC)
    b = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(issuer if issuer is not None else _name(cn))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))  # a host whose clock is a little behind
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )
    if ca:
        b = b.add_extension(_usage(key_cert_sign=True, crl_sign=True), critical=True)
    else:
        b = b.add_extension(_usage(digital_signature=True), critical=True)  # ECDHE-ECDSA: the key signs the handshake
        b = b.add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(issuer_key.public_key()), critical=False)
        names = list(server_names)
        # Only the router's certificate may serve TLS: an agent's stolen key cannot pose as the router.
        eku = (
            [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            if names
            else [ExtendedKeyUsageOID.CLIENT_AUTH]
        )
        b = b.add_extension(x509.ExtendedKeyUsage(eku), critical=False)
        b = b.add_extension(
            x509.SubjectAlternativeName(_san(names) if names else [x509.DNSName(_dns(cn))]), critical=False
        )
    return b.sign(issuer_key, hashes.SHA256())


def _usage(**on: bool) -> Any:
    from cryptography import x509

    names = ("digital_signature", "content_commitment", "key_encipherment", "data_encipherment", "key_agreement",
             "key_cert_sign", "crl_sign", "encipher_only", "decipher_only")  # fmt: skip
    return x509.KeyUsage(**{n: on.get(n, False) for n in names})


def _dns(cn: str) -> str:
    # A SAN entry must be a DNS name: '_' and '.' are kept as the readable part, anything else becomes '-'.
    return "".join(c if c.isalnum() or c in "-." else "-" for c in cn).strip("-.") or "agent"


def init(
    sc: Any, out: Path, hosts: Iterable[str] = (), connect: Iterable[str] = (), days: int = DEFAULT_DAYS
) -> list[str]:
    """Write a keystore for the scenario ``sc`` into the new folder ``out``; returns the agents' common names."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise KeysError(f"--out {out}: exists and is not an empty folder (a keystore is never overwritten)")
    try:
        out.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as e:
        raise KeysError(f"--out {out}: cannot create the folder: {e.strerror}") from None
    os.chmod(out, 0o700)  # an empty folder that already existed: its mode before anything is written
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = _cert("fleet CA", ca_key, None, ca_key, days, ca=True)
    _write(out / CA_KEY, _pem_key(ca_key), private=True)
    _write(out / CA_CERT, ca.public_bytes(serialization.Encoding.PEM), private=False)

    def issue(cn: str, server_names: Iterable[str] = ()) -> None:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _cert(cn, key, ca.subject, ca_key, days, ca=False, server_names=server_names)
        _write(out / f"{cn}.key", _pem_key(key), private=True)
        _write(out / f"{cn}.pem", cert.public_bytes(serialization.Encoding.PEM), private=False)

    names = [g.cn for g in grants(sc) if g.cn != ROUTER]
    server = [*ROUTER_HOSTS, *hosts]
    for cn in names:
        # The supervisor's embedded router serves TLS too: its certificate carries the router's names.
        issue(cn, server if cn == SUPERVISOR else ())
        conf = client_config(cn, connect)
        if cn == SUPERVISOR:
            conf = router_config(sc, SUPERVISOR, ())
        _write(out / f"{cn}.json5", (json.dumps(conf, indent=2) + "\n").encode(), private=False)
    issue(ROUTER, server)
    _write(
        out / f"{ROUTER}.json5",
        (json.dumps(router_config(sc, ROUTER, ["tls/0.0.0.0:7447"]), indent=2) + "\n").encode(),
        private=False,
    )
    return names


# --------------------------------------------------------------------------- using a keystore


def agent_config_path(keystore: Path, cn: str) -> Path:
    return keystore / f"{cn}.json5"


def check(keystore: Path, cn: str, now: datetime.datetime | None = None) -> None:
    """The agent ``cn``'s files in ``keystore`` can be used: present, readable, its certificate of this CA, in
    date, for this agent, and its key the certificate's.  Else a KeysError naming the file."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    if not keystore.is_dir():
        raise KeysError(f"--secure {keystore}: no such keystore folder (make one with `fleet keys init`)")
    conf = agent_config_path(keystore, cn)
    if not conf.is_file():
        raise KeysError(f"{conf}: no Zenoh config for agent {cn} in this keystore (made for another scenario?)")

    def read(p: Path) -> bytes:
        try:
            return p.read_bytes()
        except FileNotFoundError:
            raise KeysError(f"{p}: missing (the certificate or key of agent {cn})") from None
        except OSError as e:
            raise KeysError(f"{p}: cannot read: {e.strerror}") from None

    def load_cert(p: Path) -> Any:
        try:
            return x509.load_pem_x509_certificate(read(p))
        except ValueError:
            raise KeysError(f"{p}: not a PEM certificate") from None

    ca_p, cert_p, key_p = keystore / CA_CERT, keystore / f"{cn}.pem", keystore / f"{cn}.key"
    ca, cert = load_cert(ca_p), load_cert(cert_p)
    with contextlib.suppress(FileNotFoundError):  # missing: said below, by read()
        mode = stat.S_IMODE(key_p.stat().st_mode)
        if mode & 0o077:
            # As ssh does: a key others can read may have been read; the keystore made it 0600.
            raise KeysError(f"{key_p}: readable by others (mode {mode:04o}); `chmod 600 {key_p}`")
    try:
        key = serialization.load_pem_private_key(read(key_p), password=None)
    except (ValueError, TypeError):
        raise KeysError(f"{key_p}: not an unencrypted PEM private key") from None
    from cryptography.exceptions import InvalidSignature

    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature) as e:  # another issuer's name, key type, or signature
        raise KeysError(f"{cert_p}: not issued by this keystore's CA ({ca_p}): {type(e).__name__}") from None
    now = now or datetime.datetime.now(datetime.UTC)
    for p, c in ((ca_p, ca), (cert_p, cert)):
        if not c.not_valid_before_utc <= now <= c.not_valid_after_utc:
            raise KeysError(
                f"{p}: not valid now (valid {c.not_valid_before_utc:%Y-%m-%d} to {c.not_valid_after_utc:%Y-%m-%d})"
            )
    got = [a.value for a in cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)]
    if got != [cn]:
        raise KeysError(f"{cert_p}: certificate of {got[0] if got else 'no name'!r}, want {cn!r}")
    pub = serialization.PublicFormat.SubjectPublicKeyInfo
    enc = serialization.Encoding.DER
    if key.public_key().public_bytes(enc, pub) != cert.public_key().public_bytes(enc, pub):
        raise KeysError(f"{key_p}: not the key of {cert_p}")


def resolve_tls_paths(conf: Any, base: Path) -> None:
    """Point the TLS file paths of the zenoh config ``conf`` that are relative at ``base`` (the keystore)."""
    from fleet.transport import TLS_FILES

    for k in TLS_FILES:
        v = json.loads(conf.get_json(f"transport/link/tls/{k}"))
        if isinstance(v, str) and not os.path.isabs(v):
            conf.insert_json5(f"transport/link/tls/{k}", json.dumps(str((base / v).resolve())))


# --------------------------------------------------------------------------- command line


def cmd_keys_init(args: Any) -> int:
    from fleet import scenario

    sc = scenario.load(args.scenario)
    out = Path(args.out)
    if not 1 <= args.days <= 36500:
        raise KeysError(f"--days must be 1-36500, got {args.days}")
    for h in args.host:
        if not _HOST.fullmatch(h):
            raise KeysError(f"--host {h!r}: want a host name (letters, digits, '-', '.') or an IP address")
    names = init(sc, out, args.host, args.connect, args.days)
    print(f"wrote keystore {out}: CA {out / CA_CERT}, {len(names)} agents ({', '.join(names)}), router {ROUTER}")
    print(f"keep {out / CA_KEY} off the robots; an agent on another machine needs ca.pem and its own <name>.*")
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("keys", help="certificates and access policy for a fleet (--secure)")
    ks = p.add_subparsers(dest="keys_command", required=True)
    q = ks.add_parser(
        "init",
        help="a CA, a certificate, key and Zenoh config per agent of SCENARIO, and the router's policy",
        description="Write a new keystore: a CA, per agent a certificate, key (0600) and Zenoh config (client, "
        "mutual TLS), and the router's config with the access policy derived from the scenario (docs/zenoh.md).",
    )
    q.add_argument("scenario")
    q.add_argument("--out", required=True, metavar="KEYSTORE", help="a new (or empty) folder; made mode 0700")
    q.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="NAME",
        help="a host name or IP address the router is reached at, besides localhost (repeatable)",
    )
    q.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="the router's endpoint written into every agent's config, e.g. tls/10.0.0.5:7447",
    )
    q.add_argument("--days", type=int, default=DEFAULT_DAYS, help=f"validity [days] (default {DEFAULT_DAYS})")
    q.set_defaults(func=cmd_keys_init)
