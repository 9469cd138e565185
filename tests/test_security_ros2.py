"""ROS 2 through `mcu-bridge router --secure`, as real processes with real
TLS on loopback: a robot identity issued with `--ros2-namespace robot7`
running `run --simulate --ros2` behind the secure router, a `ros` identity
speaking rmw_zenoh's format from a plain Zenoh session (keys, attachments,
CDR and tokens from zenoh-ros2-sdk through ros2_peer.py, never from
mcu_bridge.ros2), and the other roles.

As in test_security.py, every refusal is checked beside the same thing
allowed, and a link's earlier messages are known to have passed the router
once a later round trip on the same link came back.
"""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import msgspec
import pytest
import ros2_peer as rp
import zenoh
from test_security import ROOT, Fleet, cli, ok_bodies, replies, until
from zenoh_ros2_sdk.entity import NodeEntity
from zenoh_ros2_sdk.keyexpr import node_liveliness_keyexpr

from mcu_bridge.common.config import Ros2Options
from mcu_bridge.fleet import certs
from mcu_bridge.fleet import router as zenoh_router
from mcu_bridge.ros2 import acl
from mcu_bridge.ros2.graph import entity_plan

pytestmark = pytest.mark.timeout(120)

NS = "/robot7"
OTHER_NS = "/robot8"
#: The GID the test's own samples carry: the bridge's are derived from its tokens.
FAKE_GID = bytes(range(16))
ODOM, SYSTEM = "nav_msgs/msg/Odometry", "lgdxrobot2_msgs/msg/System"
TWIST, BOOL = "geometry_msgs/msg/Twist", "std_msgs/msg/Bool"


def key(domain: int, type_name: str, namespace: str, topic: str) -> str:
    return rp.key(domain, f"{namespace}/{topic}", type_name)


def twist_cdr(x: float) -> bytes:
    return rp.cdr(TWIST, rp.twist(x, 0.0, 0.0))


def bool_cdr(value: bool) -> bytes:
    return rp.cdr(BOOL, rp.boolean(value))


def node_token(domain: int, zid: str, namespace: str, name: str) -> str:
    return node_liveliness_keyexpr(NodeEntity(domain_id=domain, session_id=zid, node_id=0, node_name=name, namespace=namespace))


class Samples:
    """A subscriber that keeps every sample (key, attachment GID, payload)."""

    def __init__(self, session: zenoh.Session, keyexpr: str) -> None:
        self.items: list[tuple[str, bytes | None, bytes]] = []
        self._lock = threading.Lock()

        def on_sample(s: zenoh.Sample) -> None:
            try:
                gid = rp.read_attachment(s.attachment.to_bytes()).gid
            except (AttributeError, ValueError):  # none, or a native sample's JSON attachment
                gid = None
            with self._lock:
                self.items.append((str(s.key_expr), gid, s.payload.to_bytes()))

        self.sub = session.declare_subscriber(keyexpr, on_sample)

    def snapshot(self) -> list:
        with self._lock:
            return list(self.items)

    def close(self) -> None:
        self.sub.undeclare()


def ros_put(session: zenoh.Session, keyexpr: str, payload: bytes, seq: int = 1) -> None:
    session.put(keyexpr, payload, attachment=rp.attachment(seq, FAKE_GID))


def graph_round_trip(session: zenoh.Session, domain: int) -> set[str]:
    """The graph tokens the session is shown: also a round trip on its link."""
    return {str(r.ok.key_expr) for r in session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=5) if r.ok is not None}


