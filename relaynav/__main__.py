"""``python -m relaynav``: the ``relaynav`` command."""

import sys

from relaynav.cli.main import main

sys.exit(main())
