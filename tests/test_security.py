"""Issue 16, as real processes with real TLS on loopback: a fleet made with
`mcu-bridge certs`, `mcu-bridge router --secure`, a bridge on the simulator
with its robot identity, and the CLI with each identity's config.

Each refusal is checked beside the same thing allowed, so a test cannot
pass because nothing works at all.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from harness import free_port, truth, unique_prefix

from mcu_bridge.common import session
from mcu_bridge.fleet import certs

ROOT = Path(__file__).resolve().parent.parent
MCU_BRIDGE = [sys.executable, "-m", "mcu_bridge"]

#: The TLS fleet below is module-scoped: the tests on it share one worker
#: (conftest.py groups them), the module's others run anywhere.


# --- processes ---------------------------------------------------------------------


def cli(*args: str, timeout: float = 60.0, cwd: Path = ROOT, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*MCU_BRIDGE, *args], capture_output=True, text=True, timeout=timeout, cwd=cwd, env={**os.environ, **(env or {})}
    )


class Proc:
    """A long-running child; output goes to files (a full pipe would stall it)."""

    def __init__(self, name: str, args: list[str], logdir: Path, cwd: Path = ROOT, env: dict | None = None) -> None:
        self.out = logdir / f"{name}.out"
        self.err = logdir / f"{name}.err"
        with open(self.out, "wb") as o, open(self.err, "wb") as e:
            self.proc = subprocess.Popen([*MCU_BRIDGE, *args], stdout=o, stderr=e, cwd=cwd, env={**os.environ, **(env or {})})

    def text(self) -> str:
        return self.out.read_text() + self.err.read_text()

    def wait_for_output(self, pattern: str, timeout: float = 20.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            text = self.text()
            if re.search(pattern, text):
                return text
            assert self.proc.poll() is None, f"exited {self.proc.returncode}: {text[-2000:]}"
            time.sleep(0.05)
        raise AssertionError(f"no {pattern!r} within {timeout} s: {self.text()[-2000:]}")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, sig)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.kill(self.proc.pid, signal.SIGKILL)
            return self.proc.wait()


def open_as(config_file: Path) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_file(str(config_file)))


def replies(session: zenoh.Session, selector: str, payload: bytes | None = None, timeout: float = 3.0) -> list:
    # Every matching queryable is asked and every reply kept (by default Zenoh
    # keeps one reply per key), so an impostor's answer would show.
    kw = {"timeout": timeout, "target": zenoh.QueryTarget.ALL, "consolidation": zenoh.ConsolidationMode.NONE}
    if payload is not None:
        kw["payload"] = payload
    return list(session.get(selector, **kw))  # ends when Zenoh finalizes the query


def ok_bodies(rs: list) -> list[dict]:
    return [json.loads(r.ok.payload.to_bytes()) for r in rs if r.ok is not None]


def write_config(path: Path, endpoint: str, tls: dict | None) -> Path:
    conf = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
    }
    if tls is not None:
        conf["transport"] = {"link": {"tls": tls}}
    path.write_text(json.dumps(conf))
    return path


def until(check, timeout: float = 10.0, what: str = "condition"):
    """Repeat `check` (which may block, e.g. on a query) until it is truthy:
    declarations travel to the router on their own, so a query sent right
    after one may not reach it yet."""
    deadline = time.monotonic() + timeout
    while True:
        result = truth(check())
        if result:
            return result
        assert time.monotonic() < deadline, f"no {what} within {timeout} s"
        time.sleep(0.05)


class Queryable:
    """A queryable declared under some identity; counts the queries it gets."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.count = 0
        self._lock = threading.Lock()

        def on_query(q: zenoh.Query) -> None:
            with self._lock:
                self.count += 1
            q.reply(q.key_expr, json.dumps({"impostor": True}))

        self.q = session.declare_queryable(key, on_query)


# --- the fleet --------------------------------------------------------------------


class Fleet:
    def __init__(self, base: Path) -> None:
        self.dir = base / "fleet"
        self.logs = base
        self.port = free_port()
        self.endpoint = f"tls/127.0.0.1:{self.port}"
        self.p1 = unique_prefix("sec1")
        self.p2 = unique_prefix("sec2")
        self.procs: list[Proc] = []
        self.sessions: list[zenoh.Session] = []

    def conf(self, name: str) -> Path:
        return self.dir / f"{name}.json5"

    def session(self, name: str | Path) -> zenoh.Session:
        s = open_as(name if isinstance(name, Path) else self.conf(name))
        self.sessions.append(s)
        return s

    def spawn(self, name: str, *args: str) -> Proc:
        p = Proc(name, list(args), self.logs)
        self.procs.append(p)
        return p

    def close(self) -> None:
        """Sessions first, then the processes, newest first (the router
        last); each must exit 0 on its SIGTERM."""
        for s in self.sessions:
            s.close()
        codes = {p.err.name: p.stop() for p in reversed(self.procs)}
        for p in self.procs:
            assert codes[p.err.name] == 0, f"{p.err.name}: exit code {codes[p.err.name]}: {p.text()[-2000:]}"

    def bridge_status(self, prefix: str | None = None) -> dict:
        bodies = ok_bodies(replies(self.alice, f"{prefix or self.p1}/status"))
        assert len(bodies) == 1, bodies
        return bodies[0]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    f = Fleet(tmp_path_factory.mktemp("security"))
    d = str(f.dir)
    steps = [
        ("init", d),
        ("issue", d, "router", "--role", "router"),
        ("issue", d, "robot1", "--role", "robot", "--prefix", f.p1, "--connect", f.endpoint),
        ("issue", d, "robot2", "--role", "robot", "--prefix", f.p2, "--connect", f.endpoint),
        ("issue", d, "alice", "--role", "controller", "--connect", f.endpoint),
        ("issue", d, "mon", "--role", "monitor", "--connect", f.endpoint),
    ]
    for step in steps:
        r = cli("certs", *step)
        assert r.returncode == 0, (step, r.stderr)
    try:
        f.router = f.spawn("router", "router", "--secure", d, "--listen", f.endpoint)
        f.router.wait_for_output(r"listening on tls/127\.0\.0\.1")
        f.bridge = f.spawn("bridge", "run", "--simulate", "--prefix", f.p1, "--zenoh-config", str(f.conf("robot1")))
        f.alice = f.session("alice")
        deadline = time.monotonic() + 30
        while True:  # the bridge is up once its status, through the router, says connected
            bodies = ok_bodies(replies(f.alice, f"{f.p1}/status", timeout=1.0))
            if bodies and bodies[0]["state"] == "connected" and bodies[0]["last_frame_age_s"] is not None:
                break
            assert f.bridge.proc.poll() is None, f.bridge.text()
            assert time.monotonic() < deadline, f.bridge.text()
            time.sleep(0.1)
        yield f
    finally:
        f.close()


