"""``python -m hybrid`` runs the ``hybrid-intent`` command line."""

import sys

from hybrid.cli import main

sys.exit(main())
