"""The registered stages, in pipeline order.

One module per stage; each defines ``STAGE`` (a :class:`pipeline.runner.stage.Stage`). A stage that is
not built yet is simply not listed. No stage imports another stage: they meet only through the
channels of a recording.

A plugin adds stages without editing this package: ``$PIPELINE_STAGES`` names further modules
(comma-separated, importable: on ``sys.path``), each defining ``STAGE``, registered after the
built-in ones. Read at every call, from the environment, so that worker processes (which inherit
it) have the registry their parent has. A plugin module names its channels with
:func:`pipeline.catalogue.register` when it is imported.
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

from pipeline.errors import PipelineError
from pipeline.runner.stage import Stage

# Module names under stages/, in the order of the pipeline (the runner re-derives the order
# from reads/writes; this list only decides what exists and breaks ties).
MODULES: tuple[str, ...] = ("kinematics", "forces", "rmr", "strain", "maps", "guidance")
ENV_VAR = "PIPELINE_STAGES"


def plugin_modules() -> tuple[str, ...]:
    """The module names ``$PIPELINE_STAGES`` gives, in its order (empty items skipped)."""
    return tuple(name for name in (part.strip() for part in os.environ.get(ENV_VAR, "").split(",")) if name)


def registry() -> list[Stage]:
    stages = [importlib.import_module(f"stages.{name}").STAGE for name in MODULES]
    for name in plugin_modules():
        stage = _plugin_stage(name)
        taken = next((s for s in stages if s.name == stage.name), None)
        if taken is not None:
            # Two stages of one name: --stage, --set and provenance could not tell them apart.
            raise PipelineError(f"${ENV_VAR}: module {name!r}: stage {stage.name!r} is already registered "
                                f"(by {taken.run.__module__})")
        stages.append(stage)
    return stages


def _plugin_stage(name: str) -> Stage:
    # Plain PipelineError, as for the other variables ($PIPELINE_DATA, $PIPELINE_RECORDINGS): no
    # kind of errors.py is about the environment (SettingError: a session's, OptionError: a flag's).
    try:
        module: ModuleType = importlib.import_module(name)
    except Exception as exc:  # anything the plugin's import raises, its own catalogue.register's refusal too
        raise PipelineError(f"${ENV_VAR}: module {name!r} cannot be imported "
                            f"({type(exc).__name__}: {exc})") from exc
    stage = getattr(module, "STAGE", None)
    if not isinstance(stage, Stage):
        what = "defines no STAGE" if stage is None else f"its STAGE is a {type(stage).__name__}, not a Stage"
        raise PipelineError(f"${ENV_VAR}: module {name!r} {what}")
    return stage


def stage(name: str) -> Stage:
    """The registered stage called ``name`` (a KeyError names the ones there are): how code outside
    ``stages/`` picks a stage, so that it meets stages only through the registry."""
    found = {s.name: s for s in registry()}
    if name not in found:
        raise KeyError(f"no stage {name!r} (stages: {', '.join(found)})")
    return found[name]
