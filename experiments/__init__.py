"""Paper reproduction runner and report (Tables 3-5, Figures 5-6)."""
