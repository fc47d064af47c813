"""Per-frame maths, no I/O: shared by the offline stages and live mode.

A kernel is the computation of a stage (inverse kinematics, filters, the elbow wrench, the
muscle solve, tendon strain, the maps) with its inputs as arrays and its models as arguments:
the offline stage (``stages/``) is a thin adapter that reads channels, calls the kernel and
builds the output channels, and live mode calls the same kernel one frame at a time. So the two
cannot drift apart: there is one path from a sample to a number.

What a kernel may import: numpy, scipy, opensim (on a model it is given), and the project's own
pure modules (:mod:`pipeline.errors`, :mod:`pipeline.catalogue`, :mod:`pipeline.store.channel`,
:mod:`pipeline.kernels.dsp`, :mod:`pipeline.kernels.kalman`, :mod:`pipeline.models.model` for its types, the robot's
geometry under :mod:`pipeline.robot`, other kernels). What it may not: anything that opens a
file or a recording or loads a model (:mod:`pipeline.recording`, :mod:`pipeline.models.data`,
:mod:`pipeline.runner.resources`, :mod:`pipeline.runner.run`, the loaders of :mod:`pipeline.models.model`), the
stage machinery, live mode, the views and the CLI (``tests/test_architecture.py`` checks it).
A model comes in as a :class:`pipeline.runner.resources.LoadedModel` (or its ``.model`` and
``.state``), provided by the runner or live mode.

This package's ``__init__`` imports nothing, so a stage's code version covers only the kernels
it uses (:mod:`pipeline.runner.codeversion`).
"""