# --- certs init / issue ------------------------------------------------------------


def test_certs_files_modes_extensions_and_registry(fleet):
    d = fleet.dir
    for key in ("ca-key.pem", "router-key.pem", "robot1-key.pem", "alice-key.pem", "mon-key.pem"):
        assert stat.S_IMODE((d / key).stat().st_mode) == 0o600, key
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name, eku, san in (
        ("robot1", {ExtendedKeyUsageOID.CLIENT_AUTH}, None),
        ("alice", {ExtendedKeyUsageOID.CLIENT_AUTH}, None),
        ("router", {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}, {"localhost", "127.0.0.1"}),
    ):
        cert = x509.load_pem_x509_certificate((d / f"{name}.pem").read_bytes())
        assert cert.version == x509.Version.v3
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert cert.issuer == ca.subject
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        assert cert.extensions.get_extension_for_class(x509.KeyUsage).value.digital_signature
        assert set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == eku
        if san is not None:
            names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            assert {str(n.value) for n in names} == san
    registry = {i.name: (i.role, i.prefixes) for i in certs.load_registry(d)}
    assert registry == {
        "router": ("router", []),
        "robot1": ("robot", [fleet.p1]),
        "robot2": ("robot", [fleet.p2]),
        "alice": ("controller", ["**"]),
        "mon": ("monitor", ["**"]),
    }
    conf = zenoh.Config.from_file(str(d / "alice.json5"))  # a complete config, as Zenoh reads it
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == [fleet.endpoint]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")) == str((d / "alice.pem").resolve())


def test_certs_refuse_to_overwrite(fleet, tmp_path):
    before = (fleet.dir / "ca-key.pem").read_bytes()
    r = cli("certs", "init", str(fleet.dir))
    assert r.returncode == 1 and "refusing to overwrite" in r.stderr and len(r.stderr.splitlines()) == 1
    assert (fleet.dir / "ca-key.pem").read_bytes() == before
    r = cli("certs", "issue", str(fleet.dir), "alice", "--role", "controller")
    assert r.returncode == 1 and "already issued" in r.stderr
    r = cli("certs", "issue", str(fleet.dir), "robot3", "--role", "robot", "--prefix", fleet.p1)
    assert r.returncode == 1 and "already served by robot robot1" in r.stderr
    r = cli("certs", "issue", str(fleet.dir), "router2", "--role", "router")
    assert r.returncode == 1 and "one per directory" in r.stderr


@pytest.mark.parametrize(("a", "b", "overlap"), [
    ("site", "site", True),
    ("site", "site/r1", True),
    ("site/r1", "site", True),
    ("site", "site/r1/deep", True),
    ("site", "site2", False),
    ("site/r1", "site/r10", False),
    ("site/r1", "site/r2", False),
    ("a/site", "site", False),
])
def test_robot_prefixes_overlap_chunk_by_chunk(a, b, overlap):
    assert certs.prefixes_overlap(a, b) is overlap


