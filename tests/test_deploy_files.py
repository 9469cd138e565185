"""The deployment files (config/, Dockerfile, compose.yaml) against the code.

Each test fails when a file drifts from what the code defines: an option
added to `mcu_bridge.common.config.OPTIONS` but missing from the sample TOML, a
default changed in one place only, a Zenoh key the installed Zenoh does not
know, a USB id missing from the udev rules, a command line the CLI refuses.
Nothing here opens a network connection (loading a zenoh.Config does not).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from fnmatch import fnmatch
from pathlib import Path

import msgspec
import pytest
import zenoh

from mcu_bridge.cli.main import build_parser
from mcu_bridge.cli.main import main as cli_main
from mcu_bridge.common.config import (
    ENV_PREFIX,
    OPTIONS,
    OPTIONS_BY_NAME,
    BridgeConfig,
    bridge_zenoh_config,
    build_config,
    load_config,
)
from mcu_bridge.daemon.serial_link import USB_IDS

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"
TOML = CONFIG / "mcu-bridge.toml"
ROUTER_JSON5 = CONFIG / "zenoh-router.json5"
CLIENT_JSON5 = CONFIG / "zenoh-client.json5"
SERVICE = CONFIG / "mcu-bridge.service"
UDEV = CONFIG / "99-lgdxrobot2.rules"
DOCKERFILE = ROOT / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"
COMPOSE = ROOT / "compose.yaml"

#: Options the sample TOML cannot set to their default: TOML has no null,
#: and ros2.domain_id's default comes from $ROS_DOMAIN_ID.
UNSETTABLE_IN_TOML = {"zenoh.config_file", "ros2.domain_id"}

#: Every environment variable the code reads.
KNOWN_ENV = {o.env for o in OPTIONS} | {ENV_PREFIX + "CONFIG"}


def _without_explicit(cfg: BridgeConfig) -> dict:
    out = msgspec.to_builtins(cfg)
    out.pop("explicit")
    return out


TABLES = ("zenoh", "ros2")


def _flat_toml(data: dict) -> dict:
    flat = {k: v for k, v in data.items() if k not in TABLES}
    for table in TABLES:
        flat.update({f"{table}.{k}": v for k, v in data.get(table, {}).items()})
    return flat


# --- config/mcu-bridge.toml ---------------------------------------------------


def test_toml_loads_to_exactly_the_defaults_with_flag():
    cfg = load_config(argparse.Namespace(config=str(TOML)), env={})
    assert _without_explicit(cfg) == _without_explicit(build_config({}))


def test_toml_loads_to_exactly_the_defaults_with_env():
    cfg = load_config(None, env={"MCU_BRIDGE_CONFIG": str(TOML)})
    assert _without_explicit(cfg) == _without_explicit(build_config({}))
    # The file is what was read: every settable option counts as given.
    assert cfg.explicit == {o.name for o in OPTIONS} - UNSETTABLE_IN_TOML


def test_toml_sets_every_option_with_its_default():
    flat = _flat_toml(tomllib.loads(TOML.read_text()))
    names = {o.name for o in OPTIONS}
    assert set(flat) == names - UNSETTABLE_IN_TOML, "the TOML must set every option (and nothing else)"
    defaults = msgspec.to_builtins(BridgeConfig())
    for name, value in flat.items():
        if "." in name:
            table, key = name.split(".", 1)
            assert value == defaults[table][key], name
        else:
            assert value == defaults[name], name


def test_toml_shows_the_unsettable_options_commented_out():
    text = TOML.read_text()
    for name in UNSETTABLE_IN_TOML:
        key = name.split(".")[-1]
        assert re.search(rf"(?m)^#\s*{key}\s*=", text), f"{name} should appear as a commented example"
    assert BridgeConfig().zenoh.config_file is None  # why it cannot be set: the default is null
    cfg = load_config(argparse.Namespace(config=str(TOML)), env={"ROS_DOMAIN_ID": "9"})
    assert cfg.ros2.domain_id == 9  # the file leaves it to the environment


def test_every_toml_option_is_documented_by_a_comment():
    lines = TOML.read_text().splitlines()
    for i, line in enumerate(lines):
        m = re.match(r"^(\w+)\s*=", line)
        if not m:
            continue
        before = [x for x in lines[:i] if x.strip()]
        assert before and before[-1].lstrip().startswith("#"), f"no comment above {m.group(1)!r}"


def test_toml_header_explains_precedence_env_and_security():
    header = TOML.read_text().split("\nport =", 1)[0]
    assert "flags" in header and "environment" in header
    assert "MCU_BRIDGE_" in header
    assert "127.0.0.1" in header and "tcp/0.0.0.0:7447" in header and "config_file" in header


def test_toml_env_examples_match_the_code():
    examples = re.findall(r"(?m)^#\s+([a-z0-9_.]+)\s+->\s+(MCU_BRIDGE_\w+)=", TOML.read_text())
    assert len(examples) >= 5
    for name, env in examples:
        assert OPTIONS_BY_NAME[name].env == env, name
    # every [zenoh] option is shown, since their names drop the table
    assert {n for n, _ in examples} >= {o.name for o in OPTIONS if o.name.startswith("zenoh.")}
    assert any(n.startswith("ros2.") for n, _ in examples)


def test_env_names_mentioned_in_deploy_files_exist():
    for path in (TOML, SERVICE, DOCKERFILE, COMPOSE, CLIENT_JSON5, ROUTER_JSON5):
        for name in set(re.findall(r"\bMCU_BRIDGE_[A-Z_]+\b", path.read_text())):
            if name == "MCU_BRIDGE_":  # the prefix itself, in prose
                continue
            assert name in KNOWN_ENV, f"{path.name} mentions unknown variable {name}"


# --- config/zenoh-*.json5 -----------------------------------------------------


def _enable_all(text: str) -> str:
    """Uncomment the disabled settings: lines "// x" (explanations are "///")."""
    return re.sub(r"(?m)^(\s*)// ", r"\1", text)


def _load_text(text: str, tmp_path: Path, name: str = "conf.json5") -> zenoh.Config:
    path = tmp_path / name
    path.write_text(text)
    return zenoh.Config.from_file(str(path))


@pytest.mark.parametrize(
    "path, mode",
    [(ROUTER_JSON5, "router"), (CLIENT_JSON5, "client")],
    ids=["router", "client"],
)
def test_zenoh_config_loads_with_multicast_off(path, mode):
    conf = zenoh.Config.from_file(str(path))
    assert json.loads(conf.get_json("mode")) == mode
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_router_listens_on_all_interfaces():
    conf = zenoh.Config.from_file(str(ROUTER_JSON5))
    assert "tcp/0.0.0.0:7447" in json.loads(conf.get_json("listen/endpoints"))


def test_client_connects_to_the_router():
    conf = zenoh.Config.from_file(str(CLIENT_JSON5))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/router.local:7447"]


def test_zenoh_rejects_unknown_keys(tmp_path):
    # What makes the "enabled" tests below meaningful: a misspelt key fails.
    with pytest.raises(Exception):
        _load_text('{ transport: { link: { tls: { server_private_key: "/x" } } } }', tmp_path)


def test_router_tls_and_access_control_examples_are_valid(tmp_path):
    text = ROUTER_JSON5.read_text()
    assert "// tls: {" in text and "// access_control: {" in text, "examples must ship disabled"
    plain = zenoh.Config.from_file(str(ROUTER_JSON5))
    assert json.loads(plain.get_json("access_control/enabled")) is False
    assert json.loads(plain.get_json("transport/link/tls/listen_certificate")) is None

    conf = _load_text(_enable_all(text), tmp_path)
    tls = json.loads(conf.get_json("transport/link/tls"))
    for key in ("root_ca_certificate", "listen_private_key", "listen_certificate"):
        assert tls[key], key
    assert tls["enable_mtls"] is True
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rule_ids = {r["id"] for r in acl["rules"]}
    subject_ids = {s["id"] for s in acl["subjects"]}
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= rule_ids
        assert set(policy["subjects"]) <= subject_ids
    assert any(e.startswith("tls/") for e in json.loads(conf.get_json("listen/endpoints")))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_client_tls_example_is_valid(tmp_path):
    text = CLIENT_JSON5.read_text()
    assert "// tls: {" in text
    conf = _load_text(_enable_all(text), tmp_path)
    tls = json.loads(conf.get_json("transport/link/tls"))
    for key in ("root_ca_certificate", "connect_private_key", "connect_certificate"):
        assert tls[key], key
    assert any(e.startswith("tls/") for e in json.loads(conf.get_json("connect/endpoints")))


def test_client_json5_as_the_bridge_config_file():
    # Given only as config_file (no TOML), the file decides mode and endpoints.
    env_name = OPTIONS_BY_NAME["zenoh.config_file"].env
    cfg = load_config(None, env={env_name: str(CLIENT_JSON5)})
    assert cfg.zenoh.config_file == str(CLIENT_JSON5)
    conf = bridge_zenoh_config(cfg)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/router.local:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


# --- config/99-lgdxrobot2.rules -----------------------------------------------


def _udev_rules() -> list[str]:
    return [ln for ln in UDEV.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


def test_udev_rules_cover_exactly_the_usb_ids_of_the_code():
    found = set()
    for rule in _udev_rules():
        vid = re.search(r'ATTRS\{idVendor\}=="([0-9a-f]{4})"', rule)
        pid = re.search(r'ATTRS\{idProduct\}=="([0-9a-f]{4})"', rule)
        assert vid and pid, rule
        found.add((int(vid.group(1), 16), int(pid.group(1), 16)))
    assert found == set(USB_IDS)
    text = UDEV.read_text()
    assert "0483:5740" in text and "1209:7689" in text


def test_udev_rules_make_the_symlink_for_dialout_and_silence_modemmanager():
    rules = _udev_rules()
    assert len(rules) == len(USB_IDS)
    for rule in rules:
        assert 'SUBSYSTEM=="tty"' in rule
        assert 'SYMLINK+="lgdxrobot2"' in rule
        assert 'GROUP="dialout"' in rule
        assert 'MODE="0660"' in rule
        assert 'ENV{ID_MM_DEVICE_IGNORE}="1"' in rule


# --- config/mcu-bridge.service ------------------------------------------------


def _unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), [])
            continue
        assert current is not None, f"setting outside a section: {line}"
        key, sep, value = line.partition("=")
        assert sep, f"not KEY=VALUE: {line}"
        current.append((key.strip(), value.strip()))
    return sections


def _values(section: list[tuple[str, str]], key: str) -> list[str]:
    return [v for k, v in section if k == key]


def _one(section, key) -> str:
    values = _values(section, key)
    assert len(values) == 1, f"{key}: {values}"
    return values[0]


def test_service_restart_and_stop():
    svc = _unit(SERVICE)["Service"]
    assert _one(svc, "Type") == "notify" and _one(svc, "NotifyAccess") == "main"
    assert _one(svc, "WatchdogSec") == "2s"  # the daemon pings at half of it (tests/test_systemd.py)
    assert _one(svc, "Restart") == "always"
    assert _one(svc, "RestartSec") == "500ms"  # + 0.45 s to the stop: under the 1.5 s target
    assert _one(_unit(SERVICE)["Unit"], "StartLimitIntervalSec") == "0"
    assert _one(svc, "KillSignal") == "SIGTERM"
    assert _one(svc, "TimeoutStopSec") == "10"


def test_service_runs_as_unprivileged_user_in_dialout():
    svc = _unit(SERVICE)["Service"]
    assert _one(svc, "User") not in ("", "root", "0")
    groups = " ".join(_values(svc, "Group") + _values(svc, "SupplementaryGroups")).split()
    assert "dialout" in groups


def test_service_execstart_is_a_valid_run_command():
    svc = _unit(SERVICE)["Service"]
    argv = shlex.split(_one(svc, "ExecStart"))
    assert argv[0] == "/usr/local/bin/mcu-bridge" and argv[1] == "run"
    args = build_parser().parse_args(argv[1:])
    assert args.command == "run" and args.config == "/etc/mcu-bridge/mcu-bridge.toml"


def test_service_does_not_retry_config_errors():
    # RestartPreventExitStatus must be the code `run` exits with on a bad config.
    svc = _unit(SERVICE)["Service"]
    code = int(_one(svc, "RestartPreventExitStatus"))
    assert cli_main(["run", "--config", str(ROOT / "no-such-config.toml")]) == code


def test_service_hardening_still_allows_the_serial_port():
    svc = _unit(SERVICE)["Service"]
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp"):
        assert _one(svc, key) == "yes", key
    assert _one(svc, "ProtectSystem") == "strict"
    assert _values(svc, "PrivateDevices") in ([], ["no"]), "PrivateDevices hides /dev/ttyACM*"
    assert _one(svc, "DevicePolicy") in ("auto", "closed")
    allowed = [v.split() for v in _values(svc, "DeviceAllow")]
    assert ["char-ttyACM", "rw"] in allowed  # hot-plugged ports are resolved by class
    assert ["/dev/lgdxrobot2", "rw"] in allowed


def test_service_loads_in_systemd(tmp_path):
    # systemd's own parser: a key it does not know or a value it cannot read
    # is a warning on stderr, which would silently drop that setting.
    # This python's own script first (the venv need not be activated), then PATH's.
    exe = shutil.which("mcu-bridge", path=os.path.dirname(sys.executable)) or shutil.which("mcu-bridge")
    assert exe, "the mcu-bridge script is installed with the package"
    unit = tmp_path / "mcu-bridge.service"
    unit.write_text(SERVICE.read_text().replace("ExecStart=/usr/local/bin/mcu-bridge", f"ExecStart={exe}"))
    out = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stderr.strip() == "", out.stderr


def test_service_ordering_and_install():
    unit = _unit(SERVICE)
    assert "network-online.target" in " ".join(_values(unit["Unit"], "After")).split()
    assert "multi-user.target" in " ".join(_values(unit["Install"], "WantedBy")).split()


# --- Dockerfile, .dockerignore ------------------------------------------------


def _instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with line continuations joined."""
    out = []
    buf = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if line.startswith("#"):
            continue  # a comment inside a continued instruction
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def _docker(key: str) -> list[str]:
    return [args for word, args in _instructions(DOCKERFILE) if word == key]


