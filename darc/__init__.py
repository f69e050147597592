"""``darc``: the command line over the services and the experiments (the top of the import graph)."""