@pytest.fixture(scope="module")
def rosfleet(tmp_path_factory):
    f = Fleet(tmp_path_factory.mktemp("security-ros2"))
    f.domain = random.Random().randrange(1, 200)
    d, dom = str(f.dir), str(f.domain)
    steps = [
        ("init", d),
        ("issue", d, "router", "--role", "router"),
        ("issue", d, "robot7", "--role", "robot", "--prefix", f.p1, "--ros2-namespace", "robot7", "--ros2-domain", dom),
        ("issue", d, "robot8", "--role", "robot", "--prefix", f.p2, "--ros2-namespace", "robot8", "--ros2-domain", dom),
        ("issue", d, "nav", "--role", "ros", "--ros2-namespace", "robot7", "--ros2-domain", dom),
        ("issue", d, "alice", "--role", "controller"),
        ("issue", d, "mon", "--role", "monitor"),
    ]
    for step in steps:
        r = cli("certs", *step, "--connect", f.endpoint) if step[0] == "issue" and step[2] != "router" else cli("certs", *step)
        assert r.returncode == 0, (step, r.stderr)
    try:
        f.router = f.spawn("router", "router", "--secure", d, "--listen", f.endpoint)
        f.router.wait_for_output(r"listening on tls/127\.0\.0\.1")
        f.bridge = f.spawn(
            "bridge", "run", "--simulate", "--prefix", f.p1, "--motion-timeout", "1.0",
            "--ros2", "--ros2-namespace", "robot7", "--ros2-domain-id", dom, "--zenoh-config", str(f.conf("robot7")),
        )
        f.alice = f.session("alice")
        f.nav = f.session("nav")

        def up():
            assert f.bridge.proc.poll() is None, f.bridge.text()
            bodies = ok_bodies(replies(f.alice, f"{f.p1}/status", timeout=1.0))
            return bodies and bodies[0]["state"] == "connected" and bodies[0]["ros2"] is not None
        until(up, timeout=60, what="the bridge with ROS 2, through the secure router")
        yield f
    finally:
        f.close()
    assert "Traceback" not in f.bridge.text(), f.bridge.text()


def _odom(payload: bytes):
    return rp.decode(payload, ODOM)


def _twist_key(domain: int, namespace: str = NS) -> str:
    return key(domain, TWIST, namespace, "cmd_vel")


# --- the policy itself, against what the adapter declares --------------------------


def _plan(namespace: str, domain: int, **kw):
    opts = msgspec.structs.replace(Ros2Options(), enabled=True, domain_id=domain, namespace=namespace, **kw)
    return entity_plan(opts, "0123456789abcdef0123456789abcdef", imu=True)


def _allowed(rules: list[dict], flow: str, message: str, k: str) -> bool:
    return any(
        flow in r["flows"] and message in r["messages"] and any(zenoh.KeyExpr(e).includes(zenoh.KeyExpr(k)) for e in r["key_exprs"])
        for r in rules
    )


@pytest.mark.parametrize("extra", [{}, {"publish_tf": True, "cmd_vel_stamped": True}, {"node_name": "other_name"}])
@pytest.mark.parametrize("namespace", ["robot7", "/fleet/robot7"])
def test_robot_rules_include_every_key_its_bridge_declares_and_nothing_of_another_namespace(namespace, extra):
    ns = acl.normalize_namespace(namespace)
    robot = certs.Identity("r", "robot", ["p"], ros2_namespaces=[ns], ros2_domain=9)
    rules = zenoh_router.rules_for(robot)
    mine = _plan(namespace, 9, **extra)
    for e in mine:
        assert _allowed(rules, "ingress", "liveliness_token", e.token), e.token
        if e.kind == "MP":
            assert _allowed(rules, "ingress", "put", e.key), e.key
            assert not _allowed(rules, "ingress", "declare_subscriber", e.key), e.key
        elif e.kind == "MS":
            assert _allowed(rules, "ingress", "declare_subscriber", e.key), e.key
            assert _allowed(rules, "egress", "put", e.key), e.key
            assert not _allowed(rules, "ingress", "put", e.key), e.key  # it does not command itself
    for other in (_plan("robot8", 9, **extra), _plan(namespace, 10, **extra), _plan(namespace + "/sub", 9, **extra)):
        for e in other:
            if e.topic == "/tf" and e.key.startswith("9/"):
                continue  # the global /tf is the same key for every robot of the domain
            assert not _allowed(rules, "ingress", "liveliness_token", e.token), e.token
            if e.key:
                assert not _allowed(rules, "ingress", "put", e.key), e.key
                assert not _allowed(rules, "egress", "put", e.key), e.key
    # A robot without a ROS namespace gets no ROS rights at all, as before.
    assert all(not r["id"].startswith("r/ros2") for r in zenoh_router.rules_for(certs.Identity("r", "robot", ["p"])))


