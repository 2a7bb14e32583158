"""``python -m arrowd``: the daemon, as the ``arrowd`` command (:func:`arrowd.daemon.main`)."""

import sys

from arrowd.daemon import main

sys.exit(main())
