"""Benchmarks: ours side by side with a baseline, in the same run, as ratios and percentiles.

- :mod:`.throughput`: frames per second of the kinematics and rmr stages' frame loops against
  OpenSim's IK tool and the seed's RMR (``pipeline bench kinematics|rmr``);
- :mod:`.probes`: the machine's own wake-up latency, the floor under live mode's
  (``pipeline bench wakeups``), and the probes that run beside a live run;
- :mod:`.holds`: a live run's stalls and the host's holds of every core, set side by side;
- :mod:`.live_latency`: live mode's latency against the one-process frame loop (``pipeline bench live``).

``pipeline bench session`` (every command of a session in its own process) is
:mod:`pipeline.reports.bench.session`.
"""

from pipeline.reports.bench.holds import MACHINE_HOLD_MS, PROBE_BLINK_S, attribute_stalls, host_holds, machine_holds
from pipeline.reports.bench.live_latency import live
from pipeline.reports.bench.throughput import kinematics, rmr
from pipeline.reports.bench.probes import HELD_MS, MAX_HELD, WakeupProbe, hold_episodes, side_by_side, wakeups

__all__ = ["HELD_MS", "MACHINE_HOLD_MS", "MAX_HELD", "PROBE_BLINK_S", "WakeupProbe", "attribute_stalls",
           "hold_episodes", "host_holds", "kinematics", "live", "machine_holds", "rmr", "side_by_side", "wakeups"]
