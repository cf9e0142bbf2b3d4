"""--mcap: result.mcap read back with the mcap library's own reader; schemas, counts and
content match the run folder's files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from loctool.formats.gridmap import read_grid_map
from loctool.formats.trajectory import read_tum

REPO = Path(__file__).resolve().parents[2]


def _read(path: Path) -> dict[str, list]:
    from mcap.reader import make_reader

    ts = get_typestore(Stores.ROS2_HUMBLE)
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        r = make_reader(fh)
        for schema, channel, msg in r.iter_messages():
            assert channel.message_encoding == "cdr" and schema.encoding == "ros2msg"
            out.setdefault(channel.topic, []).append(
                (schema.name, msg.log_time, ts.deserialize_cdr(msg.data, schema.name)))
    return out


@pytest.mark.slow
def test_build_map_result_mcap(loctool, tmp_path):
    out = tmp_path / "m"
    r = loctool("build-map", REPO / "samples/office/run_000/log.mcap", "-o", out, "--mcap")
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    got = _read(out / "result.mcap")
    assert {k: v[0][0] for k, v in got.items()} == {
        "/tf": "tf2_msgs/msg/TFMessage", "/path": "nav_msgs/msg/Path",
        "/map": "nav_msgs/msg/OccupancyGrid",
        "/loop_closures": "visualization_msgs/msg/MarkerArray"}
    assert {k: len(v) for k, v in got.items()} == m["result_mcap"]
    stamps, pos, _ = read_tum(out / "trajectory.tum")
    assert len(got["/tf"]) == len(stamps) == m["scans"]
    tf = got["/tf"][10][2].transforms
    assert [(t.header.frame_id, t.child_frame_id) for t in tf] == [("map", "odom"),
                                                                    ("odom", "base_link")]
    assert np.isclose(tf[1].transform.translation.x, pos[10, 0])
    path = got["/path"][0][2]
    assert len(path.poses) == len(stamps)
    assert np.isclose(path.poses[-1].pose.position.y, pos[-1, 1])
    grid = got["/map"][0][2]
    g = read_grid_map(out / "map.yaml")
    assert (grid.info.width, grid.info.height) == (g.shape[1], g.shape[0])
    assert np.array_equal(np.asarray(grid.data).reshape(g.shape), g.cells)
    marker = got["/loop_closures"][0][2].markers[0]
    assert marker.type == 5 and len(marker.points) == 2 * m["closures_accepted"]


def test_localize_result_mcap_has_covariances(loctool, tmp_path):
    mp = tmp_path / "lines"
    log0 = REPO / "samples/office/run_000/log.mcap"
    assert loctool("build-map", log0, "--type", "lines", "-o", mp).code == 0
    out = tmp_path / "loc"
    r = loctool("localize", REPO / "samples/office/run_001/log.mcap", "--method", "ekf",
                "--map", mp / "map_lines.yaml", "-o", out, "--mcap")
    assert r.code == 0, r
    got = _read(out / "result.mcap")
    C = np.load(out / "covariances.npy")
    assert len(got["/pose"]) == len(C)
    cov = np.asarray(got["/pose"][5][2].pose.covariance).reshape(6, 6)
    assert np.allclose(cov[np.ix_([0, 1, 5], [0, 1, 5])], C[5])
    # a run folder without --mcap has none
    assert loctool("build-map", log0, "--type", "lines", "-o", tmp_path / "x").code == 0
    assert not (tmp_path / "x" / "result.mcap").exists()
