"""Live mode: robot topics as they arrive (ROS 2 over Zenoh), not from a finished bag.

- :mod:`.runner`: ``pipeline live`` (:func:`~.runner.run_live`): the session's parts, put together;
- :mod:`.loop`: the frame loop (:class:`~.loop.FrameLoop`), over :mod:`.queues`' bounded queues;
- :mod:`.engine`: one frame, through the kernels the offline stages use (:mod:`pipeline.kernels`);
- :mod:`.recorder` and :mod:`.sink`: the recorder process (a :mod:`pipeline.parallel.workers` worker) and
  what it does with each frame; :mod:`.journal`: the live MCAP file and its finishing;
- :mod:`.channels`: the live recording's channels, from :mod:`pipeline.catalogue`;
- :mod:`.sources`, :mod:`.zenoh_io`, :mod:`.zenoh_publish`, :mod:`.ros2_messages`, :mod:`.rate`:
  where samples come from and how they decode; :mod:`.realtime`, :mod:`.summary`: scheduling and
  the session's report; :mod:`.compare`: ``pipeline validate live``.
"""
