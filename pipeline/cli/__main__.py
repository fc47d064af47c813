"""``python -m pipeline.cli``: the ``pipeline`` command, as ``python -m pipeline`` is."""

import sys

from . import main

sys.exit(main())
