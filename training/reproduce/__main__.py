"""``python -m training.reproduce``."""

import sys

from . import main

sys.exit(main())