def test_certs_refuse_robot_prefixes_overlapping_another_robots(tmp_path):
    """A robot may serve all of <prefix>/**: one at `site` could answer the
    commands of one at `site/r1` and publish its telemetry."""
    d = tmp_path / "fleet"
    certs.init(d)
    certs.issue(d, "sitebot", "robot", prefixes=["site"])
    certs.issue(d, "r2", "robot", prefixes=["zone/r2"])
    before = (d / "fleet.json").read_bytes()
    for name, prefix, message in (
        ("r1", "site/r1", "prefix 'site/r1' lies inside robot sitebot's prefix 'site'"),
        ("deep", "site/r1/x", "prefix 'site/r1/x' lies inside robot sitebot's prefix 'site'"),
        ("zonebot", "zone", "prefix 'zone' contains robot r2's prefix 'zone/r2'"),
    ):
        r = cli("certs", "issue", str(d), name, "--role", "robot", "--prefix", prefix)
        assert r.returncode == 1 and message in r.stderr and len(r.stderr.splitlines()) == 1, r.stderr
        assert not (d / f"{name}.pem").exists() and not (d / f"{name}-key.pem").exists()
        assert (d / "fleet.json").read_bytes() == before
    # Nor may a rotation move a robot into another's prefix.
    r = cli("certs", "issue", str(d), "r2", "--role", "robot", "--prefix", "site/r2", "--replace")
    assert r.returncode == 1 and "lies inside robot sitebot's prefix 'site'" in r.stderr, r.stderr
    assert (d / "fleet.json").read_bytes() == before
    # A sibling whose name merely starts the same is its own prefix; a rotation keeps its own.
    r = cli("certs", "issue", str(d), "site2bot", "--role", "robot", "--prefix", "site2")
    assert r.returncode == 0, r.stderr
    r = cli("certs", "issue", str(d), "sitebot", "--role", "robot", "--replace")
    assert r.returncode == 0, r.stderr
    assert {i.name: i.prefixes for i in certs.load_registry(d)} == {
        "sitebot": ["site"], "r2": ["zone/r2"], "site2bot": ["site2"],
    }


def test_secure_router_refuses_a_registry_with_overlapping_robots(tmp_path):
    """A registry written before `issue` refused overlapping robots: the
    router does not build a policy in which one robot may serve another."""
    d = tmp_path / "fleet"
    certs.init(d)
    certs.issue(d, "router", "router")
    certs.issue(d, "sitebot", "robot", prefixes=["site"])
    certs.issue(d, "r1", "robot", prefixes=["elsewhere/r1"])
    r = cli("router", "--secure", str(d), "--print-policy")
    assert r.returncode == 0, r.stderr  # the control: the same registry without the overlap
    data = json.loads((d / "fleet.json").read_text())
    for entry in data["identities"]:
        if entry["name"] == "r1":
            entry["prefixes"] = ["site/r1"]
    (d / "fleet.json").write_text(json.dumps(data))
    ep = f"tls/127.0.0.1:{free_port()}"
    for args in (["--print-policy"], ["--print-config"], ["--listen", ep]):
        r = cli("router", "--secure", str(d), *args, timeout=30)
        assert r.returncode == 1 and r.stdout == "", (args, r.stdout, r.stderr)
        assert r.stderr.startswith(f"mcu-bridge router: {d / 'fleet.json'}: robots sitebot and r1: "), r.stderr
        assert "prefix 'site/r1' lies inside robot sitebot's prefix 'site'" in r.stderr and r.stderr.count("\n") == 1


# --- what each role can do ----------------------------------------------------------


def test_controller_call_drives_the_simulator(fleet):
    seen = []
    sub = fleet.alice.declare_subscriber(f"{fleet.p1}/data", lambda s: seen.append(json.loads(s.payload.to_bytes())))
    try:
        r = cli("call", "motor", "motor=1", "velocity=1.5", "--prefix", fleet.p1, "--zenoh-config", str(fleet.conf("alice")))
        assert r.returncode == 0, r.stdout + r.stderr
        assert json.loads(r.stdout) == {"ok": True}
        deadline = time.monotonic() + 5
        # The MCU got it: its own telemetry shows the new target (until the watchdog stops it).
        while not any(d["motors_target_velocity"][1] == 1.5 for d in list(seen)):
            assert time.monotonic() < deadline, seen[-1:]
            time.sleep(0.02)
    finally:
        sub.undeclare()
    assert fleet.bridge_status()["commands_ok"].get("motor", 0) >= 1


def test_monitor_status_watch_and_gets_work(fleet):
    mon = str(fleet.conf("mon"))
    r = cli("status", "--prefix", fleet.p1, "--zenoh-config", mon)
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.loads(r.stdout)["state"] == "connected"
    r = cli("watch", "data", "--count", "2", "--json", "--prefix", fleet.p1, "--zenoh-config", mon)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(lines) == 2 and all("battery1" in x["value"] for x in lines), lines
    r = cli("call", "get_serial_number", "--prefix", fleet.p1, "--zenoh-config", mon)
    assert r.returncode == 0, r.stdout + r.stderr
    assert len(json.loads(r.stdout)["serial_number"]) == 24


@pytest.mark.parametrize(
    "command",
    [
        ["motor", "motor=1", "velocity=1.0"],
        ["inverse_kinematics", "x=0.2", "y=0", "rotation=0"],
        ["software_emergency_stop", "enabled=true"],
        ["set_pid", "motor=0", "level=0", "p=2", "i=0", "d=0"],
    ],
)
def test_monitor_cannot_move_or_configure(fleet, command):
    before = fleet.bridge_status()
    r = cli("call", *command, "--prefix", fleet.p1, "--zenoh-config", str(fleet.conf("mon")), "--timeout", "2")
    assert r.returncode != 0, r.stdout
    assert json.loads(r.stdout)["error"] == "no_reply"
    # The same command with the controller's identity reaches the bridge:
    # the counters below would have moved for the monitor's, had it got through.
    after = fleet.bridge_status()
    name = command[0]
    for field in ("commands_ok", "commands_failed"):
        assert after[field].get(name, 0) == before[field].get(name, 0), (field, before[field], after[field])
    assert after["invalid_requests"] == before["invalid_requests"]


def test_monitor_wildcard_query_gets_no_command_replies(fleet):
    mon = fleet.session("mon")
    assert replies(mon, f"{fleet.p1}/cmd/*") == []
    assert replies(mon, f"{fleet.p1}/cmd/**") == []
    assert len(ok_bodies(replies(mon, f"{fleet.p1}/cmd/get_pid"))) == 1  # allowed: a get


