"""``python -m vantage``: the same as the ``vantage`` console script."""

import sys

from .cli import main

sys.exit(main())
