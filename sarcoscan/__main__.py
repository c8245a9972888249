"""``python -m sarcoscan`` = the ``sarcoscan`` console script."""

import sys

from sarcoscan.cli import main

sys.exit(main())
