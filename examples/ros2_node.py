"""A ROS 2 node that runs a vtdex policy on a robot: ``vtpolicy.Runtime`` fed by topics, stepped at 15 Hz.

UNTESTED in this repository: rclpy is not installable from PyPI (it comes with a ROS 2 distribution), so no
test or CI job runs this file; ``vtpolicy replay`` over a recording runs the same runtime (docs/deploy.md).

Subscribes to a ``sensor_msgs/CompressedImage`` camera, a tactile topic (``vtdex_msgs/Tactile``, stamped;
or ``std_msgs/Float32MultiArray``, which has no header: stamped on receipt) and ``sensor_msgs/JointState``
(the sim hand's or the Shadow Hand's joint names, ``schemas/hand_joints.json``); steps on a 15 Hz timer and
publishes the 20 targets as ``sensor_msgs/JointState`` named ``target_00`` .. ``target_19``: each actuator's
target normalised to [-1, 1] over its range (the robot's driver maps them to radians).

    python examples/ros2_node.py --ros-args -p policy:=runs/student -p task:=lever \\
        -p camera:=/camera/color/image_raw/compressed -p tactile:=/glove/tactile -p tactile_type:=vtdex \\
        -p joints:=/joint_states -p targets:=/policy/joint_targets

Header stamps and the timer's ``now`` must be on one clock (ROS time: the drivers' and this node's). The
default single-threaded executor runs the callbacks one at a time: the runtime is not thread-safe, so give a
multi-threaded executor a lock around it.
"""

from __future__ import annotations

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CompressedImage, JointState
from std_msgs.msg import Float32MultiArray

from vtpolicy.runtime import Runtime


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


class PolicyNode(Node):
    def __init__(self) -> None:
        super().__init__("vtdex_policy")

        def param(name, default):
            return self.declare_parameter(name, default).value

        names = list(param("joint_names", [""]))  # empty: the policies' order, schemas/hand_joints.json
        self.rt = Runtime(param("policy", ""), param("task", "lever"), [n for n in names if n] or None,
                          layout=param("layout", "glove20"), tolerance_s=param("tolerance_s", 0.2),
                          smoothing=param("smoothing", 0.0), jpeg_quality=param("jpeg_quality", 0) or None)
        self.frame: CompressedImage | None = None
        self.pub = self.create_publisher(JointState, param("targets", "/policy/joint_targets"), 10)
        qos = qos_profile_sensor_data
        self.create_subscription(CompressedImage, param("camera", "/camera/color/image_raw/compressed"), self.on_image, qos)
        self.create_subscription(JointState, param("joints", "/joint_states"), self.on_joints, qos)
        if param("tactile_type", "float32") == "vtdex":
            # the repository's schemas/msg/vtdex_msgs, built in your colcon workspace
            from vtdex_msgs.msg import Tactile

            self.create_subscription(Tactile, param("tactile", "/glove/tactile"), self.on_tactile, qos)
        else:
            self.create_subscription(Float32MultiArray, param("tactile", "/glove/tactile"), self.on_tactile_array, qos)
        self.create_timer(1.0 / param("rate_hz", 15.0), self.tick)

    def now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def on_image(self, msg: CompressedImage) -> None:
        self.frame = msg  # decoded at the step: a 30 fps camera's frames between two steps are never used

    def on_tactile(self, msg) -> None:
        self.rt.tactile(stamp_ns(msg.header), np.asarray(msg.raw, np.float32))

    def on_tactile_array(self, msg: Float32MultiArray) -> None:
        self.rt.tactile(self.now_ns(), np.asarray(msg.data, np.float32))  # no header: the time it arrived

    def on_joints(self, msg: JointState) -> None:
        self.rt.joints(stamp_ns(msg.header), list(msg.name), msg.position, msg.velocity)

    def tick(self) -> None:
        if self.frame is not None:
            msg, self.frame = self.frame, None
            try:
                self.rt.image(stamp_ns(msg.header), bytes(msg.data), msg.format)  # free text: read as ingest does
            except ValueError as exc:  # an undecodable frame: the step holds once the last one is stale
                self.get_logger().warning(str(exc), throttle_duration_sec=1.0)
        now = self.now_ns()
        cmd = self.rt.step(now)
        if cmd.held:
            self.get_logger().warning(f"holding: {cmd.why}", throttle_duration_sec=1.0)
        if cmd.targets is None:  # nothing sent before the first complete observation
            return
        out = JointState()
        out.header.stamp.sec, out.header.stamp.nanosec = divmod(now, 1_000_000_000)
        out.header.frame_id = "policy"
        out.name = [f"target_{i:02d}" for i in range(len(cmd.targets))]
        out.position = [float(x) for x in cmd.targets]
        self.pub.publish(out)


def main() -> None:
    rclpy.init()
    node = PolicyNode()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
