"""``python -m sbip``: the same as the ``sbip`` command."""

import sys

from sbip.cli.main import main

sys.exit(main())
