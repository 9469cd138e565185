"""rmw_zenoh's wire names: data keys, liveliness tokens, QoS strings,
attachments, GIDs and type hashes, against values taken from ros2/rmw_zenoh's
sources and from published ROS 2 Jazzy values, and against zenoh-ros2-sdk
(tests/ros2_peer.py), an rmw_zenoh implementation that is not the project's.

Sources (ros2/rmw_zenoh, read at these commits):
- docs/design.md @ 2feea92b2e423b74ae2a4c0171c56ac851db45af: key expression
  format and examples, liveliness token format and examples, attachment layout.
- rmw_zenoh_cpp/src/detail/liveliness_utils.cpp @ 3411fdec149fe0c932f24d4d79ef908eb81d7482:
  TopicInfo (data key: domain / name without leading and trailing slashes /
  type / hash), Entity (token parts, mangle_name, GID = XXH3-128 of the
  token, low64 then high64), qos_to_keyexpr (fields equal to the default
  left empty; ':' between policies, ',' inside one).
- rmw_zenoh_cpp/src/detail/qos.cpp @ 1322545421bb9f937c9e91bb0d1edceb2d52186f:
  the defaults (keep last 42, reliable, volatile, infinite durations, automatic).
- rmw_zenoh_cpp/src/detail/attachment_helpers.cpp @ 534747dca92adf15e1b1b975123037ca278db5ba:
  zenoh-ext serialization of i64 sequence number, i64 timestamp, 16-byte GID.
The upstream agent (yukaitung/lgdxrobot2-ros2 @ b821040094dd2a93a109269a978fc65a4f44c23a,
lgdxrobot2_agent/src/sensors.cpp) declares every topic with
`rclcpp::SensorDataQoS().reliable()`.
"""

from __future__ import annotations

import struct
import subprocess
import sys

import pytest
import ros2_peer as rp
import xxhash
from zenoh_ros2_sdk.attachment import Attachment
from zenoh_ros2_sdk.entity import EndpointEntity, EntityKind, NodeEntity
from zenoh_ros2_sdk.keyexpr import (
    endpoint_liveliness_keyexpr,
    node_liveliness_keyexpr,
    topic_keyexpr,
)
from zenoh_ros2_sdk.qos import QosProfile
from zenoh_ros2_sdk.utils import ros2_to_dds_type

from mcu_bridge.ros2 import messages as m
from mcu_bridge.ros2.attachment import (
    SIZE,
    AttachmentError,
    decode_attachment,
    encode_attachment,
)
from mcu_bridge.ros2.graph import TF_QOS
from mcu_bridge.ros2.names import (
    AGENT_QOS,
    PUBLISHER,
    SUBSCRIPTION,
    NodeIdentity,
    Qos,
    data_keyexpr,
    dds_type_name,
    entity_gid,
    fully_qualified,
    mangle,
    normalize_namespace,
)

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"

# --- design.md's own examples -----------------------------------------------------


def test_data_keys_of_design_md_examples():
    assert data_keyexpr(0, "/chatter", "std_msgs/msg/String", STRING_HASH) == (
        "0/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    )
    assert data_keyexpr(0, "/robot1/chatter", "std_msgs/msg/String", STRING_HASH) == (
        "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    )


def test_tokens_of_design_md_examples():
    listener = NodeIdentity(domain_id=2, zid="aac3178e146ba6f1fc6e6a4085e77f21", namespace="/", name="listener")
    assert listener.node_token() == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    assert listener.entity_token(10, SUBSCRIPTION, "/chatter", "std_msgs/msg/String", STRING_HASH, Qos(depth=10)) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
        "std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,10:,:,:,,"
    )
    talker = NodeIdentity(domain_id=2, zid="8b20917502ee955ac4476e0266340d5c", namespace="/", name="talker")
    assert talker.entity_token(10, PUBLISHER, "/chatter", "std_msgs/msg/String", STRING_HASH, Qos(depth=7)) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        "std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,7:,:,:,,"
    )


