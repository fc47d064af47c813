"""Moved to the modules of :mod:`pipeline.views`; kept for live mode's import until it uses :mod:`pipeline.views.live`."""

from .live import LiveView  # noqa: F401
