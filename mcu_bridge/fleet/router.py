"""`mcu-bridge router`: a Zenoh router from the eclipse-zenoh package itself,
so a fleet needs no separate zenohd; with `--secure DIR`, TLS with client
certificates required and an access-control policy built from the fleet
registry that `mcu-bridge certs` keeps (not to be confused with router.py,
the CommandRouter inside the bridge). Its endpoints and Zenoh config file
come from the flags, MCU_BRIDGE_* and `--config FILE` as `run` reads them
(client/settings.py: `bridge_sources`); a router has no prefix.

The policy (Zenoh `access_control`, default deny) gives each identity in the
registry, by its certificate's common name, exactly what its role needs.
Flows are seen from the router: "ingress" is what a client sends to it,
"egress" what it forwards to that client. Zenoh allows a message when one of
the subject's rules has a key expression that *includes* the message's key,
so a monitor's `get */cmd/**` is refused although `*/cmd/get_pid` is allowed.
"""

from __future__ import annotations

import json
import re
import signal
import sys
import threading
from pathlib import Path

from ..ros2 import acl
from .certs import (
    ANY_PREFIX,
    CA_CERT,
    REGISTRY,
    CertError,
    Identity,
    check_robot_prefixes,
    load_registry,
)

DEFAULT_PLAIN_LISTEN = "tcp/127.0.0.1:7447"
DEFAULT_SECURE_LISTEN = "tls/0.0.0.0:7448"
PROG = "mcu-bridge router"


def _key(prefix: str, rest: str) -> str:
    # "**" + "/**" is not a canonical key expression; "**" alone says it.
    if prefix == ANY_PREFIX and rest == "**":
        return ANY_PREFIX
    return f"{prefix}/{rest}"


def _gets() -> list[str]:
    from ..protocol import COMMANDS

    return sorted(name for name, c in COMMANDS.items() if c.kind == "get")


def _rule(rule_id: str, flow: str, messages: list[str], keys: list[str]) -> dict:
    return {"id": rule_id, "flows": [flow], "messages": messages, "permission": "allow", "key_exprs": keys}


