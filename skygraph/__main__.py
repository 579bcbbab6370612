"""`python -m skygraph`: the same as the `skygraph` command."""

import sys

from skygraph.cli import main

sys.exit(main())