# --- QoS strings ------------------------------------------------------------------


def test_qos_defaults_are_all_empty():
    assert Qos().to_keyexpr() == "::,:,:,:,,"


@pytest.mark.parametrize(
    "qos, text",
    [
        # SensorDataQoS().reliable(): keep last 5, reliable, volatile; the rest
        # are system defaults that rmw_zenoh replaces by its own (best_available_qos).
        (AGENT_QOS, "::,5:,:,:,,"),
        # tf2_ros' DynamicBroadcasterQoS: depth 100.
        (TF_QOS, "::,100:,:,:,,"),
        # rclcpp::SensorDataQoS() unmodified: best effort (2).
        (Qos(reliability=2, depth=5), "2::,5:,:,:,,"),
        (Qos(durability=1, depth=1), ":1:,1:,:,:,,"),
        (Qos(history=2), "::2,:,:,:,,"),
        (Qos(deadline=(1, 500)), "::,:1,500:,:,,"),
        (Qos(lifespan=(0, 5)), "::,:,:0,5:,,"),
        (Qos(liveliness=3, liveliness_lease_duration=(2, 0)), "::,:,:,:3,2,0"),
    ],
)
def test_qos_strings(qos, text):
    assert qos.to_keyexpr() == text


# --- the agent's entities -----------------------------------------------------------

ZID = "1f2e3d4c5b6a79881f2e3d4c5b6a7988"
ODOM_HASH = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"


def test_agent_tokens_without_namespace():
    node = NodeIdentity(domain_id=0, zid=ZID)
    assert node.node_token() == f"@ros2_lv/0/{ZID}/0/0/NN/%/%/lgdxrobot2_agent_node"
    odom = node.entity_token(1, PUBLISHER, fully_qualified("/", "agent/odom"), "nav_msgs/msg/Odometry", ODOM_HASH, AGENT_QOS)
    assert odom == (
        f"@ros2_lv/0/{ZID}/0/1/MP/%/%/lgdxrobot2_agent_node/%agent%odom/"
        f"nav_msgs::msg::dds_::Odometry_/{ODOM_HASH}/::,5:,:,:,,"
    )
    cmd = node.entity_token(4, SUBSCRIPTION, fully_qualified("/", "cmd_vel"), "geometry_msgs/msg/Twist", TWIST_HASH, AGENT_QOS)
    assert cmd == (
        f"@ros2_lv/0/{ZID}/0/4/MS/%/%/lgdxrobot2_agent_node/%cmd_vel/"
        f"geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}/::,5:,:,:,,"
    )


def test_agent_tokens_and_keys_in_a_namespace():
    ns = normalize_namespace("robot7/")
    assert ns == "/robot7"
    node = NodeIdentity(domain_id=42, zid=ZID, namespace=ns, name="agent")
    assert node.node_token() == f"@ros2_lv/42/{ZID}/0/0/NN/%/%robot7/agent"
    topic = fully_qualified(ns, "agent/odom")
    assert topic == "/robot7/agent/odom"
    assert data_keyexpr(42, topic, "nav_msgs/msg/Odometry", ODOM_HASH) == (
        f"42/robot7/agent/odom/nav_msgs::msg::dds_::Odometry_/{ODOM_HASH}"
    )
    assert node.entity_token(2, PUBLISHER, topic, "nav_msgs/msg/Odometry", ODOM_HASH, AGENT_QOS) == (
        f"@ros2_lv/42/{ZID}/0/2/MP/%/%robot7/agent/%robot7%agent%odom/"
        f"nav_msgs::msg::dds_::Odometry_/{ODOM_HASH}/::,5:,:,:,,"
    )
    # tf is absolute: a namespace does not move it.
    assert fully_qualified(ns, "/tf") == "/tf"