def test_monitor_cannot_serve_the_robots_prefix(fleet):
    """An impostor on the robot's prefix with the monitor's certificate gets
    no queries; the same queryable with the robot's certificate does."""
    mon = fleet.session("mon")
    impostor = Queryable(mon, f"{fleet.p1}/cmd/**")
    rightful = Queryable(fleet.session("robot1"), f"{fleet.p1}/cmd/**")
    try:
        # The control: such a queryable is reached, once its declaration is in.
        until(lambda: replies(fleet.alice, f"{fleet.p1}/cmd/get_pid") and rightful.count, what="rightful queryable")
        replies(mon, f"{fleet.p1}/status")  # a round trip on the monitor's link, after its declaration
        bodies = ok_bodies(replies(fleet.alice, f"{fleet.p1}/cmd/get_serial_number"))
        assert {"impostor": True} in bodies and any("serial_number" in b for b in bodies)
        assert len(bodies) == 2  # the bridge and the rightful one, nothing from the monitor
        assert impostor.count == 0
    finally:
        impostor.q.undeclare()
        rightful.q.undeclare()


def test_second_robot_cannot_serve_the_first_robots_prefix(fleet):
    real_device = fleet.bridge_status()["device"]
    # A whole bridge with robot2's identity on robot1's prefix.
    impostor = fleet.spawn("impostor", "run", "--simulate", "--prefix", fleet.p1, "--zenoh-config", str(fleet.conf("robot2")))
    own = Queryable(fleet.session("robot2"), f"{fleet.p2}/cmd/**")  # robot2 on its own prefix
    statuses = []
    sub = fleet.alice.declare_subscriber(f"{fleet.p1}/status", lambda s: statuses.append(json.loads(s.payload.to_bytes())))
    try:
        impostor.wait_for_output("serial link up")
        # The bridge publishes its status every second: wait for three from
        # the real one after the impostor is up; none may be the impostor's.
        start = len(statuses)
        deadline = time.monotonic() + 10
        while len(statuses) - start < 3:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert {s["device"] for s in statuses} == {real_device}
        assert [b["device"] for b in ok_bodies(replies(fleet.alice, f"{fleet.p1}/status"))] == [real_device]
        assert impostor.proc.poll() is None, impostor.text()  # it ran all along, unheard
        until(lambda: ok_bodies(replies(fleet.alice, f"{fleet.p2}/cmd/get_pid")), what="robot2 on its own prefix")
        assert own.count >= 1
    finally:
        sub.undeclare()
        own.q.undeclare()
        code = impostor.stop()
    assert code == 0, impostor.text()[-2000:]


# --- who cannot connect -----------------------------------------------------------


def _other_ca_identity(tmp_path: Path) -> Path:
    other = tmp_path / "other"
    certs.init(other)
    certs.issue(other, "alice", "controller")  # same name, other CA
    return other


def test_clients_without_a_valid_certificate_cannot_connect(fleet, tmp_path):
    d = fleet.dir.resolve()
    other = _other_ca_identity(tmp_path).resolve()
    past = dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=10)
    certs.issue(fleet.dir, "expired", "controller", connect=fleet.endpoint, days=1, not_before=past)
    ca = str(d / "ca.pem")
    mtls = {"root_ca_certificate": ca, "enable_mtls": True, "verify_name_on_connect": True}
    cases = {
        "no certificate": write_config(tmp_path / "none.json5", fleet.endpoint, {"root_ca_certificate": ca}),
        "other CA": write_config(tmp_path / "other.json5", fleet.endpoint, mtls | {
            "connect_certificate": str(other / "alice.pem"), "connect_private_key": str(other / "alice-key.pem"),
        }),
        "expired": fleet.conf("expired"),
        "plain tcp": write_config(tmp_path / "tcp.json5", f"tcp/127.0.0.1:{fleet.port}", None),
    }
    for what, conf in cases.items():
        r = cli("status", "--prefix", fleet.p1, "--zenoh-config", str(conf), "--timeout", "2")
        assert r.returncode != 0, (what, r.stdout)
        assert "connected" not in r.stdout, what
        with pytest.raises(zenoh.ZError):
            open_as(conf).close()
    # The control: the controller's own config, through the same code path, works.
    r = cli("status", "--prefix", fleet.p1, "--zenoh-config", str(fleet.conf("alice")), "--timeout", "2")
    assert r.returncode == 0 and json.loads(r.stdout)["state"] == "connected"


# --- revocation, the policy, the bridge's refusal ---------------------------------------


