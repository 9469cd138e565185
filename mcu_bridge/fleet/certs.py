"""A fleet's certificates: one CA, one key and certificate per identity, and
for each identity a Zenoh client config that uses them.

`mcu-bridge certs init DIR` makes the CA; `mcu-bridge certs issue DIR NAME
--role ROLE` makes an identity and records it in DIR/fleet.json, the registry
from which `mcu-bridge router --secure DIR` builds its access-control policy
(see router.py here). Keys are ECDSA P-256, written 0600.

Zenoh's TLS stack (rustls/webpki) rejects certificates without v3 extensions,
so every certificate here carries basic constraints, key usage, extended key
usage and key identifiers; the router's has its host names as SANs, which
Zenoh checks against the endpoint a client connects to.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import re
import sys
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from ..ros2 import acl

ROLES = ("robot", "controller", "monitor", "ros", "router")
REGISTRY = "fleet.json"
CA_CERT = "ca.pem"
CA_KEY = "ca-key.pem"
DEFAULT_HOSTS = ("localhost", "127.0.0.1")
DEFAULT_CONNECT = "tls/localhost:7448"
#: Matches any robot prefix, of any depth, in the policy's key expressions.
ANY_PREFIX = "**"
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,62}")
_RESERVED = {"ca", "ca-key", "fleet"}


class CertError(Exception):
    """A refused certs operation: the CLI prints it on one line (exit 1)."""


@dataclass
class Identity:
    name: str
    role: str
    #: robot: the one prefix it serves; controller/monitor: what it may reach.
    prefixes: list[str] = field(default_factory=list)
    not_after: str = ""  # ISO 8601, for the people reading the registry
    #: robot: its one `run --ros2-namespace` (normalized, e.g. /robot7), or
    #: none when it does not speak ROS 2; ros: the namespaces it may drive
    #: ("**": every one).
    ros2_namespaces: list[str] = field(default_factory=list)
    ros2_domain: int | None = None

    def to_json(self) -> dict:
        out = {"name": self.name, "role": self.role, "prefixes": self.prefixes, "not_after": self.not_after}
        if self.ros2_domain is not None:  # absent otherwise: registries without ROS 2 read as before
            out["ros2_namespaces"] = self.ros2_namespaces
            out["ros2_domain"] = self.ros2_domain
        return out


# --- registry -------------------------------------------------------------------


def load_registry(directory: str | os.PathLike) -> list[Identity]:
    path = Path(directory) / REGISTRY
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CertError(f"{path}: no fleet registry here (run `mcu-bridge certs init {directory}` first)") from None
    except (OSError, ValueError) as e:
        raise CertError(f"{path}: cannot read the fleet registry: {e}") from None
    out = []
    for entry in data.get("identities", []):
        try:
            ident = Identity(
                entry["name"], entry["role"], list(entry.get("prefixes", [])), entry.get("not_after", ""),
                list(entry.get("ros2_namespaces", [])), entry.get("ros2_domain"),
            )
            if ident.ros2_domain is not None:
                check_domain(ident.ros2_domain)
                for ns in ident.ros2_namespaces:
                    _check_namespace(ns)
        except (KeyError, TypeError, CertError):
            raise CertError(f"{path}: malformed entry {entry!r}") from None
        if ident.role not in ROLES:
            raise CertError(f"{path}: {ident.name}: unknown role {ident.role!r}")
        out.append(ident)
    return out


def _save_registry(directory: Path, identities: list[Identity]) -> None:
    path = directory / REGISTRY
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"identities": [i.to_json() for i in identities]}, indent=2) + "\n")
    os.replace(tmp, path)  # a reader (the router starting) sees the old or the new file, whole


# --- files ----------------------------------------------------------------------


def _write_new(path: Path, data: bytes, mode: int, *, overwrite: bool = False) -> None:
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(path, flags, mode)
    except FileExistsError:
        raise CertError(f"{path} already exists: refusing to overwrite it") from None
    with os.fdopen(fd, "wb") as f:
        os.fchmod(f.fileno(), mode)  # os.open's mode is masked by the umask, and ignored for an existing file
        f.write(data)


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _cert_pem(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def check_name(name: str) -> None:
    if not _NAME.fullmatch(name) or name in _RESERVED:
        raise CertError(
            f"invalid name {name!r}: use letters, digits, '.', '_' and '-' (up to 63, not ca/ca-key/fleet); "
            "it becomes the certificate's common name and the file names"
        )


def check_prefix(prefix: str) -> None:
    # The same rules as the bridge's --prefix, plus '**' for "any robot".
    if prefix == ANY_PREFIX:
        return
    chunks = prefix.split("/")
    if not prefix or not all(chunks) or any(c in prefix for c in "$?#") or any("*" in c and c != "*" for c in chunks):
        raise CertError(f"invalid prefix {prefix!r}: a key prefix like robot7 or fleet/robot7 ('*' for one chunk, '**' for any)")


def check_domain(domain) -> None:
    try:
        acl.check_domain(domain)
    except ValueError:
        raise CertError(f"invalid --ros2-domain {domain!r}: a ROS domain id 0..{acl.MAX_DOMAIN}") from None


def _check_namespace(namespace: str) -> str:
    if namespace == acl.ANY_NAMESPACE:
        return namespace
    try:
        return acl.normalize_namespace(namespace)
    except ValueError as e:
        raise CertError(f"invalid --ros2-namespace: {e}") from None


def prefixes_overlap(a: str, b: str) -> bool:
    """Whether one key prefix equals or lies inside the other, chunk by chunk:
    `site` and `site/r1` overlap, `site` and `site2` do not."""
    ca, cb = a.split("/"), b.split("/")
    n = min(len(ca), len(cb))
    return ca[:n] == cb[:n]


def _overlap_reason(mine: str, theirs: str, other: str) -> str:
    # A robot may serve and look at all of <prefix>/**: a robot whose prefix
    # contains another's could answer that robot's commands and publish its
    # telemetry, and one inside another's would be open to that robot.
    if mine == theirs:
        return f"prefix {mine!r} is already served by robot {other}"
    outer, inner = (theirs, mine) if len(theirs) < len(mine) else (mine, theirs)
    where = "lies inside" if outer == theirs else "contains"
    return (
        f"prefix {mine!r} {where} robot {other}'s prefix {theirs!r}: a robot may serve all of {outer}/**, "
        f"so the robot at {outer!r} could answer the commands of the one at {inner!r} and publish its "
        "telemetry; give each robot a prefix outside every other's"
    )


def check_robot_prefixes(identities: list[Identity]) -> None:
    """Refuse a registry in which one robot's prefix equals, contains or lies
    inside another's (`issue` refuses to make one; an older version did not)."""
    robots = [i for i in identities if i.role == "robot" and i.prefixes]
    for k, a in enumerate(robots):
        for b in robots[k + 1:]:
            if prefixes_overlap(a.prefixes[0], b.prefixes[0]):
                raise CertError(
                    f"robots {a.name} and {b.name}: {_overlap_reason(b.prefixes[0], a.prefixes[0], a.name)} "
                    f"(revoke one and issue it again with a prefix of its own)"
                )


