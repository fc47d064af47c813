"""``python -m pipeline.cli``: the ``pipeline`` command, as ``python -m pipeline`` is."""

import sys

from pipeline.cli import main

sys.exit(main())
