"""``python -m arrowd.cli``: arrowctl."""

import sys

from arrowd.cli import main

sys.exit(main())