# --- init -----------------------------------------------------------------------


def init(directory: str | os.PathLike, *, days: int = 3650, common_name: str | None = None) -> Path:
    """Make DIR with a new CA and an empty registry. Refuses an existing CA."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    for name in (CA_KEY, CA_CERT, REGISTRY):
        if (d / name).exists():
            raise CertError(f"{d / name} already exists: refusing to overwrite it")
    key = ec.generate_private_key(ec.SECP256R1())
    # A unique name per CA: two fleets' CAs are told apart in error messages.
    subject = x509.Name([
        x509.NameAttribute(NameOID.ORGANIZATION_NAME, "mcu-bridge fleet"),
        x509.NameAttribute(NameOID.COMMON_NAME, common_name or f"mcu-bridge fleet CA {uuid.uuid4().hex[:8]}"),
    ])
    now = _now()
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(ski, critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write_new(d / CA_KEY, _key_pem(key), 0o600)
    _write_new(d / CA_CERT, _cert_pem(cert), 0o644)
    _save_registry(d, [])
    return d


# --- issue ----------------------------------------------------------------------


def _load_ca(d: Path):
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    try:
        ca_cert = x509.load_pem_x509_certificate((d / CA_CERT).read_bytes())
        ca_key = serialization.load_pem_private_key((d / CA_KEY).read_bytes(), password=None)
    except FileNotFoundError as e:
        raise CertError(f"{e.filename}: not found (run `mcu-bridge certs init {d}` first)") from None
    except (OSError, ValueError) as e:
        raise CertError(f"cannot load the CA in {d}: {e}") from None
    return ca_cert, ca_key


def _san(hosts) -> list:
    from cryptography import x509

    out = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def issue(
    directory: str | os.PathLike,
    name: str,
    role: str,
    *,
    prefixes: list[str] | None = None,
    connect: str = DEFAULT_CONNECT,
    days: int = 365,
    hosts: list[str] | None = None,
    replace: bool = False,
    not_before: dt.datetime | None = None,
    ros2_namespaces: list[str] | None = None,
    ros2_domain: int | None = None,
) -> Identity:
    """Issue NAME's key and certificate, write DIR/NAME.json5 (not for the
    router) and record NAME in the registry. `replace` re-issues an existing
    name (rotation): new key, new certificate, same registry entry."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    d = Path(directory)
    check_name(name)
    if role not in ROLES:
        raise CertError(f"invalid role {role!r}: choose from {', '.join(ROLES)}")
    if days < 1 and not_before is None:
        raise CertError(f"--days must be at least 1 (got {days})")
    if hosts and role != "router":
        raise CertError("--host is for the router's certificate only (--role router)")
    registry = load_registry(d)
    ca_cert, ca_key = _load_ca(d)
    prefixes = list(prefixes or [])
    before = next((i for i in registry if i.name == name and i.role == role), None)
    if replace and before is not None:
        # Rotation keeps the identity's rights unless new ones are given.
        prefixes = prefixes or list(before.prefixes)
        if not ros2_namespaces and ros2_domain is None:
            ros2_namespaces, ros2_domain = list(before.ros2_namespaces), before.ros2_domain
    if role == "robot":
        if len(prefixes) > 1:
            raise CertError("a robot serves one prefix: give --prefix once")
        prefixes = prefixes or [name]
        if "*" in prefixes[0]:
            raise CertError(f"a robot serves one concrete prefix, not {prefixes[0]!r}")
        if prefixes[0].split("/", 1)[0].isdigit():
            # rmw_zenoh's data keys start with the ROS domain id: a ros
            # identity that reads its domain (`D/**`) would read this robot.
            raise CertError(
                f"a robot's prefix cannot start with a number ({prefixes[0]!r}): ROS 2 topics live under "
                "<domain id>/..., so a ros identity reading its domain would read this robot (give --prefix)"
            )
    elif role in ("router", "ros"):
        if prefixes:
            what = "the router" if role == "router" else "a ros identity (it reaches ROS topics, never a robot's prefix)"
            raise CertError(f"--prefix does not apply to {what}")
    else:
        prefixes = prefixes or [ANY_PREFIX]
    for p in prefixes:
        check_prefix(p)
    namespaces, domain = _ros2_scope(role, list(ros2_namespaces or []), ros2_domain)
    if not connect.startswith("tls/"):
        raise CertError(f"--connect {connect!r}: the secure router is reached at a tls/HOST:PORT endpoint")

    existing = next((i for i in registry if i.name == name), None)
    if existing is not None and not replace:
        raise CertError(f"{name} is already issued in {d / REGISTRY} (use --replace to re-issue it, for rotation)")
    if existing is not None and existing.role != role:
        raise CertError(f"{name} was issued as {existing.role}: revoke it first to change its role")
    if role == "router":
        other = next((i for i in registry if i.role == "router" and i.name != name), None)
        if other is not None:
            raise CertError(f"{d} already has a router identity ({other.name}): one per directory")
    if role == "robot":
        taken = next(
            (i for i in registry if i.role == "robot" and i.name != name and i.prefixes
             and prefixes_overlap(i.prefixes[0], prefixes[0])),
            None,
        )
        if taken is not None:
            raise CertError(_overlap_reason(prefixes[0], taken.prefixes[0], taken.name))
        if domain is not None:
            twin = next(
                (i for i in registry if i.role == "robot" and i.name != name
                 and i.ros2_domain == domain and i.ros2_namespaces == namespaces),
                None,
            )
            if twin is not None:
                raise CertError(f"ROS namespace {namespaces[0]} in domain {domain} is already robot {twin.name}'s")

    key = ec.generate_private_key(ec.SECP256R1())
    start = not_before or (_now() - dt.timedelta(minutes=5))  # some slack for clocks a little behind
    end = start + dt.timedelta(days=days)
    eku = [ExtendedKeyUsageOID.CLIENT_AUTH]
    if role == "router":
        eku = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "mcu-bridge fleet"),
            x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role),
            x509.NameAttribute(NameOID.COMMON_NAME, name),
        ]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
                encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage(eku), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
    )
    if role == "router":
        builder = builder.add_extension(x509.SubjectAlternativeName(_san(hosts or DEFAULT_HOSTS)), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())

    key_path, cert_path = d / f"{name}-key.pem", d / f"{name}.pem"
    _write_new(key_path, _key_pem(key), 0o600, overwrite=replace)
    _write_new(cert_path, _cert_pem(cert), 0o644, overwrite=replace)
    if role != "router":
        text = client_config_text(d, name, role, prefixes, connect, namespaces, domain)
        _write_new(d / f"{name}.json5", text.encode(), 0o644, overwrite=replace)

    ident = Identity(name, role, prefixes, end.isoformat(timespec="seconds"), namespaces, domain)
    registry = [i for i in registry if i.name != name] + [ident]
    _save_registry(d, registry)
    return ident