def test_names():
    assert dds_type_name("lgdxrobot2_msgs/msg/System") == "lgdxrobot2_msgs::msg::dds_::System_"
    assert mangle("/") == "%" and mangle("") == "%" and mangle("/a/b") == "%a%b"
    assert normalize_namespace("") == "/" and normalize_namespace("/") == "/"
    assert normalize_namespace("/a/b/") == "/a/b"
    for bad in ("1robot", "a b", "a/-x"):
        with pytest.raises(ValueError):
            normalize_namespace(bad)


def test_gid_is_xxh3_128_of_the_token_low_half_first():
    token = f"@ros2_lv/0/{ZID}/0/0/NN/%/%/lgdxrobot2_agent_node"
    v = xxhash.xxh3_128_intdigest(token.encode())
    low, high = v & (2**64 - 1), v >> 64
    assert entity_gid(token) == struct.pack("<QQ", low, high)
    assert len(entity_gid(token)) == 16 and entity_gid(token) != entity_gid(token + "x")


# --- attachments ----------------------------------------------------------------------


def test_attachment_layout():
    gid = bytes(range(16))
    att = encode_attachment(7, 1_700_000_000_123_456_789, gid)
    assert len(att) == SIZE == 33
    assert att[:8] == (7).to_bytes(8, "little")
    assert att[8:16] == (1_700_000_000_123_456_789).to_bytes(8, "little")
    assert att[16] == 0x10 and att[17:] == gid
    back = decode_attachment(att)
    assert (back.sequence_number, back.source_timestamp, back.gid) == (7, 1_700_000_000_123_456_789, gid)


@pytest.mark.parametrize(
    "data",
    [b"", b'{"seq":1}', bytes(32), bytes(34), bytes(16) + b"\x18" + bytes(16)],
)
def test_attachments_rmw_zenoh_would_not_read_are_refused(data):
    with pytest.raises(AttachmentError):
        decode_attachment(data)


def test_attachment_needs_a_16_byte_gid():
    with pytest.raises(ValueError):
        encode_attachment(1, 0, bytes(24))  # Humble's GID size


# --- type hashes ----------------------------------------------------------------------

#: Published ROS 2 Jazzy type hashes (`ros2 topic info --verbose` "Topic type
#: hash" on Jazzy, and share/<pkg>/msg/<Type>.json of the Jazzy packages;
#: std_msgs/String is also design.md's example).
JAZZY_HASHES = {
    "std_msgs/msg/String": STRING_HASH,
    "std_msgs/msg/Bool": "RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9",
    "geometry_msgs/msg/Twist": TWIST_HASH,
    "geometry_msgs/msg/TwistStamped": "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    "nav_msgs/msg/Odometry": ODOM_HASH,
    "sensor_msgs/msg/JointState": "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "sensor_msgs/msg/Imu": "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b",
    "sensor_msgs/msg/MagneticField": "RIHS01_e80f32f56a20486c9923008fc1a1db07bbb273cbbf6a5b3bfa00835ee00e4dff",
    "sensor_msgs/msg/BatteryState": "RIHS01_4bee5dfce981c98faa6828b868307a0a73f992ed0789f374ee96c8f840e69741",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
}


@pytest.mark.parametrize("type_name", sorted(JAZZY_HASHES))
def test_standard_type_hashes_are_jazzys(type_name):
    assert m.type_hash(type_name) == JAZZY_HASHES[type_name]


#: Every type the bridge speaks.
TOPIC_TYPES = [m.ODOM, m.SYSTEM, m.JOINT_STATES, m.IMU, m.MAG, m.TF, m.CMD_VEL, m.CMD_VEL_STAMPED, m.ESTOP]


@pytest.mark.parametrize("type_name", sorted(JAZZY_HASHES))
def test_the_sdk_computes_the_published_hashes_from_the_msg_files(type_name):
    # zenoh-ros2-sdk's own RIHS01 code over tests/ros2_msgs: checks those
    # files and that code, before the end-to-end tests rely on them.
    assert rp.type_hash(type_name) == JAZZY_HASHES[type_name]