@pytest.mark.parametrize("namespaces", [["/robot7"], ["**"]])
def test_ros_rules_drive_and_read_but_not_publish_telemetry_or_touch_native_keys(namespaces):
    ros = certs.Identity("nav", "ros", [], ros2_namespaces=namespaces, ros2_domain=9)
    rules = zenoh_router.rules_for(ros)
    for e in _plan("robot7", 9, publish_tf=True):
        assert _allowed(rules, "ingress", "declare_subscriber", e.key or "9/x") and _allowed(rules, "egress", "put", e.key or "9/x")
        assert _allowed(rules, "ingress", "liveliness_token", e.token)  # its own tokens sit in the same domain
        if e.kind == "MS":
            assert _allowed(rules, "ingress", "put", e.key), e.key
        elif e.kind == "MP":
            assert not _allowed(rules, "ingress", "put", e.key), e.key
    for e in _plan("robot8", 9):
        if e.kind == "MS":
            assert _allowed(rules, "ingress", "put", e.key) is (namespaces == ["**"]), e.key
    for e in _plan("robot7", 10):  # another domain: nothing
        assert not _allowed(rules, "ingress", "liveliness_token", e.token)
        if e.key:
            assert not _allowed(rules, "ingress", "put", e.key) and not _allowed(rules, "ingress", "declare_subscriber", e.key)
    for native in ("robot7/data", "robot7/cmd/motor", "robot7/status", "mcub/robot7/alive"):
        for flow, msg in (("ingress", "put"), ("ingress", "query"), ("ingress", "declare_subscriber"), ("egress", "put"), ("ingress", "declare_queryable")):
            assert not _allowed(rules, flow, msg, native), (flow, msg, native)


def test_registry_without_ros2_fields_loads_and_cli_errors_are_one_line(tmp_path):
    d = tmp_path / "fleet"
    assert cli("certs", "init", str(d)).returncode == 0
    # A registry written before ROS 2 was in the policy.
    (d / "fleet.json").write_text(json.dumps({"identities": [
        {"name": "old", "role": "robot", "prefixes": ["old"], "not_after": "2030-01-01T00:00:00+00:00"},
    ]}))
    [old] = certs.load_registry(d)
    assert old.ros2_domain is None and old.ros2_namespaces == []
    bad = [
        (["r1", "--role", "robot", "--ros2-namespace", "7up"], "not a ROS name"),
        (["r1", "--role", "robot", "--ros2-namespace", "a", "--ros2-namespace", "b"], "once"),
        (["r1", "--role", "robot", "--ros2-domain", "3"], "needs --ros2-namespace"),
        (["r1", "--role", "robot", "--ros2-namespace", "a", "--ros2-domain", "233"], "0..232"),
        (["r1", "--role", "ros", "--ros2-domain", "-1"], "0..232"),
        (["r1", "--role", "ros", "--prefix", "robot7"], "--prefix does not apply"),
        (["r1", "--role", "controller", "--ros2-namespace", "a"], "robot or ros"),
        # Under a ROS domain's keys: a ros identity reading domain 0 would read it.
        (["r1", "--role", "robot", "--prefix", "0/robot7"], "cannot start with a number"),
        (["r1", "--role", "robot", "--prefix", "12"], "cannot start with a number"),
    ]
    # Side by side: each must be refused before it writes anything, so none
    # can see another's files.
    with ThreadPoolExecutor(len(bad)) as pool:
        refused = list(pool.map(lambda case: cli("certs", "issue", str(d), *case[0]), bad))
    for (args, text), r in zip(bad, refused, strict=True):
        assert r.returncode == 1 and r.stderr.count("\n") == 1 and text in r.stderr, (args, r.stderr)
    assert not (d / "r1.pem").exists()  # refused before anything is written
    assert cli("certs", "issue", str(d), "r1", "--role", "robot", "--ros2-namespace", "/robot7/").returncode == 0
    r = cli("certs", "issue", str(d), "r2", "--role", "robot", "--ros2-namespace", "robot7")
    assert r.returncode == 1 and "already robot r1's" in r.stderr
    assert cli("certs", "issue", str(d), "r2", "--role", "robot", "--ros2-namespace", "robot7", "--ros2-domain", "1").returncode == 0
    assert cli("certs", "issue", str(d), "teleop", "--role", "ros").returncode == 0
    # Rotation keeps the rights when none are given, and takes new ones.
    assert cli("certs", "issue", str(d), "r1", "--role", "robot", "--replace").returncode == 0
    assert [i.ros2_namespaces for i in certs.load_registry(d) if i.name == "teleop"] == [["**"]]
    assert cli("certs", "issue", str(d), "teleop", "--role", "ros", "--replace", "--ros2-namespace", "a", "--ros2-domain", "4").returncode == 0
    assert cli("certs", "issue", str(d), "teleop", "--role", "ros", "--replace").returncode == 0
    reg = {i.name: i for i in certs.load_registry(d)}
    assert (reg["teleop"].ros2_namespaces, reg["teleop"].ros2_domain) == (["/a"], 4)
    assert (reg["r1"].ros2_namespaces, reg["r1"].ros2_domain) == (["/robot7"], 0)
    raw = json.loads((d / "fleet.json").read_text())["identities"]
    assert "ros2_domain" not in raw[0]  # identities without ROS 2 are written as before
    assert "--ros2 --ros2-namespace /robot7 --ros2-domain-id 0" in (d / "r1.json5").read_text()