def test_dockerfile_base_and_install():
    assert _docker("FROM") == ["python:3.11-slim"]
    copies = _docker("COPY")
    assert "pyproject.toml README.md ./" in copies
    assert "mcu_bridge ./mcu_bridge" in copies
    assert any("pip install --no-cache-dir '.[ros2]'" in run for run in _docker("RUN"))


def test_dockerfile_runs_as_non_root_in_dialout():
    users = _docker("USER")
    assert users and users[-1] not in ("root", "0") and not users[-1].startswith("0:")
    assert any("dialout" in run and users[-1] in run for run in _docker("RUN"))


def test_dockerfile_entrypoint_cmd_and_healthcheck_parse():
    parser = build_parser()
    (entrypoint,) = _docker("ENTRYPOINT")
    (cmd,) = _docker("CMD")
    entry = json.loads(entrypoint)
    assert entry == ["mcu-bridge", "run"]
    args = parser.parse_args(entry[1:] + json.loads(cmd))
    assert args.command == "run" and args.config == "/etc/mcu-bridge/mcu-bridge.toml"
    # The default config path is also where the image puts the sample file.
    assert f"config/mcu-bridge.toml {args.config}" in _docker("COPY")

    (health,) = _docker("HEALTHCHECK")
    exec_form = json.loads(health.split(" CMD ", 1)[1])
    assert exec_form[0] == "mcu-bridge"
    hargs = parser.parse_args(exec_form[1:])
    assert hargs.command == "status" and hargs.timeout == 3