def test_system_definition_is_upstreams():
    # tests/ros2_msgs/lgdxrobot2_msgs/msg/System.msg is upstream's text
    # (misspelt field included: it is part of the type, hence of its hash).
    assert m.SYSTEM_MSG.split() == rp.definition(m.SYSTEM_TYPE).split()


#: lgdxrobot2_msgs/msg/System from upstream's .msg text: not published
#: anywhere we could read; rosbags' hash_rihs01 (REP 2016) and zenoh-ros2-sdk's
#: RIHS01 code, which both give the published values above, agree on it.
SYSTEM_HASH = "RIHS01_b2967880081fdfb207be62a2d153116f615fa6a9c095662fccb2e0d81e972550"


def test_every_topic_type_hash_is_the_sdks():
    assert rp.type_hash(m.SYSTEM_TYPE) == SYSTEM_HASH
    for t in TOPIC_TYPES:
        assert m.type_hash(t.type_name) == rp.type_hash(t.type_name), t.type_name


def test_system_hash_pinned():
    assert m.type_hash(m.SYSTEM_TYPE) == SYSTEM_HASH


def test_every_entity_of_the_bridge_written_out():
    """The adapter's whole graph (2026-02 firmware, publish_tf on), each token
    written out from the formats in liveliness_utils.cpp, in declaration order."""
    from mcu_bridge.common.config import build_config
    from mcu_bridge.ros2.graph import entity_plan

    head = f"@ros2_lv/0/{ZID}/0"
    node = "%/%/lgdxrobot2_agent_node"
    q5, q100 = "::,5:,:,:,,", "::,100:,:,:,,"
    expected = [
        f"{head}/0/NN/{node}",
        f"{head}/1/MP/{node}/%agent%odom/nav_msgs::msg::dds_::Odometry_/{ODOM_HASH}/{q5}",
        f"{head}/2/MP/{node}/%joint_states/sensor_msgs::msg::dds_::JointState_/{JAZZY_HASHES['sensor_msgs/msg/JointState']}/{q5}",
        f"{head}/3/MP/{node}/%agent%system/lgdxrobot2_msgs::msg::dds_::System_/{SYSTEM_HASH}/{q5}",
        f"{head}/4/MP/{node}/%tf/tf2_msgs::msg::dds_::TFMessage_/{JAZZY_HASHES['tf2_msgs/msg/TFMessage']}/{q100}",
        f"{head}/5/MS/{node}/%cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}/{q5}",
        f"{head}/6/MS/{node}/%agent%software_emergency_stop/std_msgs::msg::dds_::Bool_/{JAZZY_HASHES['std_msgs/msg/Bool']}/{q5}",
        f"{head}/7/MP/{node}/%agent%imu/sensor_msgs::msg::dds_::Imu_/{JAZZY_HASHES['sensor_msgs/msg/Imu']}/{q5}",
        f"{head}/8/MP/{node}/%agent%mag/sensor_msgs::msg::dds_::MagneticField_/{JAZZY_HASHES['sensor_msgs/msg/MagneticField']}/{q5}",
    ]
    opts = build_config({"ros2.publish_tf": True}).ros2
    plan = entity_plan(opts, ZID, imu=True)
    assert [e.token for e in plan] == expected
    keys = {e.topic: e.key for e in plan if e.key}
    assert keys["/agent/odom"] == f"0/agent/odom/nav_msgs::msg::dds_::Odometry_/{ODOM_HASH}"
    assert keys["/tf"] == f"0/tf/tf2_msgs::msg::dds_::TFMessage_/{JAZZY_HASHES['tf2_msgs/msg/TFMessage']}"
    assert keys["/cmd_vel"] == f"0/cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}"
    # TwistStamped when asked, and the tf publisher only with publish_tf.
    stamped = entity_plan(build_config({"ros2.cmd_vel_stamped": True}).ros2, ZID, imu=False)
    assert [e.topic for e in stamped] == [None, "/agent/odom", "/joint_states", "/agent/system", "/cmd_vel", "/agent/software_emergency_stop"]
    assert "geometry_msgs::msg::dds_::TwistStamped_/" + JAZZY_HASHES["geometry_msgs/msg/TwistStamped"] in stamped[4].token


