"""``python -m bridge.cli``: the ``hilbridge`` command."""

import sys

from bridge.cli.main import main

sys.exit(main())
