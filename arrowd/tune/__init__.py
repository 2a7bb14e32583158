"""``arrow-tune``: Optuna studies of a cell's controller gains on the cell's own soft plant.

- :mod:`arrowd.tune.lockstep`: one plant's runs, the daemon's cycle in lockstep (as the demo runs);
- :mod:`arrowd.tune.cellfiles`: the files those runs read, shipped to the workers;
- :mod:`arrowd.tune.executors`: a local process pool or a Dask cluster;
- :mod:`arrowd.tune.study`: Optuna's ask and tell, the storage, resuming;
- :mod:`arrowd.tune.outputs`: trials.csv, best.yaml, the plot and the report;
- :mod:`arrowd.tune.cli`: the command.

The search space and the plant variations are the config's ``tune`` section
(:mod:`arrowd.config.tune`); docs/tuning.md is the user's page.
"""