# --- real processes through the secure router --------------------------------------------


def test_ros_identity_reads_odom_and_its_cmd_vel_drives_the_robot(rosfleet):
    f, dom = rosfleet, rosfleet.domain
    odom = Samples(f.nav, key(dom, ODOM, NS, "agent/odom"))
    try:
        until(lambda: len(odom.snapshot()) >= 3, timeout=20, what="agent/odom samples at the ros identity")
        k, _, payload = odom.snapshot()[-1]
        assert k == key(dom, ODOM, NS, "agent/odom")
        assert _odom(payload).header.frame_id == "odom"
        # It also sees the robot's node in the graph.
        zid = f.bridge_status()["zid"]
        assert f"@ros2_lv/{dom}/{zid}/0/0/NN/%/%robot7/lgdxrobot2_agent_node" in graph_round_trip(f.nav, dom)

        before = f.bridge_status()
        seq = 0

        def driving():
            nonlocal seq
            seq += 1
            ros_put(f.nav, _twist_key(dom), twist_cdr(0.3), seq)
            time.sleep(0.05)
            return any(_odom(p).twist.twist.linear.x > 0.1 for _, gid, p in odom.snapshot()[-3:])
        until(driving, timeout=20, what="the robot driving from the ros identity's cmd_vel")
        after = f.bridge_status()
        assert after["ros2"]["received"]["/robot7/cmd_vel"] > before["ros2"]["received"].get("/robot7/cmd_vel", 0)
        assert after["commands_ok"]["inverse_kinematics"] > before["commands_ok"].get("inverse_kinematics", 0)
        # The Twists stop: the watchdog stops the robot.
        until(lambda: f.bridge_status()["watchdog_stops"] > before["watchdog_stops"], timeout=20, what="a watchdog stop")
        until(lambda: abs(_odom(odom.snapshot()[-1][2]).twist.twist.linear.x) < 1e-6, timeout=20, what="the robot stopped")
    finally:
        odom.close()


def test_ros_identity_engages_and_releases_the_software_emergency_stop(rosfleet):
    f, dom = rosfleet, rosfleet.domain
    system = Samples(f.nav, key(dom, SYSTEM, NS, "agent/system"))

    def estop_is(value: bool, seq: int):
        def check():
            ros_put(f.nav, key(dom, BOOL, NS, "agent/software_emergency_stop"), bool_cdr(value), seq)
            time.sleep(0.05)
            return any(
                rp.decode(p, SYSTEM).software_emergency_stop_enabled is value
                for _, _, p in system.snapshot()[-2:]
            )
        return check
    try:
        until(estop_is(True, 1), timeout=20, what="the software emergency stop engaged from ROS")
        until(estop_is(False, 2), timeout=20, what="the software emergency stop released from ROS")
    finally:
        system.close()


