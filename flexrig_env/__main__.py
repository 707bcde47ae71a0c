"""``python -m flexrig_env`` runs the ``flexrig`` command."""

import sys

from flexrig_env.cli import main

sys.exit(main())
