"""``python -m pulley_verify`` runs the command line."""

import sys

from pulley_verify.cli import main

sys.exit(main())
