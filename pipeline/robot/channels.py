"""The robot's raw channels, as the ROS 2 ingest and live mode record them and the forces stage
reads them: one description of each (topic, schema, names, units, fixed attributes)."""

from __future__ import annotations

from dataclasses import dataclass

from .lbr import JOINTS

JOINT_POSITION = "/robot/joint_position"
WRENCH = "/robot/wrench"
EXTERNAL_TORQUE = "/robot/external_torque"
WRENCH_NAMES = ("force_x", "force_y", "force_z", "torque_x", "torque_y", "torque_z")


@dataclass(frozen=True)
class RawChannel:
    topic: str
    schema: str
    names: tuple[str, ...]
    units: tuple[str, ...]
    fixed: tuple[tuple[str, str], ...]  # attributes true of every recording of it

    def attrs(self, sample_rate_hz: float | None, source_topic: str | None) -> dict[str, str]:
        """Its attributes: the sample rate (Hz) and the ROS 2 topic it came from, where known."""
        out = {} if sample_rate_hz is None else {"sample_rate_hz": f"{sample_rate_hz:g}"}
        if source_topic:
            out["source_topic"] = source_topic
        return {**out, **dict(self.fixed)}


RAW = {
    JOINT_POSITION: RawChannel(JOINT_POSITION, "pipeline.GeneralizedCoordinates", JOINTS, ("rad",) * 7,
                               (("description", "iiwa joint angles as measured"),)),
    WRENCH: RawChannel(WRENCH, "pipeline.Wrench", WRENCH_NAMES, ("N",) * 3 + ("N m",) * 3,
                       (("frame", "lbr_link_ee"),
                        ("description", "external wrench on the robot at the flange, flange coordinates"))),
    EXTERNAL_TORQUE: RawChannel(EXTERNAL_TORQUE, "pipeline.JointTorques", JOINTS, ("N m",) * 7,
                                (("description", "the driver's estimate of the external joint torques"),)),
}
