"""``python -m wtfg``: the ``wtfg`` command line."""

import sys

from wtfg.cli import main

sys.exit(main())
