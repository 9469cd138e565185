"""ROS 2 without ROS: the upstream agent's topics in rmw_zenoh's wire format.

- `names`: key expressions, liveliness tokens, QoS strings, GIDs (sans-IO)
- `attachment`: the per-sample attachment (sans-IO)
- `messages`: McuData -> CDR, subscribed CDR -> commands (sans-IO; rosbags)
- `adapter`: the thin Zenoh shell the bridge runs with `--ros2`

`messages` and `adapter` need the `ros2` extra (`pip install 'mcu-bridge[ros2]'`,
from a checkout `pip install '.[ros2]'`);
nothing here is imported unless ROS 2 is enabled.
"""