def test_cmd_vel_from_a_controller_or_monitor_identity_is_denied(rosfleet):
    f, dom = rosfleet, rosfleet.domain
    mon = f.session("mon")
    until(lambda: not f.bridge_status()["watchdog_armed"], timeout=20, what="the robot at rest")
    before = f.bridge_status()
    for who in (f.alice, mon):
        for seq in range(1, 6):
            ros_put(who, _twist_key(dom), twist_cdr(0.25), seq)
        # Round trips on the same links: the puts above have passed the router.
        assert ok_bodies(replies(who, f"{f.p1}/status"))
    # The control: the same Twist from the ros identity arrives.
    ros_put(f.nav, _twist_key(dom), twist_cdr(0.25))
    base = before["ros2"]["received"].get("/robot7/cmd_vel", 0)
    until(lambda: f.bridge_status()["ros2"]["received"].get("/robot7/cmd_vel", 0) > base, timeout=20, what="the ros identity's Twist")
    after = f.bridge_status()
    assert after["ros2"]["received"]["/robot7/cmd_vel"] == base + 1
    assert after["commands_ok"]["inverse_kinematics"] == before["commands_ok"].get("inverse_kinematics", 0) + 1
    assert after["ros2"]["invalid"] == before["ros2"]["invalid"]


def test_ros_identity_cannot_publish_telemetry_nor_reach_native_keys(rosfleet):
    f, dom = rosfleet, rosfleet.domain
    seen = Samples(f.alice, key(dom, ODOM, NS, "agent/odom"))
    native = Samples(f.nav, f"{f.p1}/data")
    control = Samples(f.alice, f"{f.p1}/data")
    try:
        until(lambda: seen.snapshot(), timeout=20, what="the bridge's own odom at the controller")
        for seq in range(1, 6):
            ros_put(f.nav, key(dom, ODOM, NS, "agent/odom"), b"\x00\x01\x00\x00forged", seq)
        graph_round_trip(f.nav, dom)  # the forged samples have passed the router
        n = len(seen.snapshot())
        until(lambda: len(seen.snapshot()) > n + 2, timeout=20, what="more of the bridge's odom")
        assert [s for s in seen.snapshot() if s[1] == FAKE_GID or s[2].endswith(b"forged")] == []
        # Native keys: no command queries, no telemetry subscription.
        assert replies(f.nav, f"{f.p1}/cmd/**") == []
        assert replies(f.nav, f"{f.p1}/cmd/get_pid") == []
        assert replies(f.nav, f"{f.p1}/status") == []
        assert len(ok_bodies(replies(f.alice, f"{f.p1}/cmd/get_pid"))) == 1  # the control
        until(lambda: len(control.snapshot()) >= 3, timeout=20, what="<p>/data at the controller")
        graph_round_trip(f.nav, dom)
        assert native.snapshot() == []
    finally:
        for s in (seen, native, control):
            s.close()


def test_robot_identity_cannot_publish_or_appear_under_another_namespace(rosfleet):
    f, dom = rosfleet, rosfleet.domain
    robot7 = f.session("robot7")  # a second session with robot7's certificate
    seen = Samples(f.nav, f"{dom}/*/agent/system/*/*")
    zid = str(robot7.info.zid())
    own, other = node_token(dom, zid, NS, "probe"), node_token(dom, zid, OTHER_NS, "probe")
    tokens = [robot7.liveliness().declare_token(other), robot7.liveliness().declare_token(own)]
    try:

        def attempt() -> bool:
            # The pair again until the control arrives: a put made before the
            # new subscription reached the router is lost, whatever its key.
            ros_put(robot7, key(dom, SYSTEM, OTHER_NS, "agent/system"), b"\x00\x01\x00\x00robot8")
            ros_put(robot7, key(dom, SYSTEM, NS, "agent/system"), b"\x00\x01\x00\x00robot7")  # the control, after it on the same link
            time.sleep(0.2)
            return any(p.endswith(b"robot7") for _, _, p in seen.snapshot())

        until(attempt, timeout=20, what="robot7's own sample")
        assert [s for s in seen.snapshot() if s[2].endswith(b"robot8") or "/robot8/" in s[0]] == []
        graph = until(lambda: (g := graph_round_trip(f.nav, dom)) and own in g and g, timeout=20, what="robot7's own token")
        assert other not in graph
        assert not [t for t in graph if "/%robot8/" in t]
    finally:
        for t in tokens:
            t.undeclare()
        seen.close()