def _ros2_scope(role: str, namespaces: list[str], domain: int | None) -> tuple[list[str], int | None]:
    """(normalized namespaces, domain) for the registry; ([], None) without ROS 2."""
    if role in ("controller", "monitor", "router"):
        if namespaces or domain is not None:
            raise CertError(f"--ros2-namespace and --ros2-domain are for --role robot or ros, not {role}")
        return [], None
    if domain is not None:
        check_domain(domain)
    if role == "robot":
        if not namespaces:
            if domain is not None:
                raise CertError("--ros2-domain needs --ros2-namespace for a robot (the namespace its `run --ros2` uses)")
            return [], None
        if len(namespaces) > 1:
            raise CertError("a robot's bridge has one ROS namespace: give --ros2-namespace once")
        if namespaces[0] == acl.ANY_NAMESPACE:
            raise CertError("a robot has one concrete ROS namespace, not '**'")
        return [_check_namespace(namespaces[0])], 0 if domain is None else domain
    # ros: the namespaces it may drive, every one by default (as a controller's prefixes)
    out = []
    for ns in namespaces or [acl.ANY_NAMESPACE]:
        ns = _check_namespace(ns)
        if ns not in out:
            out.append(ns)
    return out, 0 if domain is None else domain


def revoke(directory: str | os.PathLike, name: str) -> Identity:
    """Remove NAME from the registry: the router denies it from its next start.
    The files stay (the certificate is still signed by the CA: only the
    registry, which the router's policy is built from, stops trusting it)."""
    d = Path(directory)
    registry = load_registry(d)
    found = next((i for i in registry if i.name == name), None)
    if found is None:
        raise CertError(f"{name} is not in {d / REGISTRY}")
    _save_registry(d, [i for i in registry if i.name != name])
    return found


