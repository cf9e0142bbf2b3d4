"""All of loctool's I/O: logs, datasets, trajectories, maps, configs, run folders."""

from .dataset import load_dataset, log_report, read_dataset
from .logs import ReadOptions, open_log

__all__ = ["open_log", "load_dataset", "log_report", "read_dataset", "ReadOptions"]
