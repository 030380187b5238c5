"""``python -m read_vla.cli``: the ``read-vla`` command."""

import sys

from read_vla.cli import main

sys.exit(main())
