"""``python -m pipeline``: the ``pipeline`` command."""

import sys

from pipeline.cli import main

sys.exit(main())