def test_dockerignore_keeps_the_build_inputs_and_drops_the_rest():
    patterns = [
        ln.strip() for ln in DOCKERIGNORE.read_text().splitlines() if ln.strip() and not ln.startswith("#")
    ]

    def ignored(name: str) -> bool:
        return any(fnmatch(name, p) or fnmatch(name, p.removeprefix("**/")) for p in patterns)

    copied = []
    for args in _docker("COPY"):
        copied += args.split()[:-1]
    assert copied
    for src in copied:
        assert (ROOT / src).exists(), src
        assert not ignored(src) and not ignored(src.split("/")[0]), f"{src} is excluded by .dockerignore"
    for junk in (".venv", ".git", "__pycache__", ".pytest_cache"):
        assert ignored(junk), junk


# --- compose.yaml -------------------------------------------------------------


def _active(text: str) -> str:
    """The YAML without comment lines (the commented alternatives)."""
    return "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("#"))


def _service_block(text: str, name: str) -> str:
    m = re.search(rf"(?ms)^  {re.escape(name)}:\n(.*?)(?=^  \S|\Z)", text)
    assert m, f"service {name} not found"
    return m.group(1)


def _environment(block: str) -> dict[str, str]:
    m = re.search(r"(?m)^    environment:\n((?:      .*\n?)+)", block)
    assert m, "no environment mapping"
    env = {}
    for line in m.group(1).splitlines():
        key, sep, value = line.strip().partition(":")
        assert sep, line
        env[key.strip()] = value.strip().strip("\"'")
    return env


