"""``python -m vla0.cli`` (what ``accelerate launch -m vla0.cli`` runs)."""

import sys

from vla0.cli import main

sys.exit(main())
