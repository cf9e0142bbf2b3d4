"""Helpers that write small real logs with the libraries' own writers."""

from __future__ import annotations

import bz2
from pathlib import Path

import numpy as np
import yaml

from loctool.cli.main import run
from loctool.formats.dataset import ingest_log
from loctool.formats.logs import Item, ReadOptions
from loctool.formats.logwriter import LogWriter
from loctool.pipeline.geometry import yaw_to_quat
from loctool.pipeline.records import Odometry, Scan, Transform

TINY_WORLD = {
    "segments": [[-1, -1, 4, -1], [4, -1, 4, 3], [4, 3, -1, 3], [-1, 3, -1, -1],
                 [1.5, 1.0, 2.0, 1.0]],
    "beacons": [{"x": 3.5, "y": 2.5, "radius": 0.05}],
}
SMALL = ["--set", "simulate.laser.beams=90", "--set", "simulate.laser.range_max=3.0",
         "--set", "simulate.laser.dropout=0.05",
         "--set", "simulate.imu.rate_hz=50", "--set", "simulate.odometry_rate_hz=20",
         "--set", "simulate.ground_truth_rate_hz=20"]


def tiny_scenario(folder: Path) -> Path:
    """A 5 m x 4 m room, one beacon, a short L-shaped route."""
    p = folder / "tiny.yaml"
    p.write_text(yaml.safe_dump({"world": TINY_WORLD, "runs": [
        {"start": [0, 0, 0], "waypoints": [[2.5, 0], [2.5, 2]]}]}))
    return p


def simulate(folder: Path, fmt: str, seed: int = 1, extra: tuple[str, ...] = ()) -> Path:
    """Simulate the tiny scenario into ``folder/sim_<fmt>``; return the run's log path."""
    out = folder / f"sim_{fmt}"
    code = run(["-q", "simulate", str(tiny_scenario(folder)), "-o", str(out), "--format", fmt,
                "--seed", str(seed), *SMALL, *extra])
    assert code == 0
    name = {"mcap": "log.mcap", "ros1": "log.bag", "ros2": "log", "ros2-mcap": "log"}[fmt]
    return out / "run_000" / name


def write_carmen(path: Path, n: int = 20, with_odom: bool = True, timed: bool = True) -> None:
    """A small CARMEN log: FLASER lines (180 beams), ODOM lines, a PARAM line."""
    rng = np.random.default_rng(0)
    lines = ["# CARMEN log written by the test", "PARAM robot_frontlaser_offset 0.1 nohost 0"]
    for i in range(n):
        t = 1000.0 + 0.2 * i
        x, y, th = 0.05 * i, 0.0, 0.01 * i
        r = " ".join(f"{v:.3f}" for v in 2.0 + rng.random(180))
        tail = f" {t:.6f} nohost {t - 1000:.6f}" if timed else ""
        lines.append(f"FLASER 180 {r} {x:.6f} {y:.6f} {th:.6f} {x:.6f} {y:.6f} {th:.6f}{tail}")
        if with_odom:
            lines.append(f"ODOM {x:.6f} {y:.6f} {th:.6f} 0.25 0.05 0.0 {t + 0.1:.6f} nohost 0")
    path.write_text("\n".join(lines) + "\n")


# ------------------------------------------------------------------------------------------
# the contract logs: the same frozen records in every log kind the readers take

T0 = 1_700_000_000_000_000_000
MOUNT = (0.25, 0.0)            # the laser in base_link (x, y), no rotation
N_BEAMS, ANGLE_MIN, INCREMENT, RANGE_MAX = 13, -1.5, 0.25, 10.0  # float32-exact geometry


def _odometry_pose(k: int) -> tuple[float, float, float, float, float]:
    """x, y, theta, tv, rv of odometry record k."""
    return 0.125 * k, 0.0625 * k, 0.03125 * k, 0.5, 0.25


def contract_records() -> list[tuple[str, int, Item]]:
    """(topic, log time ns, record) in time order: the laser mounting on /tf_static, 10
    scans (an invalid beam each: range_max) and 20 odometry poses, every value exactly
    representable in every format (float32 geometry, binary fractions, ns stamps)."""
    out: list[tuple[str, int, Item]] = [("/tf_static", T0, [Transform(
        T0, "base_link", "laser", np.array([*MOUNT, 0.0]), yaw_to_quat(0.0), static=True)])]
    for k in range(20):
        t = T0 + k * 50_000_000
        if k % 2 == 0:
            ranges = (1.0 + 0.125 * ((np.arange(N_BEAMS) + k) % 16)).astype(np.float32)
            ranges[k % N_BEAMS] = np.inf
            out.append(("/scan", t, Scan(t, "laser", ANGLE_MIN, INCREMENT, 0.0, RANGE_MAX,
                                         ranges)))
        x, y, th, tv, rv = _odometry_pose(k)
        out.append(("/odom", t + 1000, Odometry(
            t + 1000, "odom", "base_link", np.array([x, y, 0.0]), yaw_to_quat(th),
            np.array([tv, 0.0, 0.0]), np.array([0.0, 0.0, rv]))))
    return out


