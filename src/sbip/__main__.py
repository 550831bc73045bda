"""``python -m sbip``: the same as the ``sbip`` command."""

import sys

from sbip.cli import main

sys.exit(main())
