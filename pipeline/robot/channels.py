"""The robot's raw channels, as the ROS 2 ingest and live mode record them and the forces stage
reads them: the catalogue's specs (:data:`pipeline.catalogue.ROBOT_RAW`) with what the catalogue
leaves open filled in for the LBR (its joints A1..A7) and the attributes every recording of them
carries.

``JOINT_POSITION``, ``WRENCH`` and ``EXTERNAL_TORQUE`` are the channels' topics, ``RAW`` maps each
to its :class:`RawChannel`.
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline import catalogue
from pipeline.catalogue import ChannelSpec
from pipeline.kernels.lbr import JOINTS

JOINT_POSITION = catalogue.JOINT_POSITION.topic
WRENCH = catalogue.WRENCH.topic
EXTERNAL_TORQUE = catalogue.EXTERNAL_TORQUE.topic
WRENCH_NAMES: tuple[str, ...] = catalogue.WRENCH.names or ()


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


def _raw(spec: ChannelSpec, fixed: tuple[tuple[str, str], ...] = ()) -> RawChannel:
    """A catalogue spec as recorded from the LBR: names A1..A7 where the spec leaves them to the
    source, a unit per name, and the spec's description among the fixed attributes."""
    names = spec.names if spec.names is not None else JOINTS
    units = (spec.units,) * len(names) if isinstance(spec.units, str) else spec.units
    if units is None or len(units) != len(names):
        raise ValueError(f"channel {spec.topic}: the catalogue gives no unit per name")
    return RawChannel(spec.topic, spec.schema, names, tuple(units), fixed + (("description", spec.description),))


RAW = {
    JOINT_POSITION: _raw(catalogue.JOINT_POSITION),
    WRENCH: _raw(catalogue.WRENCH, (("frame", "lbr_link_ee"),)),
    EXTERNAL_TORQUE: _raw(catalogue.EXTERNAL_TORQUE),
}
