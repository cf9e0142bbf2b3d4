"""Values that poison results (issue 15, part D): NaN and inf, degenerate rotations,
dangling references, headers that lie about their size, cross-field config mistakes.

Every input is written by the writer its reader pairs with (loctool's write_graph,
write_tum, write_grid_map, write_line_map, write_world; open3d's point-cloud writer), then
damaged the way a real file gets damaged. Each bad input must give one line on stderr with
the documented exit code, name the file, line or key, and leave no output folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from loctool.formats.config import MAX_YAML_BYTES, load_config, read_yaml
from loctool.pipeline.errors import ConfigError, DataError, FormatError
from loctool.pipeline.stages import BuildMapStage, LocalizeStage, RegisterStage

E2 = "1 0 0 1 0 0 1 0 1"          # an EDGE_SE2 tail: x y θ and a unit information
# a real log for `localize` (the map is refused before the log is read)
LOG = Path(__file__).resolve().parents[2] / "samples" / "office" / "run_001" / "log.mcap"


def one_error(r, code: int, *words: str) -> None:
    """Exit ``code``, exactly one stderr line, no traceback or internal error, ``words``."""
    lines = r.err.strip().splitlines()
    assert r.code == code, r
    assert len(lines) == 1, r.err
    assert "Traceback" not in r.err and "internal error" not in r.err, r.err
    for w in words:
        assert w in r.err, (w, r.err)


# -- pose graphs ---------------------------------------------------------------------------

def _chain_g2o(path: Path, n: int = 4) -> Path:
    from loctool.formats.graphio import write_graph
    from loctool.pipeline.posegraph import PoseGraph

    k = np.arange(n, dtype=float)
    g = PoseGraph(2, np.arange(n), poses=np.column_stack([k, 0 * k, 0 * k]),
                  i=np.arange(n - 1), j=np.arange(1, n), z=np.tile([1.0, 0, 0], (n - 1, 1)),
                  info=np.tile(np.eye(3), (n - 1, 1, 1)))
    write_graph(path, g)
    return path


def _edit_line(path: Path, lineno: int, new: str) -> Path:
    lines = path.read_text().splitlines()
    lines[lineno - 1] = new
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("lineno, new", [
    (6, "EDGE_SE2 1 2 nan 0 0 1 0 0 1 0 1"),            # a measurement
    (6, "EDGE_SE2 1 2 1 0 0 inf 0 0 1 0 1"),            # an information entry
    (2, "VERTEX_SE2 1 1 nan 0"),                        # a vertex
])
def test_non_finite_graph_values_name_the_line(loctool, tmp_path, lineno, new):
    """Today a NaN is optimised into a graph.g2o full of nan, exit 0."""
    g = _edit_line(_chain_g2o(tmp_path / "g.g2o"), lineno, new)
    r = loctool("optimize", g, "-o", tmp_path / "out")
    one_error(r, 1, str(g), f"line {lineno}", "finite")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("extra, match", [
    (f"EDGE_SE2 3 99 {E2}", r"line 8: the edge 3 -> 99 names vertex 99, which has no VERTEX"),
    ("VERTEX_SE2 2 5 0 0", r"line 8: vertex 2 is defined again \(first on line 3\)"),
    ("EQUIV 1 42", r"line 8: EQUIV 1 42 names vertex 42"),
])
def test_dangling_and_duplicate_graph_references(tmp_path, extra, match):
    """A vertex the file lacks was silently created (at the previous pose); a vertex given
    twice silently took the second line."""
    from loctool.formats.graphio import read_graph

    g = _chain_g2o(tmp_path / "g.g2o")
    g.write_text(g.read_text() + extra + "\n")
    with pytest.raises(FormatError, match=match):
        read_graph(g)


def test_zero_quaternion_in_a_3d_graph(tmp_path):
    from loctool.formats.graphio import read_graph

    p = tmp_path / "g3.g2o"
    info = " ".join(str(v) for v in np.eye(6)[np.triu_indices(6)])
    p.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"
                 f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 0 {info}\n")
    with pytest.raises(FormatError, match=r"line 3: EDGE_SE3:QUAT has a zero quaternion"):
        read_graph(p)


def test_disconnected_graph_is_one_data_error(loctool, tmp_path):
    """Two chains without an edge between them: scipy printed a MatrixRankWarning and the
    run 'succeeded'."""
    g = _chain_g2o(tmp_path / "g.g2o")
    lines = [ln for ln in g.read_text().splitlines() if not ln.startswith("EDGE_SE2 1 2")]
    g.write_text("\n".join(lines) + "\n")
    r = loctool("optimize", g, "-o", tmp_path / "out")
    one_error(r, 1, str(g), "2 disconnected parts", "vertex 2")
    assert "Warning" not in r.err and not (tmp_path / "out").exists()


# -- maps ----------------------------------------------------------------------------------

def _grid_map(folder: Path) -> Path:
    from loctool.formats.gridmap import write_grid_map
    from loctool.pipeline.gridmap import FREE, OCCUPIED, OccupancyGrid

    cells = np.full((30, 40), FREE, np.int8)
    cells[[0, -1], :] = OCCUPIED
    folder.mkdir(exist_ok=True)
    write_grid_map(folder / "map.yaml", OccupancyGrid(cells, 0.05, (0.0, 0.0, 0.0)))
    return folder / "map.yaml"


def _set_keys(path: Path, **keys) -> Path:
    data = yaml.safe_load(path.read_text())
    data.update(keys)
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("keys, match", [
    ({"resolution": float("nan")}, r"`resolution` must be a finite number, got nan"),
    ({"resolution": float("inf")}, r"`resolution` must be a finite number, got inf"),
    ({"origin": [0.0, float("nan"), 0.0]}, r"`origin` must be a finite number"),
    ({"occupied_thresh": float("nan")}, r"`occupied_thresh` must be a finite number"),
    ({"occupied_thresh": 1.5}, r"`occupied_thresh` must be in \[0, 1\]"),
    ({"free_thresh": -0.1}, r"`free_thresh` must be in \[0, 1\]"),
    ({"free_thresh": 0.7, "occupied_thresh": 0.6}, r"`free_thresh` \(0.7\) must be below"),
    ({"image": 5}, r"`image` must be the image file's name"),
])
def test_grid_map_keys_are_checked(tmp_path, keys, match):
    from loctool.formats.gridmap import read_grid_map

    path = _set_keys(_grid_map(tmp_path / "m"), **keys)
    with pytest.raises(FormatError, match=match):
        read_grid_map(path)


@pytest.mark.parametrize("width, height", [(200_000, 200_000), (12_000, 12_000)])
def test_pgm_header_size_is_checked_before_decoding(tmp_path, width, height):
    """A header claiming 200000 × 200000 pixels (PIL's bomb check) or 12000 × 12000 (below
    PIL's, above loctool's 1e8 cells) is refused before np.asarray allocates."""
    from loctool.formats.gridmap import read_grid_map

    path = _grid_map(tmp_path / "m")
    (tmp_path / "m" / "map.pgm").write_bytes(f"P5\n{width} {height}\n255\n".encode()
                                              + b"\0" * 64)
    with pytest.raises(DataError, match=r"map.yaml: its image .*map.pgm.*1e\+08 cells"):
        read_grid_map(path)


def test_bad_grid_map_given_to_localize(loctool, tmp_path):
    path = _set_keys(_grid_map(tmp_path / "m"), resolution=float("nan"))
    r = loctool("localize", LOG, "--method", "mcl", "--map", path,
                "-o", tmp_path / "out")
    one_error(r, 1, str(path), "`resolution`")
    assert not (tmp_path / "out").exists()


def _line_map(path: Path) -> Path:
    from loctool.formats.maps import write_line_map
    from loctool.pipeline.linemap import LineMap

    m = LineMap(np.array([0.0, np.pi / 2]), np.array([1.0, 2.0]),
                np.tile(np.diag([1e-4, 1e-4]), (2, 1, 1)), np.array([[1.0, -1], [-1, 2]]),
                np.array([[1.0, 1], [1, 2]]), np.array([3, 3]), np.array([0, 0]))
    write_line_map(path, m, np.ones(2))
    return path


@pytest.mark.parametrize("key, value, match", [
    ("cov", [[float("nan"), 0.0], [0.0, 1e-4]], r"lines\[0\]\.cov must be finite"),
    ("cov", [[1e-4, 5e-5], [0.0, 1e-4]], r"lines\[0\]\.cov must be symmetric"),
    ("cov", [[1e-4, 2e-4], [2e-4, 1e-4]], r"lines\[0\]\.cov must be positive semi-definite"),
    ("alpha", float("nan"), r"lines\[0\]\.alpha must be finite"),
    ("r", float("inf"), r"lines\[0\]\.r must be finite"),
    ("p0", [float("nan"), 0.0], r"lines\[0\]\.p0 must be finite"),
    ("p1", [1.0], r"lines\[0\]\.p1 must be 2 number"),
])
def test_line_map_values_are_checked(tmp_path, key, value, match):
    from loctool.formats.maps import read_line_map

    path = _line_map(tmp_path / "map_lines.yaml")
    data = yaml.safe_load(path.read_text())
    data["lines"][0][key] = value
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(FormatError, match=match):
        read_line_map(path)


def _world(path: Path, segments) -> Path:
    from loctool.formats.worldio import write_world
    from loctool.pipeline.worlds import World

    write_world(path, World(np.array(segments, float), np.zeros((0, 3))))
    return path


def test_world_file_with_nan_segments(loctool, tmp_path):
    """A NaN wall was rasterised (or ray cast) silently."""
    path = _world(tmp_path / "world.yaml", [[0, 0, 4, 0], [4, 0, 4, 3]])
    data = yaml.safe_load(path.read_text())
    data["segments"][1][2] = float("nan")
    path.write_text(yaml.safe_dump(data))
    r = loctool("localize", LOG, "--method", "grid", "--map", path,
                "-o", tmp_path / "out")
    one_error(r, 1, str(path), "`segments[1]`", "finite")


def test_rasterising_a_huge_world_is_refused(tmp_path):
    from loctool.formats.gridmap import grid_from_map_file

    path = _world(tmp_path / "world.yaml", [[0, 0, 1e6, 1e6]])
    with pytest.raises(DataError, match=r"world.yaml rasterised at 0.05 m: .*1e\+08 cells"):
        grid_from_map_file(path, "world", 0.05)


# -- trajectories --------------------------------------------------------------------------

def _tum(path: Path, n: int = 30) -> Path:
    from loctool.formats.trajectory import write_tum

    t = np.arange(n, dtype=np.int64) * 100_000_000 + 1_000_000_000
    pos = np.column_stack([np.arange(n) * 0.1, np.zeros((n, 2))])
    write_tum(path, t, pos, np.tile([0.0, 0, 0, 1], (n, 1)))
    return path


@pytest.mark.parametrize("lineno, new, match", [
    (4, "1.300000000 0.3 nan 0 0 0 0 1", r"line 4: the pose holds a non-finite value \(nan\)"),
    (4, "1.300000000 inf 0 0 0 0 0 1", r"line 4: the pose holds a non-finite value \(inf\)"),
    (4, "nan 0.3 0 0 0 0 0 1", r"line 4: stamp 'nan' is not a finite number"),
    (5, "1.400000000 0.4 0 0 0 0 0 0", r"line 5: zero quaternion"),
    (5, "1.300000000 0.9 0 0 0 0 0 1", r"line 5: stamp 1.300000000 s again \(first on line 4\) "
                                       r"with a different pose"),
    (3, "1403636579758555392 0 0 0 0 0 0 1", r"line 3: stamp 1403636579758555392 is too large "
                                             r"for seconds; stamps look like nanoseconds: "
                                             r"divide by 1e9"),
])
def test_tum_poison_names_the_line(tmp_path, lineno, new, match):
    from loctool.formats.trajectory import read_tum

    path = _edit_line(_tum(tmp_path / "t.tum"), lineno, new)
    with pytest.raises(FormatError, match=match):
        read_tum(path)


def test_nanosecond_tum_stamps_give_the_units_hint(loctool, tmp_path):
    """An OverflowError (internal error) before: int64 nanoseconds cannot hold 1.4e27."""
    est = _edit_line(_tum(tmp_path / "est.tum"), 1, "1403636579758555392 0 0 0 0 0 0 1")
    r = loctool("evaluate", est, "--ref", _tum(tmp_path / "ref.tum"), "-o", tmp_path / "out")
    one_error(r, 1, str(est), "line 1", "stamps look like nanoseconds: divide by 1e9")


def test_binary_file_given_as_tum(loctool, tmp_path):
    """A UnicodeDecodeError escaped as an internal error."""
    est = tmp_path / "est.tum"
    est.write_bytes(bytes(range(256)) * 4)
    r = loctool("evaluate", est, "--ref", _tum(tmp_path / "ref.tum"), "--est-format", "tum",
                "-o", tmp_path / "out")
    one_error(r, 1, str(est), "not a text trajectory")


def test_non_unit_quaternions_are_normalised_with_one_warning(loctool, tmp_path):
    """Also exact duplicate rows are dropped; each is one warning line, the run succeeds and
    its figures are those of the clean file."""
    ref = _tum(tmp_path / "ref.tum")
    est = _edit_line(_tum(tmp_path / "est.tum"), 3, "1.200000000 0.2 0 0 0 0 0 2")
    rows = est.read_text().splitlines()
    est.write_text("\n".join(rows[:10] + rows[9:]) + "\n")     # line 10 twice
    r = loctool("evaluate", est, "--ref", ref, "-o", tmp_path / "out")
    assert r.code == 0, r
    warnings = r.err.strip().splitlines()
    assert len(warnings) == 2, r.err
    assert "1 exact duplicate rows" in warnings[0]
    assert "1 of 30 quaternions are not unit length (worst norm 2, line 3)" in warnings[1]
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["associated"] == 30 and m["ate_rmse_m"] < 1e-12 and \
        m["ape_rotation_deg"]["max"] < 1e-6


def test_duplicate_stamps_can_be_kept_as_evo_does(loctool, tmp_path):
    est = _edit_line(_tum(tmp_path / "est.tum"), 5, "1.300000000 0.4 0 0 0 0 0 1")
    ref = _tum(tmp_path / "ref.tum")
    one_error(loctool("evaluate", est, "--ref", ref, "-o", tmp_path / "a"), 1,
              "line 5", "--keep-duplicate-stamps")
    r = loctool("evaluate", est, "--ref", ref, "--keep-duplicate-stamps", "-o", tmp_path / "b")
    assert r.code == 0, r


def test_kitti_euroc_times_and_relations_are_checked(tmp_path):
    from loctool.formats.trajectory import read_relations, read_trajectory, write_kitti

    T = np.tile(np.eye(4), (5, 1, 1))
    write_kitti(tmp_path / "a.kitti", T)
    _edit_line(tmp_path / "a.kitti", 2, " ".join(["nan"] + ["0"] * 11))
    with pytest.raises(FormatError, match=r"a.kitti line 2: the KITTI trajectory holds a "
                                          r"non-finite value"):
        read_trajectory(tmp_path / "a.kitti", "kitti")
    write_kitti(tmp_path / "b.kitti", T * np.r_[0, 0, 0, 1][None, :, None])  # R = 0
    with pytest.raises(FormatError, match=r"b.kitti line 1: the rotation part has determinant 0"):
        read_trajectory(tmp_path / "b.kitti", "kitti")
    write_kitti(tmp_path / "c.kitti", T)
    (tmp_path / "times.txt").write_text("0\n0.1\ninf\n0.3\n0.4\n")
    with pytest.raises(FormatError, match=r"times.txt line 3: the times file holds a non-finite"):
        read_trajectory(tmp_path / "c.kitti", "kitti", tmp_path / "times.txt")
    (tmp_path / "e.csv").write_text("#timestamp,p_x,p_y,p_z,q_w,q_x,q_y,q_z\n"
                                    "1000,0,0,0,1,0,0,0\n2000,0,0,0,0,0,0,0\n")
    with pytest.raises(FormatError, match=r"e.csv line 3: zero quaternion"):
        read_trajectory(tmp_path / "e.csv")
    (tmp_path / "r.rel").write_text("0 1 0.5 0 0 0 0 0\n1 2 0.5 0 0 nan 0 0\n")
    with pytest.raises(FormatError, match=r"r.rel line 2: the relations file holds a non-finite"):
        read_relations(tmp_path / "r.rel")


@pytest.mark.parametrize("cov, match", [
    (np.full((30, 3, 3), np.nan), "covariance 0 holds NaN"),
    (-np.tile(np.eye(3), (30, 1, 1)), "covariance 0 is not positive semi-definite"),
])
def test_nees_covariances_are_checked(loctool, tmp_path, cov, match):
    """A singular covariance was a LinAlgError (internal error), NaN a nan NEES."""
    np.save(tmp_path / "cov.npy", cov)
    r = loctool("evaluate", _tum(tmp_path / "est.tum"), "--ref", _tum(tmp_path / "ref.tum"),
                "--covariances", tmp_path / "cov.npy", "-o", tmp_path / "out")
    one_error(r, 1, "cov.npy", match)


def test_singular_covariances_are_left_out_of_the_nees(loctool, tmp_path):
    """Dead reckoning's first covariance is zero (the start is known exactly): the NEES of
    the other poses is still computed (it was a LinAlgError, then no NEES at all)."""
    cov = np.tile(np.eye(3) * 1e-2, (30, 1, 1))
    cov[0] = 0.0
    np.save(tmp_path / "cov.npy", cov)
    r = loctool("evaluate", _tum(tmp_path / "est.tum"), "--ref", _tum(tmp_path / "ref.tum"),
                "--covariances", tmp_path / "cov.npy", "-o", tmp_path / "out")
    assert r.code == 0, r
    c = json.loads((tmp_path / "out" / "metrics.json").read_text())["consistency"]
    assert c["poses"] == 29 and c["singular_covariances"] == 1
    assert np.isfinite(c["nees_mean"])


# -- point clouds --------------------------------------------------------------------------

def _open3d_cloud(path: Path, n: int = 400, ascii: bool = False) -> Path:
    o3d = pytest.importorskip("open3d")
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.random.default_rng(0).random((n, 3)))
    assert o3d.io.write_point_cloud(str(path), pc, write_ascii=ascii)
    return path


@pytest.mark.parametrize("name, ascii", [("c.ply", False), ("c.ply", True), ("c.pcd", False),
                                         ("c.pcd", True)])
def test_truncated_clouds_are_refused(tmp_path, name, ascii):
    """A short PLY registered the points before the cut (or garbage for the rest) with
    exit 0."""
    from loctool.formats.clouds import read_cloud

    path = _open3d_cloud(tmp_path / name, ascii=ascii)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(FormatError, match=r"the header claims 400 (vertices|points) .* the "
                                          r"file is truncated"):
        read_cloud(path)


def test_pcd_header_claiming_1e9_points(loctool, tmp_path):
    """open3d allocated for 1e9 points (MemoryError) before noticing the file is short."""
    pcd = _open3d_cloud(tmp_path / "big.pcd")
    raw = pcd.read_bytes()
    pcd.write_bytes(raw.replace(b"WIDTH 400", b"WIDTH 1000000000")
                    .replace(b"POINTS 400", b"POINTS 1000000000"))
    r = loctool("register", pcd, _open3d_cloud(tmp_path / "t.ply"), "-o", tmp_path / "out")
    one_error(r, 1, str(pcd), "claims 1000000000 points")
    assert not (tmp_path / "out").exists()


# -- configs -------------------------------------------------------------------------------

def _yaml(tmp_path: Path, text: str, name: str = "c.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("cls, text, match", [
    (LocalizeStage, "mcl:\n  particles_min: 5000\n  particles_max: 1000\n",
     r"`mcl` in .*c.yaml: particles_min \(5000\) must be <= particles_max \(1000\)"),
    (BuildMapStage, "slam:\n  free_threshold: 0.5\n  occupied_threshold: 0.5\n",
     r"`slam` in .*: free_threshold \(0.5\) must be < occupied_threshold \(0.5\)"),
    (BuildMapStage, "slam:\n  range_min: 40\n", r"`slam` in .*: range_min \(40\) must be < "
                                                r"range_max \(30\)"),
    (BuildMapStage, "lidar3d:\n  kiss:\n    min_range: 200\n",
     r"`lidar3d.kiss` in .*: min_range \(200\) must be < max_range \(100\)"),
    (BuildMapStage, "lidar3d:\n  obstacle_band: [2, 0.2]\n", r"obstacle_band must be \[low, "),
    (RegisterStage, "register:\n  voxels: [0.5]\n", r"voxels and max_correspondence need one "
                                                    r"value per level"),
    (LocalizeStage, "mcl:\n  particles_max: 2000000\n", r"`mcl` in .*: 2000000 particles × "
                                                       r"60 beams is more than the 5e\+07"),
    (LocalizeStage, "mcl:\n  kld_bin: [0.5, 0, 0.1]\n", r"kld_bin values must be > 0"),
    (LocalizeStage, "grid:\n  initial_sigma: [-1, 0.2, 0.1]\n", r"initial_sigma values must "
                                                                r"be >= 0"),
    (LocalizeStage, "topological:\n  perception_table: [[1, 0]]\n",
     r"perception_table must have 4 rows"),
])
def test_cross_field_checks(tmp_path, cls, text, match):
    with pytest.raises(ConfigError, match=match):
        load_config(cls, [_yaml(tmp_path, text)])


def test_cross_field_checks_judge_the_merged_config(tmp_path):
    """range_min: 40 in one file, range_max: 50 from --set: together they are valid."""
    cfg = load_config(BuildMapStage, [_yaml(tmp_path, "slam:\n  range_min: 40\n")],
                      ["slam.range_max=50"])
    assert (cfg.slam.range_min, cfg.slam.range_max) == (40, 50)


@pytest.mark.parametrize("text, key", [
    ("mcl:\n  particles_max: 1000000000000000000000000000000\n", "mcl.particles_max"),
    ("mcl:\n  particles_fixed: 100000000\n", "mcl.particles_fixed"),
    ("slam:\n  submap_keyframes: 10000000\n", "slam.submap_keyframes"),
    ("simulate:\n  start_time_s: 1.0e+30\n", "simulate.start_time_s"),
    ("mcl:\n  sigma_hit: " + "9" * 400 + "\n", "mcl.sigma_hit"),
])
def test_sizes_that_allocate_have_upper_bounds(loctool, tmp_path, text, key):
    """`mcl.particles_max: 1e30` passed `config validate` and then raised MemoryError; an
    integer too large for a float was an OverflowError."""
    r = loctool("config", "validate", _yaml(tmp_path, text))
    one_error(r, 2, f"`{key}`")


def test_oversized_config_is_refused_before_parsing(loctool, tmp_path):
    p = tmp_path / "big.yaml"
    p.write_text("mcl:\n  beams: 60\n" + ("#" * 99 + "\n") * (MAX_YAML_BYTES // 100 + 1))
    one_error(loctool("config", "validate", p), 2, str(p), "larger than 8 MiB")


def test_binary_config_is_a_config_error(loctool, tmp_path):
    """exit 1 (internal error: UnicodeDecodeError) before."""
    p = tmp_path / "c.yaml"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    one_error(loctool("config", "validate", p), 2, str(p), "not a YAML text file")
    one_error(loctool("simulate", p, "-o", tmp_path / "out"), 2, str(p))


def test_values_in_errors_are_truncated(loctool, tmp_path):
    """A whole file in stderr: `--config /etc/passwd`-like values, huge scalars."""
    p = _yaml(tmp_path, "root:x:0:0:root:/root:/bin/bash " * 2000 + "\n")
    r = loctool("config", "validate", p, "--stage", "optimize")
    one_error(r, 2, str(p), "must be a mapping of keys, got 'root:x:0:0")
    assert len(r.err) < 300
    r = loctool("config", "validate", _yaml(tmp_path, "mcl:\n  model: " + "x" * 10_000 + "\n"))
    one_error(r, 2, "`mcl.model`", "xxx...xxx")
    assert len(r.err) < 300


def test_a_key_given_twice_is_refused(tmp_path):
    """YAML keeps the last of two equal keys silently; a strict loader cannot."""
    with pytest.raises(ConfigError, match=r"c.yaml line 3 .*key 'beams' is given twice"):
        read_yaml(_yaml(tmp_path, "mcl:\n  beams: 30\n  beams: 60\n"))


# -- calibrate square-path, simulate, register ---------------------------------------------

@pytest.mark.parametrize("edit, words", [
    ({"cw": [[0.05, float("nan")], [0.06, 0.01]]}, ["`cw[0]` must be finite"]),
    ({"square_side": 0}, ["`square_side` must be a finite length > 0"]),
    ({"wheelbase": float("inf")}, ["`wheelbase` must be a finite length > 0"]),
    ({"ccw": [[1e300, 1e300]]}, ["`ccw[0]`", "not smaller than the square's side"]),
    ({"cw": 5}, ["`cw` must be a list"]),
])
def test_square_path_tape_file(loctool, tmp_path, edit, words):
    """NaN: 'Initial guess is outside of provided bounds'; square_side 0: math domain error
    (internal errors, after a RuntimeWarning line)."""
    tape = {"square_side": 4.0, "wheelbase": 0.34, "wheel_diameter": 0.15,
            "cw": [[0.05, 0.02], [0.06, 0.01]], "ccw": [[-0.04, 0.03], [-0.05, 0.035]]}
    tape.update(edit)
    p = _yaml(tmp_path, yaml.safe_dump(tape), "tape.yaml")
    r = loctool("calibrate", "square-path", p, "-o", tmp_path / "out")
    one_error(r, 2, str(p), *words)
    assert not (tmp_path / "out").exists()


WORLD = {"segments": [[-1, -1, 4, -1], [4, -1, 4, 3], [4, 3, -1, 3], [-1, 3, -1, -1]]}


@pytest.mark.parametrize("runs, words", [
    ([{"start": [0, 0, 0]}], ["`runs[0]`", "needs start [x, y, theta] and waypoints"]),
    ([{"start": [0, 0, 0], "waypoints": []}], ["`runs[0]`", "waypoints is empty"]),
    ([], ["has no runs"]),
    ({"a": 1}, ["`runs`", "must be a list"]),
    ([{"start": [0, 0], "waypoints": [[1, 1]]}], ["start must have 3 values, got 2"]),
    ([{"start": [float("nan"), 0, 0], "waypoints": [[1, 1]]}], ["start must be finite"]),
    ([{"start": [0, 0, 0], "waypoints": [[1, float("inf")]]}], ["waypoints[0] must be finite"]),
    ([{"start": [0, 0, 0], "waypoints": [[1, 1]], "kidnap": {"after_waypoint": 3,
                                                             "to": [1, 1, 0]}}],
     ["kidnap.after_waypoint must be the index of one of the run's waypoints (0 to 0)"]),
])
def test_bad_scenario_files(loctool, tmp_path, runs, words):
    """Empty waypoints: IndexError; a mapping for runs: AttributeError; NaN: a 3600 s
    simulation that never reaches the waypoint."""
    p = _yaml(tmp_path, yaml.safe_dump({"world": WORLD, "runs": runs}), "scenario.yaml")
    r = loctool("simulate", p, "-o", tmp_path / "out")
    one_error(r, 2, str(p), *words)


def test_nan_wall_in_a_scenario(loctool, tmp_path):
    world = {"segments": [[0, 0, float("nan"), 1]], "wall_height": 0}
    p = _yaml(tmp_path, yaml.safe_dump({"world": world, "runs": [{"start": [0, 0, 0],
                                                                   "waypoints": [[1, 1]]}]}))
    one_error(loctool("simulate", p, "-o", tmp_path / "out"), 2, str(p), "`segments[0]`",
              "finite")


def test_register_init_must_be_finite(loctool, tmp_path):
    (tmp_path / "init.txt").write_text("nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    src = _open3d_cloud(tmp_path / "s.ply")
    r = loctool("register", src, src, "--init", tmp_path / "init.txt", "-o", tmp_path / "out")
    one_error(r, 2, "init.txt", "finite rigid 4×4")


def test_nan_quaternions_of_a_log_topic_are_left_out(loctool, tmp_path):
    """A PoseStamped with a NaN or zero quaternion made scipy raise inside evaluate (an
    internal error); such poses are left out with one warning."""
    from loctool.formats.logs import open_log
    from loctool.formats.logwriter import LogWriter

    src = LOG.parent.parent / "run_000" / "log.mcap"
    bad = tmp_path / "bad.mcap"
    with open_log(src) as r, LogWriter(bad, "mcap") as w:
        for k, (topic, msgtype, log_ns, data, key) in enumerate(r.raw(["/ground_truth"])):
            msg = r.deserialize(key, msgtype, data)
            q = msg.pose.orientation
            if k == 10:
                q.w = float("nan")
            if k == 20:
                q.x = q.y = q.z = q.w = 0.0
            w.write(topic, log_ns, msg)
    r = loctool("evaluate", bad, "--topic", "/ground_truth", "--ref", src, "--ref-topic",
                "/ground_truth", "-o", tmp_path / "out")
    assert r.code == 0, r
    lines = r.err.strip().splitlines()
    assert len(lines) == 1 and "poses of topic /ground_truth" in lines[0] and \
        "left out" in lines[0], r.err
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["ate_rmse_m"] < 1e-9 and m["estimate"]["poses"] > 100


def test_cloud_spanning_more_voxels_than_open3d_indexes(loctool, tmp_path):
    """Coordinates of 1e9 m (a corrupt file, or mm read as m): open3d's 'voxel_size is too
    small' escaped as an internal error."""
    from loctool.formats.clouds import write_kitti_bin

    pts = np.random.default_rng(0).random((50, 3))
    write_kitti_bin(tmp_path / "t.bin", pts)
    write_kitti_bin(tmp_path / "s.bin", np.vstack([pts, [[1e9, 0, 0]]]))
    r = loctool("register", tmp_path / "s.bin", tmp_path / "t.bin", "-o", tmp_path / "out")
    one_error(r, 1, "s.bin", "more than 2^31 voxels of 0.1 m")
