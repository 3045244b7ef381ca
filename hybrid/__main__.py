"""``python -m hybrid`` runs the ``hybrid-intent`` command line."""

import sys

from .cli import main

sys.exit(main())