def test_print_policy_and_revoked_identity_is_denied(fleet, tmp_path):
    """A name removed from the registry is denied at the next router start,
    although its certificate still verifies."""
    import shutil

    d = tmp_path / "fleet"
    shutil.copytree(fleet.dir, d)
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    p9 = unique_prefix("sec9")
    p8 = unique_prefix("sec8")
    for name, role, extra in (
        ("bob", "controller", []),
        ("carol", "controller", []),
        ("dave", "controller", ["--prefix", p8]),  # may command robot8 only
        ("robot9", "robot", ["--prefix", p9]),
    ):
        assert cli("certs", "issue", str(d), name, "--role", role, "--connect", ep, *extra).returncode == 0
    r = cli("certs", "revoke", str(d), "carol")
    assert r.returncode == 0, r.stderr
    r = cli("router", "--secure", str(d), "--print-policy")
    assert r.returncode == 0, r.stderr
    policy = json.loads(r.stdout)
    assert policy["default_permission"] == "deny"
    subjects = {s["id"]: s["cert_common_names"] for s in policy["subjects"]}
    assert subjects["bob"] == ["bob"] and "carol" not in subjects and "router" not in subjects
    rules = {r["id"]: r for r in policy["rules"]}
    assert rules["dave/command"]["key_exprs"] == [f"{p8}/cmd/**"] and rules["bob/command"]["key_exprs"] == ["**/cmd/**"]

    router = Proc("router-revoke", ["router", "--secure", str(d), "--listen", ep], tmp_path)
    sessions = []
    try:
        router.wait_for_output("listening on")
        robot = open_as(d / "robot9.json5")
        sessions.append(robot)
        served = Queryable(robot, f"{p9}/status")
        commands = Queryable(robot, f"{p9}/cmd/**")
        bob, carol, dave = (open_as(d / f"{n}.json5") for n in ("bob", "carol", "dave"))  # all still connect
        sessions += [bob, carol, dave]
        until(lambda: ok_bodies(replies(bob, f"{p9}/status")), what="bob's reply")
        until(lambda: ok_bodies(replies(bob, f"{p9}/cmd/get_pid")), what="bob's command")
        count, cmds = served.count, commands.count
        assert replies(carol, f"{p9}/status") == []
        assert replies(carol, f"{p9}/cmd/get_pid") == []
        assert served.count == count
        # A controller issued for robot8 only reads robot9's status but cannot command it.
        assert len(ok_bodies(replies(dave, f"{p9}/status"))) == 1
        assert replies(dave, f"{p9}/cmd/get_pid") == []
        assert commands.count == cmds
    finally:
        for s in sessions:
            s.close()
        assert router.stop(signal.SIGINT) == 0
        assert "Traceback" not in router.text()


def test_bridge_refuses_an_unreadable_tls_key_in_one_line(fleet, tmp_path):
    conf = json.loads(json.dumps({
        "mode": "client",
        "connect": {"endpoints": [fleet.endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {
            "root_ca_certificate": str(fleet.dir.resolve() / "ca.pem"),
            "connect_certificate": str(fleet.dir.resolve() / "robot1.pem"),
            "connect_private_key": str(tmp_path / "gone-key.pem"),
            "enable_mtls": True,
        }}},
    }))
    path = tmp_path / "robot.json5"
    path.write_text(json.dumps(conf))
    r = cli("run", "--simulate", "--prefix", unique_prefix("sec"), "--zenoh-config", str(path), timeout=30)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert str(tmp_path / "gone-key.pem") in lines[0] and ".rs" not in lines[0]
    # The client commands say the same, instead of "cannot reach the bridge".
    r = cli("status", "--prefix", unique_prefix("sec"), "--zenoh-config", str(path), "--timeout", "1")
    assert r.returncode == 2 and r.stderr.strip() == lines[0], r.stderr


# --- the plain router (issue 14) ---------------------------------------------------------