def write_ros_log(path: Path, fmt: str, records: list[tuple[str, int, Item]]) -> Path:
    """The contract ``records`` through rosbags' writers (loctool's LogWriter) in format
    ``fmt``, the messages built here from the ROS message definitions (contract_msg), not
    with loctool's encoder, whose mistakes the readers could mirror."""
    with LogWriter(path, fmt) as w:
        for topic, log_ns, rec in records:
            w.write(topic, log_ns, contract_msg(w.typestore, rec),
                    latching=topic == "/tf_static")
    return path


def contract_msg(ts, rec):
    """A contract record (the static tf list, a Scan, an Odometry) as the rosbags message
    of its ROS type, field by field as the .msg files define them."""
    t = ts.types

    def header(ns, frame):
        stamp = t["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000,
                                                 nanosec=ns % 1_000_000_000)
        H = t["std_msgs/msg/Header"]
        ros1 = "seq" in H.__dataclass_fields__
        return H(seq=0, stamp=stamp, frame_id=frame) if ros1 else H(stamp=stamp, frame_id=frame)

    def xyz(kind, v):
        return t[kind](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(q):
        return t["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                 w=float(q[3]))

    if isinstance(rec, list):
        return t["tf2_msgs/msg/TFMessage"](transforms=[t["geometry_msgs/msg/TransformStamped"](
            header=header(tf.stamp_ns, tf.parent), child_frame_id=tf.child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=xyz("geometry_msgs/msg/Vector3", tf.translation),
                rotation=quat(tf.rotation))) for tf in rec])
    if isinstance(rec, Scan):
        return t["sensor_msgs/msg/LaserScan"](
            header=header(rec.stamp_ns, rec.frame_id), angle_min=ANGLE_MIN,
            angle_max=ANGLE_MIN + INCREMENT * (N_BEAMS - 1), angle_increment=INCREMENT,
            time_increment=0.0, scan_time=0.0, range_min=0.0, range_max=RANGE_MAX,
            ranges=np.array(rec.ranges, np.float32), intensities=np.zeros(0, np.float32))
    if isinstance(rec, Odometry):
        return t["nav_msgs/msg/Odometry"](
            header=header(rec.stamp_ns, "odom"), child_frame_id="base_link",
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](
                    position=xyz("geometry_msgs/msg/Point", rec.position),
                    orientation=quat(rec.orientation)),
                covariance=np.zeros(36)),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](
                    linear=xyz("geometry_msgs/msg/Vector3", rec.linear),
                    angular=xyz("geometry_msgs/msg/Vector3", rec.angular)),
                covariance=np.zeros(36)))
    raise TypeError(f"not a contract record: {type(rec).__name__}")


def _stamp(ns: int) -> str:
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def write_carmen_records(path: Path, records: list[tuple[str, int, Item]]) -> Path:
    """The contract records as a CARMEN log: ROBOTLASER1 lines (which carry the beam
    geometry and, from the laser's and robot's poses, the mounting) and ODOM lines."""
    lines = ["# CARMEN log written by loctool's tests"]
    k = 0
    for _, _, rec in records:
        if isinstance(rec, Scan):
            ranges = " ".join(repr(float(min(r, RANGE_MAX))) for r in rec.ranges)
            fov = INCREMENT * (N_BEAMS - 1)
            s = _stamp(rec.stamp_ns)
            lines.append(f"ROBOTLASER1 0 {ANGLE_MIN!r} {fov!r} {INCREMENT!r} {RANGE_MAX!r} "
                         f"0.01 0 {N_BEAMS} {ranges} 0 {MOUNT[0]!r} {MOUNT[1]!r} 0.0 "
                         f"0.0 0.0 0.0 0 0 0 0 0 {s} testhost {s}")
        elif isinstance(rec, Odometry):
            x, y, th, tv, rv = _odometry_pose(k)
            k += 1
            s = _stamp(rec.stamp_ns)
            lines.append(f"ODOM {x!r} {y!r} {th!r} {tv!r} {rv!r} 0.0 {s} testhost {s}")
    path.write_text("\n".join(lines) + "\n")
    return path


def write_contract_logs(folder: Path) -> dict[str, list[Path]]:
    """The contract records in every registered log kind (each kind: its logs), written
    by the libraries' own writers (rosbags, mcap through rosbags, loctool's ingest)."""
    recs = contract_records()
    folder.mkdir(parents=True, exist_ok=True)
    mcap = write_ros_log(folder / "log.mcap", "mcap", recs)
    split = folder / "split"
    split.mkdir()
    half = recs[0][1] + 500_000_000
    write_ros_log(split / "a.mcap", "mcap", [r for r in recs if r[1] < half])
    write_ros_log(split / "b.mcap", "mcap", [r for r in recs if r[1] >= half])
    carmen = write_carmen_records(folder / "log.clf", recs)
    (folder / "log.clf.bz2").write_bytes(bz2.compress(carmen.read_bytes()))
    dataset = folder / "dataset"
    dataset.mkdir()
    ingest_log(mcap, dataset, ReadOptions())
    return {
        "mcap": [mcap],
        "mcap-folder": [split],
        "ros1": [write_ros_log(folder / "log.bag", "ros1", recs)],
        "ros2": [write_ros_log(folder / "sqlite", "ros2", recs),
                 write_ros_log(folder / "ros2mcap", "ros2-mcap", recs)],
        "carmen": [carmen, folder / "log.clf.bz2"],
        "dataset": [dataset],
    }


def load_benchmark(name: str):
    """A script of benchmarks/ as a module (the tests drive the benchmarks' own steps)."""
    import importlib.util
    import sys

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod          # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod
