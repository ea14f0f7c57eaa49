"""``python -m service``: the ``currents`` command."""

import sys

from .interfaces.cli import main

sys.exit(main())