def client_config_text(
    d: Path, name: str, role: str, prefixes: list[str], connect: str,
    ros2_namespaces: list[str] = (), ros2_domain: int | None = None,
) -> str:
    a = d.resolve()
    tls = {
        "root_ca_certificate": str(a / CA_CERT),
        "connect_certificate": str(a / f"{name}.pem"),
        "connect_private_key": str(a / f"{name}-key.pem"),
        # Without it a Zenoh client does not present its certificate at all.
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }
    conf = {
        "mode": "client",
        "connect": {"endpoints": [connect]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls}},
    }
    ros = ""
    if role == "robot" and ros2_domain is not None:
        ros = f" --ros2 --ros2-namespace {ros2_namespaces[0]} --ros2-domain-id {ros2_domain}"
    if role == "ros":
        use = f"a ROS 2 node in domain {ros2_domain}: ZENOH_SESSION_CONFIG_URI={a / name}.json5 with rmw_zenoh"
    else:
        use = {
            "robot": f"mcu-bridge run --prefix {prefixes[0] if prefixes else name}{ros} --zenoh-config {a / name}.json5",
            "controller": f"mcu-bridge call|watch|status --prefix ROBOT --zenoh-config {a / name}.json5",
            "monitor": f"mcu-bridge watch|status --prefix ROBOT --zenoh-config {a / name}.json5",
        }[role]
    scope = f"prefixes {', '.join(prefixes)}" if role != "ros" else f"ROS namespaces {', '.join(ros2_namespaces)}"
    head = (
        f"/// Zenoh client config of {name} ({role}, {scope}), written by\n"
        f"/// `mcu-bridge certs issue`. Use: {use}\n"
        "/// The paths are absolute: move the files, and edit them here.\n"
    )
    return head + json.dumps(conf, indent=2) + "\n"


