"""``python -m experiments.table3``: the same as ``darc experiment table3``."""

import sys

from experiments.table3.cli import main

sys.exit(main())