def test_plain_router_serves_a_fleet_and_stops_cleanly_on_ctrl_c(tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = Proc("router-plain", ["router", "--listen", ep], tmp_path)
    try:
        router.wait_for_output(f"listening on {ep}")
        prefix = unique_prefix("plain")
        conf = write_config(tmp_path / "c.json5", ep, None)
        a, b = open_as(conf), open_as(conf)  # two clients meet through the router
        try:
            q = Queryable(a, f"{prefix}/status")
            until(lambda: ok_bodies(replies(b, f"{prefix}/status")) == [{"impostor": True}], what="reply through the router")
            assert q.count >= 1
        finally:
            a.close()
            b.close()
        bad = cli("router", "--listen", "tcp/127.0.0.1:notaport")
        assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "notaport" in bad.stderr
        busy = cli("router", "--listen", ep, timeout=30)
        assert busy.returncode == 1
        assert busy.stderr.count("\n") == 1 and "already in use" in busy.stderr and ".rs" not in busy.stderr
    finally:
        code = router.stop(signal.SIGINT)
    assert code == 0
    assert "Traceback" not in router.text()


def test_router_takes_its_endpoints_from_config_file_and_environment(tmp_path):
    """`router --config FILE` listens on the file's `[zenoh] listen`; a second
    router whose MCU_BRIDGE_LISTEN overrides the same file (else it would take
    the first one's port) connects to the first by MCU_BRIDGE_CONNECT: a
    client of each meets the other through the two."""
    ep1, ep2 = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    toml = tmp_path / "router.toml"
    # A robot's file: what is not a router's (a prefix no bridge may have, a
    # range no bridge takes, its mode) is none of the router's business.
    toml.write_text(f'prefix = "fleet/*"\nmotion_timeout = -5.0\n[zenoh]\nmode = "client"\nlisten = ["{ep1}"]\n')
    first = Proc("router-file", ["router", "--config", str(toml)], tmp_path)
    second = None
    try:
        first.wait_for_output(f"listening on {ep1} ")
        env = {"MCU_BRIDGE_CONFIG": str(toml), "MCU_BRIDGE_LISTEN": ep2, "MCU_BRIDGE_CONNECT": ep1, "MCU_BRIDGE_PREFIX": "a/*",
               "MCU_BRIDGE_MODE": "bogus", "MCU_BRIDGE_MOTION_TIMEOUT": "abc"}
        second = Proc("router-env", ["router"], tmp_path, env=env)
        second.wait_for_output(f"listening on {ep2} ")
        prefix = unique_prefix("routed")
        a = open_as(write_config(tmp_path / "a.json5", ep1, None))
        b = open_as(write_config(tmp_path / "b.json5", ep2, None))
        try:
            Queryable(a, f"{prefix}/status")
            until(lambda: ok_bodies(replies(b, f"{prefix}/status")) == [{"impostor": True}], what="a reply across the two routers")
        finally:
            a.close()
            b.close()
    finally:
        codes = [p.stop(signal.SIGINT) for p in (second, first) if p is not None]
    assert codes == [0, 0], (first.text(), second and second.text())


def test_router_config_errors_are_one_line(tmp_path):
    # A --listen of its own where the case allows one: a build that skipped the
    # check would not take the default port of this machine's bridge.
    free = ["--listen", f"tcp/127.0.0.1:{free_port()}"]
    missing = tmp_path / "missing.toml"
    r = cli("router", "--config", str(missing), *free, timeout=30)
    assert r.returncode == 2 and r.stderr == f"mcu-bridge: cannot read config file {missing}: No such file or directory\n", r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[zenoh]\nlisten = tcp/127.0.0.1:7447\n")
    r = cli("router", *free, env={"MCU_BRIDGE_CONFIG": str(bad)}, timeout=30)
    assert r.returncode == 2 and r.stderr.startswith(f"mcu-bridge: {bad}: not valid TOML") and r.stderr.count("\n") == 1, r.stderr
    bad.write_text('[zenoh]\nlisten = ["tcp/127.0.0.1:notaport"]\n')
    r = cli("router", "--config", str(bad), timeout=30)
    assert r.returncode == 2 and "'tcp/127.0.0.1:notaport'" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    r = cli("router", *free, env={"MCU_BRIDGE_ZENOH_CONFIG": str(tmp_path / "missing.json5")}, timeout=30)
    assert r.returncode == 2 and "missing.json5" in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_monitor_sees_the_fleet_through_wildcards(fleet):
    """`status --prefix '*'`-style queries and `watch --prefix '*'`-style
    subscriptions reach the robots through the policy."""
    mon = fleet.session("mon")
    fleet_wide = fleet.p1.rsplit("/", 1)[0] + "/*"
    assert [b["prefix"] for b in ok_bodies(replies(mon, f"{fleet_wide}/status"))] == [fleet.p1]
    seen = threading.Event()
    sub = mon.declare_subscriber(f"{fleet_wide}/data", lambda s: seen.set())
    try:
        assert seen.wait(10)
    finally:
        sub.undeclare()


# --- config/zenoh-router-secure.json5 -------------------------------------------------

SECURE_EXAMPLE = ROOT / "config" / "zenoh-router-secure.json5"
EXAMPLE_DIR = "/etc/zenoh/fleet"


def _example_fleet(d: Path, endpoint: str) -> None:
    # The fleet config/zenoh-router-secure.json5 is written for (docs/security.md).
    assert cli("certs", "init", str(d)).returncode == 0
    for name, role in (("router", "router"), ("robot1", "robot"), ("operator", "controller"), ("dashboard", "monitor")):
        r = cli("certs", "issue", str(d), name, "--role", role, "--connect", endpoint)
        assert r.returncode == 0, r.stderr


def test_secure_example_is_what_print_config_writes_and_it_runs(tmp_path):
    d = (tmp_path / "fleet").resolve()
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    _example_fleet(d, ep)
    r = cli("router", "--secure", str(d), "--print-config")
    assert r.returncode == 0, r.stderr
    assert r.stdout.replace(str(d), EXAMPLE_DIR) == SECURE_EXAMPLE.read_text(), (
        "config/zenoh-router-secure.json5 is stale: regenerate it with "
        "`mcu-bridge router --secure DIR --print-config` for the fleet in _example_fleet"
    )
    # Run the committed file itself, pointed at this fleet's files.
    conf = tmp_path / "router.json5"
    conf.write_text(SECURE_EXAMPLE.read_text().replace(EXAMPLE_DIR, str(d)))
    router = Proc("router-example", ["router", "--zenoh-config", str(conf), "--listen", ep], tmp_path)
    sessions = []
    try:
        router.wait_for_output("listening on")
        robot, operator, dashboard = (open_as(d / f"{n}.json5") for n in ("robot1", "operator", "dashboard"))
        sessions += [robot, operator, dashboard]
        cmd = Queryable(robot, "robot1/cmd/**")
        status = Queryable(robot, "robot1/status")
        until(lambda: ok_bodies(replies(operator, "robot1/cmd/motor")), what="the operator's command")
        until(lambda: ok_bodies(replies(dashboard, "robot1/status")), what="the dashboard's status")
        before = cmd.count
        assert replies(dashboard, "robot1/cmd/motor") == []
        assert ok_bodies(replies(dashboard, "robot1/cmd/get_pid")) == [{"impostor": True}]
        assert cmd.count == before + 1 and status.count >= 1
    finally:
        for s in sessions:
            s.close()
        code = router.stop(signal.SIGINT)
    assert code == 0 and "Traceback" not in router.text(), router.text()[-2000:]


def test_controller_and_monitor_cannot_publish_or_serve(fleet):
    got = []
    # A session of its own: a put would reach a subscriber of the same session locally.
    watcher = fleet.session("alice")
    sub = watcher.declare_subscriber(f"{fleet.p1}/fake", lambda s: got.append(s.payload.to_bytes()))
    mon = fleet.session("mon")
    alice_q = Queryable(fleet.alice, f"{fleet.p1}/cmd/**")
    rightful = Queryable(fleet.session("robot1"), f"{fleet.p1}/cmd/**")
    robot = fleet.session("robot1")
    try:
        # The control: the robot's own publication on its prefix arrives.
        until(lambda: (robot.put(f"{fleet.p1}/fake", b"robot"), b"robot" in got)[1], what="the robot's put")
        mon.put(f"{fleet.p1}/fake", b"monitor")
        fleet.alice.put(f"{fleet.p1}/fake", b"controller")
        # The monitor's get (alice's own would be answered by her local queryable).
        until(lambda: replies(mon, f"{fleet.p1}/cmd/get_pid") and rightful.count, what="rightful queryable")
        robot.put(f"{fleet.p1}/fake", b"robot-again")  # sent after the others on their own links...
        until(lambda: b"robot-again" in got, what="the robot's second put")
        replies(mon, f"{fleet.p1}/status")  # ...and a round trip on the monitor's link too
        assert b"monitor" not in got and b"controller" not in got
        assert alice_q.count == 0
    finally:
        sub.undeclare()
        alice_q.q.undeclare()
        rightful.q.undeclare()


def test_expiring_certificate_is_cut_off_when_it_expires(fleet, tmp_path):
    import shutil

    d = tmp_path / "fleet"
    shutil.copytree(fleet.dir, d)
    ep = f"tls/127.0.0.1:{free_port()}"
    p9 = unique_prefix("sec9")
    certs.issue(d, "robot9", "robot", prefixes=[p9], connect=ep)
    lifetime = 10.0
    start = dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=1) + dt.timedelta(seconds=lifetime)
    certs.issue(d, "shortlived", "monitor", connect=ep, days=1, not_before=start)
    expires = time.monotonic() + lifetime
    router = Proc("router-expiry", ["router", "--secure", str(d), "--listen", ep], tmp_path)
    sessions = []
    try:
        router.wait_for_output("listening on")
        robot, mon = open_as(d / "robot9.json5"), open_as(d / "shortlived.json5")
        sessions += [robot, mon]
        served = Queryable(robot, f"{p9}/status")
        until(lambda: ok_bodies(replies(mon, f"{p9}/status", timeout=1.0)), what="a reply before expiry")
        assert time.monotonic() < expires
        # Then, once the certificate expires, the router closes its link.
        until(lambda: time.monotonic() > expires and not replies(mon, f"{p9}/status", timeout=1.0),
              timeout=lifetime + 20, what="the link closed after expiry")
        assert served.count >= 1
    finally:
        for s in sessions:
            s.close()
        code = router.stop(signal.SIGINT)
    assert code == 0, router.text()[-2000:]