# --- the `mcu-bridge certs` command ------------------------------------------------


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="certs_command", metavar="ACTION", required=True)
    q = sub.add_parser("init", help="make a fleet CA in DIR (refuses to overwrite one)")
    q.add_argument("dir", metavar="DIR")
    q.add_argument("--days", type=int, default=3650, help="validity of the CA in days (default: 3650)")
    q = sub.add_parser(
        "issue", help="issue an identity: NAME-key.pem, NAME.pem and (not for the router) NAME.json5, a Zenoh client config"
    )
    q.add_argument("dir", metavar="DIR")
    q.add_argument("name", metavar="NAME", help="the certificate's common name, e.g. robot7 or alice")
    q.add_argument(
        "--role", required=True, choices=ROLES,
        help="robot: a bridge (run); controller: commands robots; monitor: reads them; "
        "ros: a ROS 2 node that drives robots (Nav2, teleop) through rmw_zenoh; router: the secure router",
    )
    q.add_argument(
        "--prefix", action="append", metavar="P",
        help="robot: the prefix it serves (default: NAME); controller/monitor: a prefix it may reach "
        "(repeatable; default: every robot)",
    )
    q.add_argument(
        "--ros2-namespace", action="append", metavar="NS",
        help="robot: the ROS namespace of its `run --ros2` (once, e.g. robot7: its topics and graph tokens are "
        "allowed there only); ros: a namespace whose cmd_vel and software_emergency_stop it may publish "
        "(repeatable; default: every namespace)",
    )
    q.add_argument(
        "--ros2-domain", type=int, metavar="D",
        help=f"robot and ros: the ROS domain id of those topics, 0..{acl.MAX_DOMAIN} (default: 0)",
    )
    q.add_argument("--connect", default=DEFAULT_CONNECT, metavar="tls/HOST:PORT",
                   help=f"the secure router's endpoint, written into NAME.json5 (default: {DEFAULT_CONNECT})")
    q.add_argument("--days", type=int, default=365, help="validity in days (default: 365)")
    q.add_argument("--host", action="append", metavar="NAME",
                   help=f"router only: a host name or address clients connect to (repeatable; default: {' '.join(DEFAULT_HOSTS)})")
    q.add_argument("--replace", action="store_true", help="re-issue an existing NAME (new key and certificate): rotation")
    q = sub.add_parser("revoke", help="remove NAME from the registry: the secure router denies it from its next start")
    q.add_argument("dir", metavar="DIR")
    q.add_argument("name", metavar="NAME")
    q = sub.add_parser("list", help="the identities in DIR's registry")
    q.add_argument("dir", metavar="DIR")


def run(args) -> int:
    try:
        if args.certs_command == "init":
            d = init(args.dir, days=args.days)
            print(f"CA written: {d / CA_CERT} (certificate), {d / CA_KEY} (key, mode 0600; keep it off the robots)")
        elif args.certs_command == "issue":
            ident = issue(
                args.dir, args.name, args.role, prefixes=args.prefix, connect=args.connect,
                days=args.days, hosts=args.host, replace=args.replace,
                ros2_namespaces=args.ros2_namespace, ros2_domain=args.ros2_domain,
            )
            d = Path(args.dir)
            files = [f"{d / ident.name}.pem", f"{d / ident.name}-key.pem"]
            if ident.role != "router":
                files.append(f"{d / ident.name}.json5")
            scope = f" for {', '.join(ident.prefixes)}" if ident.prefixes else ""
            if ident.ros2_domain is not None:
                scope += f"{' and' if scope else ' for'} ROS namespace {', '.join(ident.ros2_namespaces)} in domain {ident.ros2_domain}"
            print(f"{ident.role} {ident.name}{scope}, valid until {ident.not_after}: {' '.join(files)}")
        elif args.certs_command == "revoke":
            ident = revoke(args.dir, args.name)
            print(f"{ident.name} ({ident.role}) removed from the registry: restart the router to deny it")
        else:
            for ident in load_registry(args.dir):
                ros = f"\tros2 {ident.ros2_domain}:{','.join(ident.ros2_namespaces)}" if ident.ros2_domain is not None else ""
                print(f"{ident.name}\t{ident.role}\t{','.join(ident.prefixes) or '-'}\t{ident.not_after}{ros}")
    except CertError as e:
        print(f"mcu-bridge certs: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"mcu-bridge certs: {e.filename}: {e.strerror}", file=sys.stderr)
        return 1
    return 0