def rules_for(ident: Identity) -> list[dict]:
    """The allow rules of one identity (ids start with its name)."""
    n = ident.name
    if ident.role == "robot":
        own = [_key(p, "**") for p in ident.prefixes]
        return [
            # Serve its own prefix: publish, answer, declare queryables and tokens there.
            _rule(f"{n}/serve", "ingress", ["put", "delete", "reply", "declare_queryable", "liveliness_token"], own),
            # Look at its own prefix: the bridge asks whether <p>/alive is
            # already live and watches the <p>/bridges/* tokens for a second
            # bridge there.
            _rule(f"{n}/look", "ingress", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], own),
            _rule(f"{n}/hear", "egress", ["put", "delete", "reply", "liveliness_token"], own),
            # Receive queries and subscriber declarations (which tell a publisher
            # someone listens) on any key: a fleet-wide `*/status` query or
            # `*/data` subscription is not *included* in robot7/**, yet must
            # reach it. The router forwards a query only to the queryables
            # that match, and those were checked at ingress to be the robot's
            # own, as are its replies.
            _rule(f"{n}/receive", "egress", ["query", "declare_subscriber", "declare_liveliness_subscriber"], [ANY_PREFIX]),
        ] + _robot_ros2(ident)
    if ident.role == "controller":
        return [
            _rule(f"{n}/command", "ingress", ["query"], [_key(p, "cmd/**") for p in ident.prefixes]),
            _rule(f"{n}/read", "ingress", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], [ANY_PREFIX]),
            _rule(f"{n}/status", "ingress", ["query"], [_key(ANY_PREFIX, "status")]),
            _rule(f"{n}/deliver", "egress", ["put", "delete", "reply", "liveliness_token", "declare_queryable"], [ANY_PREFIX]),
        ]
    if ident.role == "monitor":
        mine = [_key(p, "**") for p in ident.prefixes]
        queries = [_key(p, "status") for p in ident.prefixes]
        queries += [_key(p, f"cmd/{g}") for p in ident.prefixes for g in _gets()]
        return [
            _rule(f"{n}/read", "ingress", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], mine),
            _rule(f"{n}/get", "ingress", ["query"], queries),
            _rule(f"{n}/deliver", "egress", ["put", "delete", "reply", "liveliness_token", "declare_queryable"], mine),
        ]
    if ident.role == "ros":
        keys = acl.driver_keys(ident.ros2_domain or 0, ident.ros2_namespaces)
        return [
            # Drive: publish the robots' command topics (and learn that their
            # bridges subscribe there, or the session would not send).
            _rule(f"{n}/drive", "ingress", ["put"], keys["publish"]),
            _rule(f"{n}/drive-match", "egress", ["declare_subscriber"], keys["publish"]),
            # Read every topic of the domain and the whole graph there.
            _rule(f"{n}/read", "ingress", ["declare_subscriber"], keys["read"]),
            _rule(f"{n}/deliver", "egress", ["put"], keys["read"]),
            # Be in the graph: its node's and entities' tokens, and see the others'.
            _rule(f"{n}/graph", "ingress", ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"], keys["graph"]),
            _rule(f"{n}/graph-deliver", "egress", ["liveliness_token", "reply"], keys["graph"]),
        ]
    return []  # the router itself needs no rule: it is not a remote face


def _robot_ros2(ident: Identity) -> list[dict]:
    """What the robot's `run --ros2` declares, for its own namespace only
    (adapter.py: publishers, two subscriptions, graph tokens; it never looks
    at the graph, so it gets no graph reading rights)."""
    if ident.ros2_domain is None:
        return []
    n = ident.name
    keys = acl.robot_keys(ident.ros2_domain, ident.ros2_namespaces[0])
    return [
        _rule(f"{n}/ros2-publish", "ingress", ["put"], keys["publish"]),
        _rule(f"{n}/ros2-subscribe", "ingress", ["declare_subscriber"], keys["subscribe"]),
        _rule(f"{n}/ros2-commands", "egress", ["put"], keys["subscribe"]),
        _rule(f"{n}/ros2-graph", "ingress", ["liveliness_token"], keys["tokens"]),
    ]


def build_policy(identities: list[Identity]) -> dict:
    """Zenoh's `access_control` section for these identities; default deny.
    CertError for robots whose prefixes overlap: each robot's rules cover
    its whole <prefix>/**, so the policy would let one serve the other."""
    check_robot_prefixes(identities)
    rules, subjects, policies = [], [], []
    for ident in identities:
        mine = rules_for(ident)
        if not mine:
            continue
        rules += mine
        subjects.append({"id": ident.name, "cert_common_names": [ident.name]})
        policies.append({"id": ident.name, "rules": [r["id"] for r in mine], "subjects": [ident.name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def router_identity(identities: list[Identity], directory: Path) -> Identity:
    for ident in identities:
        if ident.role == "router":
            return ident
    raise CertError(f"{directory}: no router identity (run `mcu-bridge certs issue {directory} router --role router`)")


def secure_config(directory: str | Path) -> tuple[dict, list[Identity]]:
    """The router's TLS settings and access control, as JSON values by Zenoh config key."""
    d = Path(directory)
    identities = load_registry(d)
    me = router_identity(identities, d)
    a = d.resolve()
    tls = {
        "root_ca_certificate": str(a / CA_CERT),
        "listen_certificate": str(a / f"{me.name}.pem"),
        "listen_private_key": str(a / f"{me.name}-key.pem"),
        "enable_mtls": True,
        # A client whose certificate expires is cut off then, not at its next connect.
        "close_link_on_expiration": True,
    }
    for key in ("root_ca_certificate", "listen_certificate", "listen_private_key"):
        try:
            with open(tls[key], "rb") as f:
                f.read(1)
        except OSError as e:
            raise CertError(f"{tls[key]} cannot be read: {e.strerror}") from None
    try:
        policy = build_policy(identities)
    except CertError as e:
        raise CertError(f"{d / REGISTRY}: {e}") from None
    return {"transport/link/tls": tls, "access_control": policy}, identities


_RUST_WHERE = re.compile(r"\s+at /\S+?\.rs:\d+\.?")


def plain_error(e: BaseException) -> str:
    """Zenoh's message without its Rust source location."""
    text = _RUST_WHERE.sub("", str(e)).strip()
    if "Address already in use" in text:
        return "address already in use: is another router or bridge running there?"
    return text or type(e).__name__


def zenohd_config_text(directory, listen: list[str], settings: dict) -> str:
    """The same router as a standalone config file, for zenohd in production."""
    conf = {"mode": "router", "listen": {"endpoints": listen}, "scouting": {"multicast": {"enabled": False}}}
    conf["transport"] = {"link": {"tls": settings["transport/link/tls"]}}
    conf["access_control"] = settings["access_control"]
    head = (
        f"/// Zenoh router with mutual TLS and access control for the fleet registry in {Path(directory).resolve()},\n"
        "/// written by `mcu-bridge router --secure DIR --print-config`: regenerate it after\n"
        "/// every `mcu-bridge certs issue/revoke`, then restart the router.\n"
        "/// Run with `zenohd -c FILE` or `mcu-bridge router --zenoh-config FILE`.\n"
    )
    return head + to_json(conf) + "\n"


def to_json(value) -> str:
    """Indented JSON with lists of plain values on one line: a policy fits a screen."""
    text = json.dumps(value, indent=2)
    return re.sub(r"\[\s+([^\[\]{}]*?)\s+\]", lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",\n")) + "]", text)


def endpoint_problem(endpoint: str) -> str | None:
    """Why Zenoh would refuse this endpoint, said plainly; None if it looks right."""
    proto, sep, rest = endpoint.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    host, colon, port = address.rpartition(":")
    if not sep or proto not in ("tcp", "tls", "udp", "quic", "ws") or not colon or not host:
        return f"endpoint {endpoint!r} must look like tcp/HOST:PORT or tls/HOST:PORT"
    if not port.isdigit() or int(port) > 65535:
        return f"endpoint {endpoint!r}: port {port!r} is not a number from 0 to 65535"
    return None


def _say(msg: str) -> None:
    print(f"{PROG}: {msg}", file=sys.stderr, flush=True)


def run(args) -> int:
    stop = threading.Event()
    # Before the zenoh import, which takes a while: Ctrl-C then is still clean.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    from ..client.settings import bridge_sources

    # Its endpoints and Zenoh config file from the flags, MCU_BRIDGE_* and
    # --config FILE as `run` reads them (a bad source: ConfigError, exit 2 in
    # main()); a router has no prefix and is always in router mode.
    cfg, _ = bridge_sources(args, zenoh=("listen", "connect", "config_file"), only_zenoh=True)
    own_listen = list(cfg.zenoh.listen) if "zenoh.listen" in cfg.explicit else []
    connect = list(cfg.zenoh.connect) if "zenoh.connect" in cfg.explicit else []
    zenoh_file = cfg.zenoh.config_file
    secure = args.secure
    listen = own_listen or [DEFAULT_SECURE_LISTEN if secure else DEFAULT_PLAIN_LISTEN]
    for e in [*listen, *connect]:
        if problem := endpoint_problem(e):
            _say(problem)
            return 2
    settings: dict = {}
    identities: list[Identity] = []
    if secure:
        plain = [e for e in listen if not e.startswith("tls/")]
        if plain:
            _say(f"--secure listens on tls/ endpoints only, not {plain[0]}")
            return 2
        try:
            settings, identities = secure_config(secure)
        except CertError as e:
            _say(str(e))
            return 1
        if args.print_policy:
            print(to_json(settings["access_control"]))
            return 0
        if args.print_config:
            print(zenohd_config_text(secure, listen, settings), end="")
            return 0
    elif args.print_policy or args.print_config:
        _say("--print-policy and --print-config need --secure DIR (without it there is no policy: everyone may do everything)")
        return 2

    import zenoh

    try:
        conf = zenoh.Config.from_file(zenoh_file) if zenoh_file else zenoh.Config()
    except Exception as e:
        _say(f"{zenoh_file}: {plain_error(e)}")
        return 2
    try:
        conf.insert_json5("mode", '"router"')
        if own_listen or not zenoh_file:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        else:
            found = json.loads(conf.get_json("listen/endpoints"))
            listen = found.get("router", []) if isinstance(found, dict) else list(found)
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        conf.insert_json5("scouting/multicast/enabled", "false")
        for key, value in settings.items():
            conf.insert_json5(key, json.dumps(value))
    except Exception as e:
        _say(f"invalid endpoint or setting: {plain_error(e)} (an endpoint looks like tcp/HOST:PORT or tls/HOST:PORT)")
        return 2
    if stop.is_set():
        return 0
    try:
        session = zenoh.open(conf)
    except Exception as e:
        _say(f"cannot start on {' '.join(listen)}: {plain_error(e)}")
        return 1
    try:
        what = (f"config {zenoh_file}" if zenoh_file else "no access control") if not secure else (
            f"mTLS, access control for {len([i for i in identities if i.role != 'router'])} identities from {secure}"
        )
        print(f"{PROG}: listening on {' '.join(listen)} ({what}); Ctrl-C stops", flush=True)
        while not stop.wait(1.0):
            pass
    finally:
        session.close()
    return 0


def add_arguments(p) -> None:
    p.add_argument(
        "--config", metavar="FILE",
        help="a TOML config file (mcu-bridge run's format): its [zenoh] listen, connect and config_file (default: $MCU_BRIDGE_CONFIG)",
    )
    p.add_argument(
        "--listen", action="append", metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default: $MCU_BRIDGE_LISTEN, the config file's, or {DEFAULT_PLAIN_LISTEN}, "
        f"with --secure {DEFAULT_SECURE_LISTEN})",
    )
    p.add_argument(
        "--connect", action="append", metavar="ENDPOINT",
        help="another router to connect to (repeatable; default: $MCU_BRIDGE_CONNECT, the config file's, or none)",
    )
    p.add_argument(
        "--secure", metavar="DIR",
        help="require client certificates from the CA in DIR (mcu-bridge certs) and apply the access-control policy of its registry",
    )
    p.add_argument("--print-policy", action="store_true", help="print the access-control policy (JSON) of --secure DIR and exit")
    p.add_argument("--print-config", action="store_true", help="print the whole router config of --secure DIR (JSON5, for zenohd) and exit")
    p.add_argument(
        "--zenoh-config", metavar="FILE",
        help="start from this Zenoh JSON5 config (mode is always router; a --listen, $MCU_BRIDGE_LISTEN or config file listen replaces its endpoints; default: $MCU_BRIDGE_ZENOH_CONFIG, the config file's)",
    )
