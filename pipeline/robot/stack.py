"""What each release of the lbr_fri_ros2_stack puts in a bag, where the releases differ.

Read from lbr-stack/lbr_fri_ros2_stack at ``rolling`` 218d723f and at the latest release tag
``humble-v2.1.2`` 055f1f8f (every earlier release tag agrees with humble-v2.1.2 on these three):

- the controller_manager's ``update_rate`` (``lbr_ros2_control/config/lbr_controllers.yaml``):
  100 Hz on rolling, 200 Hz in the release;
- the joint names (``lbr_description/urdf/iiwa7/iiwa7_description.xacro`` and the other models'):
  ``<robot_name>_A1`` .. on rolling (the prefix came in a commit of 2024-10-19 that no release
  tag contains), ``A1`` .. in the release;
- the frame of the estimated wrench (``force_torque_broadcaster.frame_id`` in
  ``lbr_controllers.yaml``): ``<robot_name>_link_ee`` on rolling, ``<robot_name>/link_ee`` in the
  release.

The topics are the same in both (``/<robot_name>/state``, ``/<robot_name>/joint_states``,
``/<robot_name>/force_torque_broadcaster/wrench``), and so are the message types. The reader takes
either convention from any bag (:mod:`pipeline.sources.ros2`); the simulator writes either.
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.kernels.lbr import JOINTS


@dataclass(frozen=True)
class Release:
    name: str
    rate_hz: float  # the controller_manager's default update_rate
    prefixed_joints: bool  # <robot_name>_A1 .. rather than A1 ..
    wrench_frame: str  # with {robot_name} for the namespace
    ros_distro: str  # the distribution a lab runs it on, for a bag's metadata.yaml

    def joint_names(self, robot_name: str) -> tuple[str, ...]:
        return tuple(f"{robot_name}_{j}" for j in JOINTS) if self.prefixed_joints else JOINTS

    def frame(self, robot_name: str) -> str:
        return self.wrench_frame.format(robot_name=robot_name)


RELEASES = {
    "rolling": Release("rolling", 100.0, True, "{robot_name}_link_ee", "jazzy"),
    "humble-v2.1.2": Release("humble-v2.1.2", 200.0, False, "{robot_name}/link_ee", "humble"),
}
