"""The [ros2] options through every layer: TOML table, MCU_BRIDGE_ROS2_*
environment, flags, and ROS_DOMAIN_ID as the domain's default."""

from __future__ import annotations

import argparse

import pytest

from mcu_bridge.common.config import (
    OPTIONS_BY_NAME,
    ConfigError,
    add_run_arguments,
    build_config,
    load_config,
)


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_run_arguments(p)
    return p.parse_args(list(argv))


def test_defaults_are_the_issues():
    r = build_config({}).ros2
    assert (r.enabled, r.domain_id, r.namespace, r.node_name) == (False, 0, "", "lgdxrobot2_agent_node")
    assert (r.frame_odom, r.frame_base, r.publish_tf, r.cmd_vel_stamped) == ("odom", "base_link", False, False)


def test_env_names_keep_the_table():
    assert OPTIONS_BY_NAME["ros2.enabled"].env == "MCU_BRIDGE_ROS2_ENABLED"
    assert OPTIONS_BY_NAME["ros2.domain_id"].env == "MCU_BRIDGE_ROS2_DOMAIN_ID"
    assert OPTIONS_BY_NAME["ros2.cmd_vel_stamped"].env == "MCU_BRIDGE_ROS2_CMD_VEL_STAMPED"
    assert OPTIONS_BY_NAME["ros2.enabled"].flag == "--ros2"


def test_toml_env_and_flags_layer(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[ros2]\nenabled = true\nnamespace = "robot1"\nnode_name = "agent"\npublish_tf = true\n')
    cfg = load_config(argparse.Namespace(config=str(f)), env={})
    assert cfg.ros2.enabled and cfg.ros2.namespace == "robot1" and cfg.ros2.node_name == "agent" and cfg.ros2.publish_tf
    env = {"MCU_BRIDGE_CONFIG": str(f), "MCU_BRIDGE_ROS2_NAMESPACE": "robot2", "MCU_BRIDGE_ROS2_CMD_VEL_STAMPED": "yes"}
    cfg = load_config(None, env=env)
    assert cfg.ros2.namespace == "robot2" and cfg.ros2.cmd_vel_stamped  # env over file
    cfg = load_config(parse("--ros2-namespace", "robot3", "--ros2-domain-id", "12"), env=env)
    assert cfg.ros2.namespace == "robot3" and cfg.ros2.domain_id == 12  # flags over env
    assert load_config(parse("--ros2"), env={}).ros2.enabled


def test_domain_defaults_to_ros_domain_id():
    assert load_config(None, env={"ROS_DOMAIN_ID": "42"}).ros2.domain_id == 42
    assert load_config(None, env={"ROS_DOMAIN_ID": "42", "MCU_BRIDGE_ROS2_DOMAIN_ID": "3"}).ros2.domain_id == 3
    assert load_config(parse("--ros2-domain-id", "5"), env={"ROS_DOMAIN_ID": "42"}).ros2.domain_id == 5
    with pytest.raises(ConfigError, match="ROS_DOMAIN_ID"):
        load_config(None, env={"ROS_DOMAIN_ID": "seven"})


@pytest.mark.parametrize(
    "values, text",
    [
        ({"ros2.domain_id": -1}, "domain_id"),
        ({"ros2.domain_id": 233}, "domain_id"),
        ({"ros2.node_name": "1agent"}, "node_name"),
        ({"ros2.node_name": "a-b"}, "node_name"),
        ({"ros2.namespace": "robot 1"}, "namespace"),
        ({"ros2.frame_base": ""}, "frame_base"),
        ({"ros2.enabled": "yes"}, "ros2.enabled"),
        ({"ros2.nope": 1}, "nope"),
    ],
)
def test_bad_values_are_one_clear_error(values, text):
    with pytest.raises(ConfigError, match=text):
        build_config(values)


def test_unknown_key_in_the_table(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[ros2]\ndomain = 3\n")
    with pytest.raises(ConfigError, match="unknown option 'ros2.domain'"):
        load_config(argparse.Namespace(config=str(f)), env={})


def test_docs_ros2_run_lines_parse_to_a_ros2_config():
    import re
    import shlex
    from pathlib import Path

    from mcu_bridge.cli.main import build_parser

    doc = (Path(__file__).resolve().parent.parent / "docs" / "ros2.md").read_text()
    lines = [re.sub(r"\s+#.*$", "", x).strip() for x in doc.splitlines()]
    runs = [x for x in lines if x.startswith("mcu-bridge run ")]
    assert runs
    for line in runs:
        args = build_parser().parse_args(shlex.split(line)[1:])
        cfg = load_config(args, env={})
        assert cfg.ros2.enabled and cfg.zenoh.mode == "client" and cfg.zenoh.connect
