"""``python -m experiments.cvae_report``: the same as ``darc experiment cvae``."""

from experiments.cvae_report.cli import main

raise SystemExit(main())
