"""`python -m mambavo` runs the command line."""

import sys

from mambavo.cli import main

sys.exit(main())
