"""result.mcap: a run folder's results as ROS 2 messages Foxglove (or RViz, through a bag)
shows with no conversion, written by rosbags' MCAP writer from the folder's own files:

- trajectory.tum → /tf (map → odom → base_link; map → odom is the identity, the estimate
  is odom → base_link) and /path (nav_msgs/Path, once, with every pose);
- covariances.npy (x, y, θ per pose, next to a trajectory) → /pose
  (geometry_msgs/PoseWithCovarianceStamped);
- map.yaml + its image → /map (nav_msgs/OccupancyGrid, latched at the first stamp);
- map_lines.yaml → /map_lines, loop_closures.csv → /loop_closures
  (visualization_msgs/MarkerArray, LINE_LIST).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

MAP, ODOM, BASE = "map", "odom", "base_link"


def write_result_mcap(folder: Path, path: Path) -> dict[str, int]:
    """Write ``path`` from the artefacts in ``folder``; returns messages per topic."""
    from loctool.pipeline.records import Transform

    from .logwriter import LogWriter
    from .rosmsg import _header, _pose, _vec3, tf_msg

    folder = Path(folder)
    counts: dict[str, int] = {}
    traj = folder / "trajectory.tum"
    stamps = pos = quat = None
    if traj.is_file():
        from .trajectory import read_tum

        stamps, pos, quat = read_tum(traj, keep_duplicates=True)
    t0 = int(stamps[0]) if stamps is not None and len(stamps) else 0
    t_end = int(stamps[-1]) if stamps is not None and len(stamps) else 0
    with LogWriter(path, "mcap") as w:
        ts = w.typestore
        T = ts.types

        def put(topic, stamp, msg, n=1):
            w.write(topic, stamp, msg)
            counts[topic] = counts.get(topic, 0) + n

        if stamps is not None:
            ident = np.array([0.0, 0.0, 0.0, 1.0])
            for s, p, q in zip(stamps, pos, quat):
                put("/tf", int(s), tf_msg(ts, [
                    Transform(int(s), MAP, ODOM, np.zeros(3), ident, False),
                    Transform(int(s), ODOM, BASE, p, q, False)]))
            poses = [T["geometry_msgs/msg/PoseStamped"](header=_header(ts, int(s), MAP),
                                                        pose=_pose(ts, p, q))
                     for s, p, q in zip(stamps, pos, quat)]
            put("/path", t_end, T["nav_msgs/msg/Path"](header=_header(ts, t_end, MAP),
                                                       poses=poses))
            cov_file = folder / "covariances.npy"
            if cov_file.is_file():
                C = np.load(cov_file)
                if C.shape == (len(stamps), 3, 3):
                    idx = np.array([0, 1, 5])             # x, y, yaw in the 6 × 6 layout
                    for s, p, q, c in zip(stamps, pos, quat, C):
                        full = np.zeros((6, 6))
                        full[np.ix_(idx, idx)] = c
                        put("/pose", int(s), T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                            header=_header(ts, int(s), MAP),
                            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                                pose=_pose(ts, p, q), covariance=full.ravel())))
        if (folder / "map.yaml").is_file():
            from .gridmap import read_grid_map

            g = read_grid_map(folder / "map.yaml")
            info = T["nav_msgs/msg/MapMetaData"](
                map_load_time=_header(ts, t0, MAP).stamp, resolution=float(g.resolution),
                width=int(g.shape[1]), height=int(g.shape[0]),
                origin=_pose(ts, [g.origin[0], g.origin[1], 0.0], [0.0, 0.0, 0.0, 1.0]))
            put("/map", t0, T["nav_msgs/msg/OccupancyGrid"](
                header=_header(ts, t0, MAP), info=info,
                data=np.asarray(g.cells, np.int8).ravel()))       # row 0 at the origin
        segs = []
        if (folder / "map_lines.yaml").is_file():
            from .maps import read_line_map

            m, _, _ = read_line_map(folder / "map_lines.yaml")
            segs.append(("/map_lines", np.hstack([m.p0, m.p1]), (0.1, 0.4, 0.9)))
        if (folder / "loop_closures.csv").is_file():
            with open(folder / "loop_closures.csv") as fh:
                rows = [r for r in csv.DictReader(fh) if r.get("accepted") == "1"]
            if rows and stamps is not None:
                k = np.searchsorted(stamps, [int(r["stamp_a_ns"]) for r in rows])
                j = np.searchsorted(stamps, [int(r["stamp_b_ns"]) for r in rows])
                k, j = np.minimum(k, len(stamps) - 1), np.minimum(j, len(stamps) - 1)
                segs.append(("/loop_closures", np.hstack([pos[k, :2], pos[j, :2]]),
                             (0.9, 0.1, 0.1)))
        for topic, S, rgb in segs:
            pts = [T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0)
                   for a in S for x, y in ((a[0], a[1]), (a[2], a[3]))]
            marker = T["visualization_msgs/msg/Marker"](
                header=_header(ts, t_end, MAP), ns=topic.strip("/"), id=0, type=5,  # LINE_LIST
                action=0, pose=_pose(ts, [0, 0, 0], [0, 0, 0, 1]),
                scale=_vec3(ts, [0.03, 0.0, 0.0]),
                color=T["std_msgs/msg/ColorRGBA"](r=rgb[0], g=rgb[1], b=rgb[2], a=1.0),
                lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
                frame_locked=False, points=pts, colors=[], texture_resource="",
                texture=T["sensor_msgs/msg/CompressedImage"](
                    header=_header(ts, t_end, MAP), format="", data=np.zeros(0, np.uint8)),
                uv_coordinates=[], text="", mesh_resource="",
                mesh_file=T["visualization_msgs/msg/MeshFile"](filename="",
                                                               data=np.zeros(0, np.uint8)),
                mesh_use_embedded_materials=False)
            put(topic, t_end, T["visualization_msgs/msg/MarkerArray"](markers=[marker]))
    return counts