# --- the recipe of docs/security.md, as written ----------------------------------------

SECURITY_DOC = ROOT / "docs" / "security.md"


def _recipe(marker: str) -> list[list[str]]:
    """The `mcu-bridge` lines of the block between <!-- recipe:MARKER --> and
    <!-- /recipe:MARKER -->, comments dropped, as argv (without the program)."""
    import shlex

    text = SECURITY_DOC.read_text()
    m = re.search(rf"<!-- recipe:{marker} -->\n```bash\n(.*?)```\n<!-- /recipe:{marker} -->", text, re.S)
    assert m, f"no recipe:{marker} block in {SECURITY_DOC.name}"
    lines = [re.sub(r"\s+#.*$", "", ln).strip() for ln in m.group(1).splitlines()]
    return [shlex.split(ln)[1:] for ln in lines if ln.startswith("mcu-bridge ")]


def _is_daemon(argv: list[str]) -> bool:
    """The lines that run until Ctrl-C: the router (not its --print-*) and the bridge."""
    return argv[0] == "run" or (argv[:2] == ["router", "--secure"] and not any(a.startswith("--print-") for a in argv))


def test_security_recipe_on_one_machine_runs_as_written(tmp_path):
    """Every line of the one-machine recipe, as real processes on loopback:
    only the port changes (7448 may be taken on a shared machine)."""
    port = free_port()
    recipe = _recipe("one-machine")
    assert [a[0] for a in recipe[:2]] == ["certs", "certs"] and sum(map(_is_daemon, recipe)) == 2
    assert "router.local" not in json.dumps(recipe) and any("--simulate" in a for a in recipe if a[0] == "run")
    assert all(a.endswith(":7448") for argv in recipe for a in argv if a.startswith("tls/"))
    lines = [[a.replace(":7448", f":{port}") for a in argv] for argv in recipe]
    status = next(a for a in lines if a[0] == "status")
    procs: list[Proc] = []
    try:
        for n, argv in enumerate(lines):
            if _is_daemon(argv):
                p = Proc(f"recipe-{n}", argv, tmp_path, cwd=tmp_path)
                procs.append(p)
                if argv[0] == "router":
                    p.wait_for_output("listening on")
                else:
                    p.wait_for_output("serial link up")
                    # Up once the recipe's own status line (the monitor's) gets an answer.
                    until(lambda: cli(*status, "--timeout", "1", cwd=tmp_path).returncode == 0, timeout=30, what="the bridge")
                continue
            r = cli(*argv, cwd=tmp_path)
            assert r.returncode == 0, (argv, r.stdout, r.stderr)
            assert r.stdout.strip(), argv
            if argv[0] == "call":
                assert json.loads(r.stdout) == {"ok": True}
            if argv[0] == "watch":
                assert len(r.stdout.splitlines()) == 2 and all('"transform"' in x for x in r.stdout.splitlines())
            if argv[0] == "status":
                body = json.loads(r.stdout)
                assert body["state"] == "connected" and body["prefix"] == "robot1"
            if argv[:3] == ["router", "--secure", "fleet"]:
                assert json.loads(r.stdout)["rules"]  # --print-policy
        # The page's "Try ...": the same command under the monitor's identity gets no reply.
        import shlex

        tried = re.search(r"Try `(mcu-bridge call [^`]*)`", SECURITY_DOC.read_text()).group(1)
        argv = shlex.split(tried)[1:]
        assert "fleet/grafana.json5" in argv
        r = cli(*argv, "--timeout", "2", cwd=tmp_path)
        assert r.returncode == 1 and json.loads(r.stdout)["error"] == "no_reply", (r.stdout, r.stderr)
        # ... and nothing reached the robot: alice's one motor command is all it ran.
        assert json.loads(cli(*status, cwd=tmp_path).stdout)["commands_ok"].get("motor") == 1
    finally:
        codes = [p.stop(signal.SIGINT) for p in reversed(procs)][::-1]
    for p, code in zip(procs, codes):
        assert code == 0 and "Traceback" not in p.text(), p.text()[-2000:]


