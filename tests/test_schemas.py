"""The committed schemas/ folder is what `mcu-bridge schema` writes today."""

from __future__ import annotations

import json
from pathlib import Path

from mcu_bridge.cli.main import main
from mcu_bridge.common.schemas import schemas
from mcu_bridge.protocol import COMMANDS

ROOT = Path(__file__).resolve().parent.parent


def test_committed_schemas_match_the_code(tmp_path):
    assert main(["schema", "--out", str(tmp_path)]) == 0
    fresh = {p.name: p.read_text() for p in tmp_path.glob("*.json")}
    committed = {p.name: p.read_text() for p in (ROOT / "schemas").glob("*.json")}
    assert fresh.keys() == committed.keys(), "run `mcu-bridge schema` and commit schemas/"
    stale = [name for name in fresh if fresh[name] != committed[name]]
    assert not stale, f"stale schemas (run `mcu-bridge schema`): {stale}"


def test_a_schema_for_every_payload_command_and_reply():
    names = set(schemas())
    assert {f"command.{n}" for n in COMMANDS} <= names
    assert {"message.data", "message.serial_number", "message.pid", "message.mag_calibration"} <= names
    assert {"status", "reply.error", "reply.ok"} <= names


def test_schema_states_the_rules():
    motor = schemas()["command.motor"]
    text = json.dumps(motor)
    assert '"maximum": 3' in text and '"minimum": 0' in text
    defs = motor.get("$defs", {})
    props = defs["Motor"]["properties"] if "Motor" in defs else motor["properties"]
    assert set(props) == {"motor", "velocity"}
    err = schemas()["reply.error"]
    assert "invalid_request" in json.dumps(err) and "not_connected" in json.dumps(err)
