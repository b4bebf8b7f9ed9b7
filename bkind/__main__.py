"""``python -m bkind`` is ``bkind`` (used under ``torchrun -m bkind``)."""

import sys

from bkind.cli import main

sys.exit(main())
