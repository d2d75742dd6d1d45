"""``python -m wtfg.cli``: the ``wtfg`` command line."""

import sys

from wtfg.cli import main

sys.exit(main())