def test_killed_ros_driver_leaves_the_robot_stopped(rosfleet):
    """A separate process with the ros identity's config publishes Twists at
    20 Hz on /robot7/cmd_vel and is killed: the watchdog stops the robot."""
    f, dom = rosfleet, rosfleet.domain
    until(lambda: not f.bridge_status()["watchdog_armed"], timeout=20, what="the robot at rest")
    stops = f.bridge_status()["watchdog_stops"]
    odom = Samples(f.nav, key(dom, ODOM, NS, "agent/odom"))
    ctl = subprocess.Popen(
        [sys.executable, str(ROOT / "tests" / "ros2_controller.py"), str(f.conf("nav")), str(dom), "0.3", "0", "0", "20", "robot7"],
        stdout=subprocess.PIPE, cwd=ROOT,
    )
    try:
        assert ctl.stdout.readline().strip() == b"publishing"
        until(lambda: any(_odom(p).twist.twist.linear.x > 0.1 for _, _, p in odom.snapshot()[-3:]), timeout=20, what="driving")
        st = f.bridge_status()
        assert st["watchdog_armed"] and st["watchdog_stops"] == stops
        ctl.send_signal(signal.SIGKILL)
        ctl.wait(10)
        until(lambda: f.bridge_status()["watchdog_stops"] == stops + 1, timeout=20, what="the watchdog stop")
        until(lambda: abs(_odom(odom.snapshot()[-1][2]).twist.twist.linear.x) < 1e-6, timeout=20, what="the robot stopped")
    finally:
        if ctl.poll() is None:
            ctl.send_signal(signal.SIGKILL)
            ctl.wait(10)
        ctl.stdout.close()
        odom.close()


def test_docs_ros2_recipe_issues_what_the_policy_then_allows(tmp_path):
    import re
    import shlex

    doc = (ROOT / "docs" / "security.md").read_text()
    section = doc[doc.index("## ROS 2 through the secure router"):]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    lines = [re.sub(r"\s+#.*$", "", ln).strip() for ln in block.splitlines()]
    issues = [shlex.split(ln)[1:] for ln in lines if ln.startswith("mcu-bridge certs issue")]
    run = next(shlex.split(ln)[1:] for ln in lines if ln.startswith("mcu-bridge run"))
    assert len(issues) == 2
    for step in (["init", "fleet"], ["issue", "fleet", "router", "--role", "router"]):
        assert cli("certs", *step, cwd=tmp_path).returncode == 0
    for argv in issues:
        r = cli(*argv, cwd=tmp_path)
        assert r.returncode == 0, (argv, r.stderr)
    # The run line's namespace and domain are the robot's in the registry.
    robot = next(i for i in certs.load_registry(tmp_path / "fleet") if i.role == "robot")

    def flag(name: str) -> str:
        return run[run.index(name) + 1]

    assert "--ros2" in run and acl.normalize_namespace(flag("--ros2-namespace")) == robot.ros2_namespaces[0]
    assert int(flag("--ros2-domain-id")) == robot.ros2_domain and flag("--prefix") == robot.prefixes[0]
    r = cli("router", "--secure", "fleet", "--print-policy", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rules = {x["id"]: x for x in json.loads(r.stdout)["rules"]}
    assert "0/robot7/agent/odom/*/*" in rules["robot7/ros2-publish"]["key_exprs"]
    assert rules["nav/drive"]["key_exprs"] == ["0/robot7/cmd_vel/*/*", "0/robot7/agent/software_emergency_stop/*/*"]
