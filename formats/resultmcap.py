"""result.mcap: a stage's results as ROS 2 messages Foxglove (or RViz, through a bag) shows
with no conversion, written by rosbags' MCAP writer from the result objects in memory:

- the trajectory → /tf (map → odom → base_link; map → odom is the identity, the estimate
  is odom → base_link) and /path (nav_msgs/Path, once, with every pose);
- (x, y, θ) covariances, one per pose → /pose (geometry_msgs/PoseWithCovarianceStamped);
- the occupancy grid → /map (nav_msgs/OccupancyGrid, latched at the first stamp);
- the line map → /map_lines, marker layers (loop closures) → their topics
  (visualization_msgs/MarkerArray, LINE_LIST).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from loctool.pipeline.records import Transform
from loctool.pipeline.results import Segments, StageResult

from .logwriter import LogWriter
from .rosmsg import _header, _pose, _vec3, tf_msg

MAP, ODOM, BASE = "map", "odom", "base_link"
LINE_MAP_RGBA = (0.1, 0.4, 0.9, 1.0)


def write_result_mcap(path: Path, res: StageResult) -> dict[str, int]:
    """Write ``path`` from a stage's result; returns the messages per topic."""
    counts: dict[str, int] = {}
    tr = res.trajectory
    t0 = int(tr.stamps[0]) if tr is not None and len(tr.stamps) else 0
    t_end = int(tr.stamps[-1]) if tr is not None and len(tr.stamps) else 0
    with LogWriter(path, "mcap") as w:
        ts = w.typestore
        T = ts.types

        def put(topic: str, stamp: int, msg: Any) -> None:
            w.write(topic, stamp, msg)
            counts[topic] = counts.get(topic, 0) + 1

        if tr is not None:
            ident = np.array([0.0, 0.0, 0.0, 1.0])
            for s, p, q in zip(tr.stamps, tr.positions, tr.quaternions):
                put("/tf", int(s), tf_msg(ts, [
                    Transform(int(s), MAP, ODOM, np.zeros(3), ident, False),
                    Transform(int(s), ODOM, BASE, p, q, False)]))
            poses = [T["geometry_msgs/msg/PoseStamped"](header=_header(ts, int(s), MAP),
                                                        pose=_pose(ts, p, q))
                     for s, p, q in zip(tr.stamps, tr.positions, tr.quaternions)]
            put("/path", t_end, T["nav_msgs/msg/Path"](header=_header(ts, t_end, MAP),
                                                       poses=poses))
            C = res.covariances
            if C is not None and C.shape == (len(tr.stamps), 3, 3):
                idx = np.array([0, 1, 5])             # x, y, yaw in the 6 × 6 layout
                for s, p, q, c in zip(tr.stamps, tr.positions, tr.quaternions, C):
                    full = np.zeros((6, 6))
                    full[np.ix_(idx, idx)] = c
                    put("/pose", int(s), T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                        header=_header(ts, int(s), MAP),
                        pose=T["geometry_msgs/msg/PoseWithCovariance"](
                            pose=_pose(ts, p, q), covariance=full.ravel())))
        g = res.grid
        if g is not None:
            info = T["nav_msgs/msg/MapMetaData"](
                map_load_time=_header(ts, t0, MAP).stamp, resolution=float(g.resolution),
                width=int(g.shape[1]), height=int(g.shape[0]),
                origin=_pose(ts, [g.origin[0], g.origin[1], 0.0], [0.0, 0.0, 0.0, 1.0]))
            put("/map", t0, T["nav_msgs/msg/OccupancyGrid"](
                header=_header(ts, t0, MAP), info=info,
                data=np.asarray(g.cells, np.int8).ravel()))       # row 0 at the origin
        layers: list[tuple[str, Segments]] = []
        if res.line_map is not None:
            m = res.line_map.map
            layers.append(("/map_lines", Segments(np.hstack([m.p0, m.p1]), LINE_MAP_RGBA)))
        layers += [(topic, seg) for topic, seg in res.markers.items() if len(seg.segments)]
        for topic, seg in layers:
            put(topic, t_end, T["visualization_msgs/msg/MarkerArray"](
                markers=[_line_list(ts, topic, seg, t_end)]))
    return counts


def _line_list(ts: Any, topic: str, seg: Segments, stamp: int) -> Any:
    """One LINE_LIST marker of the segments (K, 4)."""
    T = ts.types
    pts = [T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0)
           for a in seg.segments for x, y in ((a[0], a[1]), (a[2], a[3]))]
    r, g, b, a = seg.rgba
    return T["visualization_msgs/msg/Marker"](
        header=_header(ts, stamp, MAP), ns=topic.strip("/"), id=0, type=5,  # LINE_LIST
        action=0, pose=_pose(ts, [0, 0, 0], [0, 0, 0, 1]),
        scale=_vec3(ts, [seg.width, 0.0, 0.0]),
        color=T["std_msgs/msg/ColorRGBA"](r=r, g=g, b=b, a=a),
        lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
        frame_locked=False, points=pts, colors=[], texture_resource="",
        texture=T["sensor_msgs/msg/CompressedImage"](
            header=_header(ts, stamp, MAP), format="", data=np.zeros(0, np.uint8)),
        uv_coordinates=[], text="", mesh_resource="",
        mesh_file=T["visualization_msgs/msg/MeshFile"](filename="",
                                                       data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False)
