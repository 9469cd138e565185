"""A stand-in ROS 2 controller in its own process: publishes
geometry_msgs/Twist on cmd_vel through zenoh-ros2-sdk (ros2_peer.py, an
rmw_zenoh implementation that is not the project's), until it is killed.

`python tests/ros2_controller.py ENDPOINT DOMAIN X Y ROTATION RATE_HZ [NAMESPACE]`
ENDPOINT may also be a Zenoh config file (`*.json5`, e.g. a fleet identity's
from `mcu-bridge certs issue`); NAMESPACE puts the node and its cmd_vel
there. Prints "publishing" after the first sample."""

from __future__ import annotations

import sys
import time


def main() -> int:
    from ros2_peer import Peer

    endpoint, domain = sys.argv[1], int(sys.argv[2])
    x, y, rot, rate = (float(a) for a in sys.argv[3:7])
    namespace = "/" + sys.argv[7].strip("/") if len(sys.argv) > 7 else "/"
    topic = namespace.rstrip("/") + "/cmd_vel"
    peer = Peer(endpoint, domain)
    pub = peer.publisher(topic, "geometry_msgs/msg/Twist", node="teleop", namespace=namespace)
    V = peer.types["geometry_msgs/msg/Vector3"]
    linear, angular = V(x=x, y=y, z=0.0), V(x=0.0, y=0.0, z=rot)
    while True:
        pub.publish(linear=linear, angular=angular)
        if pub.sequence_number == 1:
            print("publishing", flush=True)
        time.sleep(1.0 / rate)


if __name__ == "__main__":
    sys.exit(main())
