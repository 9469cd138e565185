"""`mcu-bridge router`: a Zenoh router from the eclipse-zenoh package itself,
so a fleet needs no separate zenohd; with `--secure DIR`, TLS with client
certificates required and an access-control policy built from the fleet
registry that `mcu-bridge certs` keeps (not to be confused with router.py,
the CommandRouter inside the bridge).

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

from .certs import ANY_PREFIX, CA_CERT, CertError, Identity, load_registry, unreadable_tls_file

DEFAULT_PLAIN_LISTEN = "tcp/127.0.0.1:7447"
DEFAULT_SECURE_LISTEN = "tls/0.0.0.0:7448"
PROG = "mcu-bridge router"


def _key(prefix: str, rest: str) -> str:
    # "**" + "/**" is not a canonical key expression; "**" alone says it.
    if prefix == ANY_PREFIX and rest == "**":
        return ANY_PREFIX
    return f"{prefix}/{rest}"


def _gets() -> list[str]:
    from .protocol import COMMANDS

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
            # Receive the queries for its prefix (and the subscriber declarations
            # Zenoh sends a publisher so it knows someone listens).
            _rule(f"{n}/receive", "egress", ["query", "declare_subscriber", "declare_liveliness_subscriber"], own),
        ]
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
    return []  # the router itself needs no rule: it is not a remote face


def build_policy(identities: list[Identity]) -> dict:
    """Zenoh's `access_control` section for these identities; default deny."""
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


def secure_config(directory: str | Path, listen: list[str]) -> tuple[dict, list[Identity]]:
    """The router's TLS settings and access control, as JSON values by Zenoh config key."""
    d = Path(directory)
    identities = load_registry(d)
    me = router_identity(identities, d)
    plain = [e for e in listen if not e.startswith("tls/")]
    if plain:
        raise CertError(f"--secure listens on tls/ endpoints only, not {plain[0]}")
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
    return {"transport/link/tls": tls, "access_control": build_policy(identities)}, identities


_RUST_WHERE = re.compile(r"\s+at /\S+?\.rs:\d+\.?")


def plain_error(e: BaseException) -> str:
    """Zenoh's message without its Rust source location."""
    text = _RUST_WHERE.sub("", str(e)).strip()
    if "Address already in use" in text:
        return "address already in use: is another router or bridge running there?"
    return text or type(e).__name__


def _say(msg: str) -> None:
    print(f"{PROG}: {msg}", file=sys.stderr, flush=True)


def run(args) -> int:
    stop = threading.Event()
    # Before the zenoh import, which takes a while: Ctrl-C then is still clean.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    secure = args.secure
    listen = args.listen or [DEFAULT_SECURE_LISTEN if secure else DEFAULT_PLAIN_LISTEN]
    settings: dict = {}
    identities: list[Identity] = []
    if secure:
        try:
            settings, identities = secure_config(secure, listen)
        except CertError as e:
            _say(str(e))
            return 1 if not str(e).startswith("--secure") else 2
        if args.print_policy:
            print(json.dumps(settings["access_control"], indent=2))
            return 0
    elif args.print_policy:
        _say("--print-policy needs --secure DIR (without it there is no policy: everyone may do everything)")
        return 2

    import zenoh

    conf = zenoh.Config()
    try:
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("listen/endpoints", json.dumps(listen))
        conf.insert_json5("connect/endpoints", json.dumps(args.connect or []))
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
        what = "plain TCP, no access control" if not secure else (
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
        "--listen", action="append", metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default {DEFAULT_PLAIN_LISTEN}, with --secure {DEFAULT_SECURE_LISTEN})",
    )
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="another router to connect to (repeatable)")
    p.add_argument(
        "--secure", metavar="DIR",
        help="require client certificates from the CA in DIR (mcu-bridge certs) and apply the access-control policy of its registry",
    )
    p.add_argument("--print-policy", action="store_true", help="print the access-control policy (JSON) of --secure DIR and exit")