# --- against zenoh-ros2-sdk -------------------------------------------------------------


@pytest.mark.parametrize("topic", TOPIC_TYPES, ids=lambda t: t.type_name)
@pytest.mark.parametrize("namespace", ["/", "/robot7", "/fleet/robot7"])
def test_data_keys_are_the_sdks(topic, namespace):
    fq = fully_qualified(namespace, topic.name)
    h = m.type_hash(topic.type_name)
    assert data_keyexpr(3, fq, topic.type_name, h) == topic_keyexpr(3, fq, ros2_to_dds_type(topic.type_name), h)
    assert dds_type_name(topic.type_name) == ros2_to_dds_type(topic.type_name)


@pytest.mark.parametrize("namespace", ["/", "/robot7", "/fleet/robot7"])
def test_tokens_are_the_sdks(namespace):
    from mcu_bridge.common.config import build_config
    from mcu_bridge.ros2.graph import entity_plan

    opts = build_config({"ros2.publish_tf": True, "ros2.namespace": namespace, "ros2.domain_id": 7}).ros2
    plan = entity_plan(opts, ZID, imu=True)
    node = NodeEntity(domain_id=7, session_id=ZID, node_id=0, node_name="lgdxrobot2_agent_node", namespace=namespace)
    assert plan[0].token == node_liveliness_keyexpr(node)
    kinds = {PUBLISHER: EntityKind.PUBLISHER, SUBSCRIPTION: EntityKind.SUBSCRIPTION}
    for e in plan[1:]:
        qos = QosProfile(history_depth=100 if e.topic == "/tf" else 5).encode()
        h = m.type_hash(e.type_name)
        sdk = EndpointEntity(node, e.entity_id, kinds[e.kind], e.topic, ros2_to_dds_type(e.type_name), h, qos)
        assert e.token == endpoint_liveliness_keyexpr(sdk)
        assert e.key == topic_keyexpr(7, e.topic, ros2_to_dds_type(e.type_name), h)


def test_qos_strings_read_back_with_the_sdk():
    q = QosProfile.decode(AGENT_QOS.to_keyexpr())
    assert (q.reliability.name, q.durability.name, q.history_kind.name, q.history_depth) == ("RELIABLE", "VOLATILE", "KEEP_LAST", 5)
    assert QosProfile.decode(TF_QOS.to_keyexpr()).history_depth == 100
    best_effort = QosProfile.decode(Qos(reliability=2, durability=1, depth=1).to_keyexpr())
    assert (best_effort.reliability.name, best_effort.durability.name) == ("BEST_EFFORT", "TRANSIENT_LOCAL")


def test_attachments_are_the_sdks():
    gid = bytes(range(100, 116))
    ours = encode_attachment(7, 1_700_000_000_123_456_789, gid)
    assert ours == Attachment(sequence_id=7, timestamp_ns=1_700_000_000_123_456_789, gid=gid).to_bytes()
    back = Attachment.from_bytes(ours)
    assert (back.sequence_id, back.timestamp_ns, back.gid) == (7, 1_700_000_000_123_456_789, gid)
    sdk = rp.attachment(9, gid)
    assert decode_attachment(sdk).sequence_number == 9 and decode_attachment(sdk).gid == gid


def test_the_peer_never_imports_the_project():
    # The end-to-end tests' expectations come from it: it must not lean on
    # what it checks.
    code = "import sys, ros2_peer, ros2_controller; print(sorted(m for m in sys.modules if m.startswith('mcu_bridge')))"
    r = subprocess.run([sys.executable, "-c", code], cwd=rp.MSG_DIR.parent, capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
