"""Runs KISS-SLAM (kiss-slam on PyPI) on in-memory clouds; executed by benchmarks/lidar3d.py
with the separate peer environment's python (.venv-kiss-slam: kiss-slam pins numpy and
pydantic versions loctool does not). Input: an .npz with the clouds (points, offsets,
times) and a JSON list of config overrides; output: an .npz with the poses."""

import json
import sys
import time

import numpy as np


def main(inp: str, out: str, settings: str) -> None:
    from kiss_slam.config.config import KissSLAMConfig
    from kiss_slam.slam import KissSLAM

    d = np.load(inp)
    s = json.loads(settings)
    cfg = KissSLAMConfig()
    cfg.odometry.preprocessing.max_range = s["max_range"]
    cfg.odometry.mapping.voxel_size = s["max_range"] / 100.0
    cfg.occupancy_mapper.max_range = s["max_range"]
    cfg.local_mapper.splitting_distance = s["splitting_distance"]
    slam = KissSLAM(cfg)
    off = d["offsets"]
    t0 = time.perf_counter()
    for k in range(len(off) - 1):
        slam.process_scan(d["points"][off[k]:off[k + 1]], d["times"][off[k]:off[k + 1]])
    slam.generate_new_node()
    slam.local_map_graph.erase_last_local_map()
    poses, _ = slam.fine_grained_optimization()
    np.savez(out, poses=np.array(poses), closures=len(slam.closures),
             time_s=time.perf_counter() - t0)


if __name__ == "__main__":
    main(*sys.argv[1:4])
