"""``python -m pipeline`` is ``bkind`` (used under ``torchrun -m pipeline``)."""

import sys

from pipeline.cli import main

sys.exit(main())
