"""``python -m sb3_cai`` runs the ``sb3-cai`` command line."""

import sys

from sb3_cai.cli import main

sys.exit(main())
