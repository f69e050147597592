"""``darc experiment cvae``: CVAE evaluation (paper Section 5.1: Tables 1-2, Figure 4) and a
comparison of the CVAE sampler with the null-space stand-in, open loop and in the closed loop.

    darc experiment cvae [--quick] [--json]      # or: python -m experiments.cvae_report

Modules, in the order the data flows:

* :mod:`~experiments.cvae_report.run`: candidate draws and timings (Tables 1, 2), held-out
  configurations and the generator comparison, closed-loop episodes; ``experiment_cvae`` runs all
  and writes ``REPORT.md``, ``results.json``, ``figures/*.png``;
* :mod:`~experiments.cvae_report.stats`: pose / joint errors, diversity and each part's summaries
  (the definitions are in its docstring);
* :mod:`~experiments.cvae_report.render` (REPORT.md) and :mod:`~experiments.cvae_report.figures`
  (Figure 4 analogues);
* :mod:`~experiments.cvae_report.cli`: ``add_args``, ``run``, ``main``.

The paper's numbers (Tables 1, 2) are in :mod:`experiments.paper_data`.
"""

from experiments.cvae_report.cli import add_args, main, run

__all__ = ["add_args", "main", "run"]
