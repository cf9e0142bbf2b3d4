"""All of loctool's I/O: logs, datasets, trajectories, maps, configs, run folders."""
