"""Per-frame maths, no I/O: shared by the offline stages and live mode.

A kernel is the computation of a stage (inverse kinematics, filters, the elbow wrench, the
muscle solve, tendon strain, the maps) with its inputs as arrays and its models as arguments:
the offline stage (``stages/``) is a thin adapter that reads channels, calls the kernel and
builds the output channels, and live mode calls the same kernel one frame at a time. So the two
cannot drift apart: there is one path from a sample to a number.

What a kernel may import: numpy, scipy, and the project's vocabulary (:mod:`pipeline.errors`,
:mod:`pipeline.catalogue`, :mod:`pipeline.store.channel`) and other kernels. A kernel's inputs
are typed: the robot and brace as :class:`pipeline.kernels.elbow.Setup` (which a session
satisfies), a model as the runner's or live mode's ``LoadedModel``. The layers and what each may
import are ``tests/test_architecture.py``'s allow-list; the few kernels that still reach the
models layer are listed there until they take their inputs typed too.

This package's ``__init__`` imports nothing, so a stage's code version covers only the kernels
it uses (:mod:`pipeline.runner.codeversion`).
"""