def test_compose_basic_shape():
    text = COMPOSE.read_text()
    assert "\t" not in text, "YAML forbids tabs"
    active = _active(text)
    assert re.match(r"(?s)\s*services:\n", active)
    router = _service_block(active, "router")
    assert re.search(r"(?m)^    image: eclipse/zenoh(:[\w.-]+)?$", router)
    assert '"7447:7447' in router
    bridge = _service_block(active, "mcu-bridge")
    assert re.search(r"(?m)^    build: \.$", bridge)
    assert "/dev/lgdxrobot2:/dev/lgdxrobot2" in bridge
    for block in (router, bridge):
        assert re.search(r"(?m)^    restart: unless-stopped$", block)
    assert re.search(r"(?m)^    stop_signal: SIGTERM$", bridge)


def test_compose_router_uses_the_router_config():
    router = _service_block(_active(COMPOSE.read_text()), "router")
    mount = re.search(r"- \./config/zenoh-router\.json5:(\S+?)(:ro)?$", router, re.M)
    assert mount, "router config not mounted"
    command = re.search(r"(?m)^    command: (\[.*\])$", router)
    assert command and json.loads(command.group(1)) == ["-c", mount.group(1)]


def test_compose_bridge_environment_gives_client_mode(tmp_path):
    text = COMPOSE.read_text()
    bridge = _service_block(_active(text), "mcu-bridge")
    env = _environment(bridge)
    assert env["MCU_BRIDGE_MODE"] == "client"
    assert env["MCU_BRIDGE_CONNECT"] == "tcp/router:7447"
    assert set(env) <= KNOWN_ENV
    mount = re.search(r"- \./config/mcu-bridge\.toml:(\S+?)(:ro)?$", bridge, re.M)
    assert mount
    command = re.search(r"(?m)^    command: (\[.*\])$", bridge)
    run_args = build_parser().parse_args(["run", *json.loads(command.group(1))])
    assert run_args.config == mount.group(1)
    # What the container gets: the sample TOML under the compose environment.
    cfg = load_config(argparse.Namespace(config=str(TOML)), env=env)
    assert cfg.zenoh.mode == "client"
    assert cfg.zenoh.connect == ["tcp/router:7447"]
    assert cfg.port == env.get("MCU_BRIDGE_PORT", "auto") != "auto"  # "auto" sees host names
    # An empty MCU_BRIDGE_LISTEN would be ignored, not clear the list: don't rely on it.
    assert env.get("MCU_BRIDGE_LISTEN", None) != ""


def test_compose_bridge_healthcheck_goes_through_the_router():
    bridge = _service_block(_active(COMPOSE.read_text()), "mcu-bridge")
    test = re.search(r"(?m)^      test: (\[.*\])$", bridge)
    assert test
    argv = json.loads(test.group(1))
    assert argv[:2] == ["CMD", "mcu-bridge"]
    args = build_parser().parse_args(argv[2:])
    assert args.command == "status" and args.connect == ["tcp/router:7447"]


def test_compose_shows_the_simulate_alternative():
    text = COMPOSE.read_text()
    commented = "\n".join(ln.lstrip()[1:] for ln in text.splitlines() if ln.lstrip().startswith("#"))
    m = re.search(r"command: (\[.*--simulate.*\])", commented)
    assert m, "commented --simulate example missing"
    args = build_parser().parse_args(["run", *json.loads(m.group(1))])
    assert args.simulate is True
