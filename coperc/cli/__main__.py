"""`python -m coperc.cli`: the `coperc` command."""

import sys

from coperc.cli import main

sys.exit(main())
