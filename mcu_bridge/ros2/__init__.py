"""ROS 2 without ROS: the upstream agent's topics in rmw_zenoh's wire format.

- `names`: key expressions, liveliness tokens, QoS strings, GIDs (sans-IO)
- `attachment`: the per-sample attachment (sans-IO)
- `messages`: McuData -> CDR, subscribed CDR -> commands (sans-IO; rosbags)
- `graph`: which entities the bridge declares, and its node identity (sans-IO)
- `acl`: the key expressions a secure router's policy gives a robot and the
  `ros` role (sans-IO; `fleet/` imports it)
- `adapter`: the thin Zenoh shell the bridge runs with `--ros2`

`messages` and `adapter` need the `ros2` extra (`pip install 'mcu-bridge[ros2]'`,
from a checkout `pip install '.[ros2]'`); the daemon imports them only when
ROS 2 is enabled.
"""
