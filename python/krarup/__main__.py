"""`python -m krarup` runs the command line."""

import sys

from krarup.cli import main

sys.exit(main())
