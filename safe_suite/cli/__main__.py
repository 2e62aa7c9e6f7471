"""``python -m safe_suite.cli`` is the ``safe-suite`` command (as ``python -m safe_suite``)."""

import sys

from safe_suite.cli import main

sys.exit(main())
