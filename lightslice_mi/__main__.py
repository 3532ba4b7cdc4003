"""``python -m lightslice_mi`` is the ``lightslice`` command."""

import sys

from lightslice_mi.cli import main

sys.exit(main())
