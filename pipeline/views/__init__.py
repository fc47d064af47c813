"""What people look at: figures and viewer recordings made from recordings and tables.

The Rerun view of a recording (.rrd): the shoulder, the muscles and the strain maps on one
timeline, with a saved layout (blueprint). Timelines: ``time`` (the recording's own clock, s) and
``frame`` (index of the kinematics frame). Entity paths (docs/guide/viewing.md; colours are
fixed so every recording looks alike):

- ``/shoulder/bones/<body>``: the model's bone meshes (Geometry/*.vtp, scaled as in the model),
  each placed by its body's pose in ground per frame; bone colour.
- ``/shoulder/muscles``: one line strip per muscle, its path through the wrap points, coloured
  by activation (grey at 0 to red at 1, :func:`pipeline.views.style.activation_colors`).
- ``/shoulder/gh_force``: the force of the humerus on the glenoid, an arrow from the humeral head
  centre (1 mm per 5 N); green inside the cone, red outside.
- ``/shoulder/glenoid_cone``: the stability cone (apex the humeral head centre, axis towards the
  glenoid centre, half-angle the solver's limit).
- ``/shoulder/elbow_force``: robot sessions: the interaction force at the elbow (1 mm per 0.5 N).
- ``/plots/gh_angles/<coordinate>``, ``/plots/activation/<muscle>``, ``/plots/strain/<element>``
  (and ``/plots/strain/threshold``), ``/plots/gh_cone/{angle,limit}``, ``/plots/solver/...``:
  time series.
- ``/maps/<element>`` and ``/maps/max``: the active strain map (RGB, viridis on a fixed scale,
  rows shoulder elevation descending, columns plane of elevation) with ``.../pose`` marking the
  current pose; ``/maps/legend``: the colour scale and axes (Rerun's colour-mapped images show
  no legend, so one is rendered).
- ``/events``: infeasible frames, threshold crossings, wrap repairs in use, frames off the grid.
- ``/<topic>/<name>``: a plugin stage's channels whose catalogue ``view`` is ``series``: time series.

The modules:

- :mod:`~pipeline.views.offline`: the offline view, a sink with provenance (``VIEW``), written window
  by window with the 3-D scene sampled ahead in worker processes (:mod:`~pipeline.views.sampler`);
- :mod:`~pipeline.views.live`: ``LiveView``, the view that grows while a live session runs;
- :mod:`~pipeline.views.batch`: the logging both share, one function per kind of data, with
  :mod:`~pipeline.views.shapes` (the 3-D drawings), :mod:`~pipeline.views.events` and
  :mod:`~pipeline.views.timeline`;
- :mod:`~pipeline.views.scene`: the OpenSim geometry at given poses;
- :mod:`~pipeline.views.style`: colours, scales, the legend and the layout;
- :mod:`~pipeline.views.viewer`: the native and web viewer processes;
- :mod:`~pipeline.views.strain_map`: strain-map figures (PNG).
"""
