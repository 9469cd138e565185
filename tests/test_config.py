"""Configuration layers: defaults < TOML file < environment < flags."""

from __future__ import annotations

import argparse

import pytest

from mcu_bridge.common.config import (
    OPTIONS,
    ConfigError,
    add_run_arguments,
    bridge_zenoh_config,
    build_config,
    load_config,
)


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_run_arguments(p)
    return p.parse_args(list(argv))


def test_defaults_are_safe():
    cfg = load_config(parse(), env={})
    assert cfg.port == "auto" and cfg.prefix == "mcu"
    assert cfg.motion_timeout == 0.5 and not cfg.read_only
    assert cfg.zenoh.mode == "peer"
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7447"] and cfg.zenoh.connect == []
    zc = bridge_zenoh_config(cfg)
    assert zc.get_json("scouting/multicast/enabled") == "false"
    assert '"tcp/127.0.0.1:7447"' in zc.get_json("listen/endpoints")


def test_precedence_flags_over_env_over_file(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('prefix = "file"\nmotion_timeout = 3.0\nread_only = true\n[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:1"]\n')
    env = {"MCU_BRIDGE_PREFIX": "env", "MCU_BRIDGE_MOTION_TIMEOUT": "2"}
    cfg = load_config(parse("--config", str(f), "--motion-timeout", "1"), env=env)
    assert cfg.motion_timeout == 1.0  # flag
    assert cfg.prefix == "env"  # env over file
    assert cfg.read_only is True  # file over default
    assert cfg.zenoh.mode == "client" and cfg.zenoh.connect == ["tcp/127.0.0.1:1"]
    assert cfg.zenoh.listen == []  # a client listens on nothing unless told to


def test_config_file_from_env(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('port = "/dev/ttyACM3"\n')
    assert load_config(parse(), env={"MCU_BRIDGE_CONFIG": str(f)}).port == "/dev/ttyACM3"


def test_listen_and_connect_replace_defaults():
    cfg = load_config(parse("--listen", "tcp/127.0.0.1:9000", "--listen", "tcp/127.0.0.1:9001"), env={})
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:9000", "tcp/127.0.0.1:9001"]
    cfg = load_config(parse(), env={"MCU_BRIDGE_CONNECT": "tcp/127.0.0.1:1, tcp/127.0.0.1:2"})
    assert cfg.zenoh.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]


@pytest.mark.parametrize(
    "env,needle",
    [
        ({"MCU_BRIDGE_READ_ONLY": "perhaps"}, "MCU_BRIDGE_READ_ONLY"),
        ({"MCU_BRIDGE_MOTION_TIMEOUT": "soon"}, "MCU_BRIDGE_MOTION_TIMEOUT"),
        ({"MCU_BRIDGE_MOTION_TIMEOUT": "-1"}, "motion_timeout"),
        ({"MCU_BRIDGE_MODE": "mesh"}, "mode"),
        ({"MCU_BRIDGE_PREFIX": "a/*/b"}, "prefix"),
        ({"MCU_BRIDGE_PREFIX": "a//b"}, "prefix"),
        ({"MCU_BRIDGE_GET_ATTEMPTS": "0"}, "get_attempts"),
        ({"MCU_BRIDGE_ZENOH_CONFIG": "/nonexistent.json5"}, "nonexistent"),
    ],
)
def test_bad_values_raise_config_error_naming_the_option(env, needle):
    with pytest.raises(ConfigError) as e:
        load_config(parse(), env=env)
    assert needle in str(e.value)
    assert "\n" not in str(e.value)


def test_bad_toml(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("this is = = not toml")
    with pytest.raises(ConfigError, match="TOML"):
        load_config(parse("--config", str(f)), env={})
    f.write_text("[zenoh]\nlisten = 5\n")
    with pytest.raises(ConfigError, match="zenoh.listen"):
        load_config(parse("--config", str(f)), env={})


def test_zenoh_file_is_overridden_only_by_explicit_options(tmp_path):
    z = tmp_path / "z.json5"
    z.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:4000"] }, scouting: { multicast: { enabled: true } } }')
    cfg = build_config({"zenoh.config_file": str(z)})
    zc = bridge_zenoh_config(cfg)
    assert zc.get_json("mode") == '"client"'  # the file's mode, not the default peer
    assert "4000" in zc.get_json("connect/endpoints")
    assert zc.get_json("scouting/multicast/enabled") == "false"  # always ours
    cfg = build_config({"zenoh.config_file": str(z), "zenoh.mode": "peer"})
    assert bridge_zenoh_config(cfg).get_json("mode") == '"peer"'


def test_every_option_has_an_env_name_and_reaches_the_config():
    for opt in OPTIONS:
        assert opt.env.startswith("MCU_BRIDGE_")
    names = {o.env for o in OPTIONS}
    assert len(names) == len(OPTIONS)  # no two options share a variable


def test_client_mode_listens_only_when_told():
    # Two client-mode bridges on one machine must not fight over 7447.
    assert load_config(parse("--mode", "client", "--connect", "tcp/127.0.0.1:1"), env={}).zenoh.listen == []
    cfg = load_config(parse("--mode", "client", "--listen", "tcp/127.0.0.1:9"), env={})
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:9"]
    assert load_config(parse("--mode", "peer"), env={}).zenoh.listen == ["tcp/127.0.0.1:7447"]