def test_security_recipe_across_machines_is_the_one_machine_recipe():
    """The fleet recipe cannot run here (router.local, a real MCU): it must be
    the one-machine recipe, which runs, with only the host, the router's
    listen address and the robot's port changed."""

    def same_machine(argv: list[str]) -> list[str]:
        out, it = [], iter(argv)
        for a in it:
            if a in ("--listen", "--port"):
                next(it)  # the router's listen address, the robot's serial port
            elif a != "--simulate":
                out.append(a.replace("router.local", "127.0.0.1"))
        return out

    fleet, local = _recipe("fleet"), _recipe("one-machine")
    assert any(a[0] == "run" and "--port" in a for a in fleet)
    assert any(a[0] == "router" and "--listen" in a for a in local)
    assert [same_machine(a) for a in fleet] == [same_machine(a) for a in local]


def test_a_second_bridge_with_the_same_identity_is_refused(fleet):
    """The bridge's own check for another bridge on its prefix works through
    the policy: robot1's certificate used twice does not give two robots."""
    r = subprocess.run(
        [*MCU_BRIDGE, "run", "--simulate", "--prefix", fleet.p1, "--zenoh-config", str(fleet.conf("robot1"))],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )
    assert r.returncode == 2, r.stderr[-2000:]
    assert "another bridge already serves prefix" in r.stderr
    assert fleet.bridge_status()["state"] == "connected"  # the first one is untouched


# --- small pieces, no network -------------------------------------------------------------


def test_tls_files_are_checked_only_when_a_tls_endpoint_uses_them(tmp_path):
    missing = str(tmp_path / "missing.pem")
    tls = {"root_ca_certificate": missing, "connect_certificate": missing, "connect_private_key": missing}
    plain = write_config(tmp_path / "plain.json5", "tcp/127.0.0.1:7447", tls)
    assert session.unreadable_tls_file(str(plain)) is None  # nothing would read them
    assert missing in session.unreadable_tls_file(str(plain), connect=["tls/127.0.0.1:7448"])  # a flag's endpoint counts
    secure = write_config(tmp_path / "secure.json5", "tls/127.0.0.1:7448", tls)
    line = session.unreadable_tls_file(str(secure))
    assert line.startswith("TLS root ca certificate ") and missing in line and "\n" not in line
    # Listening files are not needed by a node that only connects.
    conf = json.loads(secure.read_text())
    conf["transport"]["link"]["tls"] = {"listen_certificate": missing}
    secure.write_text(json.dumps(conf))
    assert session.unreadable_tls_file(str(secure)) is None


@pytest.mark.parametrize(
    "endpoint, ok",
    [("tcp/127.0.0.1:7447", True), ("tls/[::]:7448", True), ("tls/router.local:7448", True),
     ("tcp/127.0.0.1:notaport", False), ("127.0.0.1:7447", False), ("tcp/127.0.0.1", False), ("tcp/h:70000", False)],
)
def test_router_endpoint_check(endpoint, ok):
    from mcu_bridge.fleet.router import endpoint_problem

    assert (endpoint_problem(endpoint) is None) == ok


def test_issuing_a_robot_beside_a_hand_edited_robot_without_prefixes_is_no_traceback(tmp_path):
    """A registry entry with no prefixes (edited by hand, or cut short) is
    nobody's prefix: the overlap check passes it over instead of raising."""
    from mcu_bridge.fleet import certs

    d = tmp_path / "fleet"
    certs.init(d)
    certs.issue(d, "r1", "robot", prefixes=["zone/r1"])
    registry = json.loads((d / "fleet.json").read_text())
    entries = registry["identities"] if isinstance(registry, dict) else registry
    next(e for e in entries if e["name"] == "r1")["prefixes"] = []
    (d / "fleet.json").write_text(json.dumps(registry))
    certs.issue(d, "r2", "robot", prefixes=["zone/r2"])
