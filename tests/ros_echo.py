"""Echo every eclips_msgs type from /echo/in/<Type> to /echo/out/<Type> (test helper process)."""
import sys

import rclpy
from rclpy.node import Node

from eclips_common.qos import LOOP_QOS
import eclips_msgs.msg as m

TYPES = [m.OpdFrame, m.WfsFrame, m.ModalVector, m.DmCommand, m.DmSurface, m.DmState, m.LoopStatus, m.LoopEvent]


def main():
    rclpy.init()
    node = Node("echo")
    for t in TYPES:
        pub = node.create_publisher(t, f"/echo/out/{t.__name__}", LOOP_QOS)
        node.create_subscription(t, f"/echo/in/{t.__name__}", pub.publish, LOOP_QOS)
    print("ready", flush=True)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
