"""The registered stages, in pipeline order.

One module per stage; each defines ``STAGE`` (a :class:`pipeline.runner.stage.Stage`). A stage that is
not built yet is simply not listed. No stage imports another stage: they meet only through the
channels of a recording.
"""

from __future__ import annotations

import importlib

from pipeline.runner.stage import Stage

# Module names under stages/, in the order of the pipeline (the runner re-derives the order
# from reads/writes; this list only decides what exists and breaks ties).
MODULES: tuple[str, ...] = ("kinematics", "forces", "rmr", "strain", "maps")


def registry() -> list[Stage]:
    return [importlib.import_module(f"stages.{name}").STAGE for name in MODULES]
