"""Golden digests of every stage's run folder on the bundled samples (with --mcap).

`make golden` runs each command below into a scratch folder and compares the digest of every
artefact with `tests/golden/golden.json`; `make golden UPDATE=1` rewrites that file. Timing
fields are removed before hashing (metrics.json: wall/stage times, rates; run.yaml: start
time, wall time; junit.xml/summary.*: job seconds), absolute paths are replaced by
placeholders, run.log is left out (its lines carry clock times), and result.mcap is compared
as its decoded messages: every non-float field exactly, the floats by their sums to 1e-7
(see mcap_summary). Everything else must come out byte for byte the same: it is how a
refactoring proves it changed no behaviour.

    python tests/golden/run_golden.py [--update] [--only NAME ...] [--keep DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[2]
GOLDEN = Path(__file__).with_name("golden.json")
RUN0 = "$REPO/samples/office/run_000/log.mcap"
RUN1 = "$REPO/samples/office/run_001/log.mcap"
WORLD = "$REPO/samples/office/world.yaml"
SMALL_SIM = ["--set", "simulate.runs=1", "--set", "simulate.laser.beams=90"]

#: (name, argv): $REPO is the repository, $W the scratch folder; each writes $W/<name>
COMMANDS: list[tuple[str, list[str]]] = [
    ("ingest", ["ingest", RUN0]),
    ("odometry", ["odometry", RUN0]),
    ("odometry_imu", ["odometry", RUN0, "--fuse", "imu"]),
    ("lines", ["lines", RUN0]),
    ("map_grid", ["build-map", RUN0, "--set", "slam.anchor=ground_truth"]),
    ("map_lines", ["build-map", RUN0, "--type", "lines", "--poses", "$W/map_grid/trajectory.tum"]),
    ("localize_ekf", ["localize", RUN1, "--method", "ekf", "--map",
                      "$W/map_lines/map_lines.yaml"]),
    ("localize_ekf_beacons", ["localize", RUN1, "--method", "ekf", "--map", WORLD]),
    ("localize_triangulation", ["localize", RUN1, "--method", "triangulation", "--map", WORLD]),
    ("localize_mcl", ["localize", RUN1, "--method", "mcl", "--map", "$W/map_grid/map.yaml"]),
    ("localize_grid", ["localize", RUN1, "--method", "grid", "--map", WORLD,
                       "--initial-pose", "17.5,9.5,3.14159"]),
    ("sim_corridor", ["simulate", "corridor", "--set", "simulate.runs=1"]),
    ("localize_topological", ["localize", "$W/sim_corridor/run_000/log.mcap", "--method",
                              "topological", "--map", "$W/sim_corridor/topological.yaml"]),
    ("evaluate", ["evaluate", "$W/localize_ekf/trajectory.tum", "--ref", RUN1, "--ref-topic",
                  "/ground_truth", "--max-diff", "0.02"]),
    ("optimize", ["optimize", "$W/map_grid/graph.g2o"]),
    ("sim_square", ["simulate", "square-path", "--set", "simulate.errors.E_d=1.004",
                    "--set", "simulate.errors.E_b=1.012", "--set", "simulate.laser.beams=8"]),
    ("calibrate_square", ["calibrate", "square-path", "$W/sim_square"]),
    ("calibrate_odometry", ["calibrate", "odometry", RUN0]),
    ("sim_lidar3d", ["simulate", "lidar3d", "--set", "simulate.runs=1",
                     "--set", "simulate.lidar3d.azimuth_steps=180"]),
    # kiss-icp and open3d sum in parallel: one thread makes them repeat to the last digit
    ("map_lidar3d", ["build-map", "$W/sim_lidar3d/run_000/log.mcap", "--lidar", "3d",
                     "--set", "lidar3d.kiss.max_range=40", "--set", "lidar3d.kiss.threads=1"]),
    ("register", ["register", "$W/clouds/source.ply", "$W/clouds/target.ply",
                  "--set", "register.threads=1"]),
]

TIMING_KEYS = {"wall_time_s", "time_s", "start_time", "seconds", "time_per_scan_ms"}
TIMING_SUFFIXES = ("_per_second", "_fps", "_per_s")


def _strip(obj: Any) -> Any:
    if isinstance(obj, dict):
        if str(obj.get("path", "")).startswith("$W") and Path(
                str(obj["path"]).replace("$W", "")).suffix == "":
            # an input folder written by an earlier command: its run.log and timings vary
            obj = {k: v for k, v in obj.items() if k not in ("sha256", "size_bytes")}
        return {k: _strip(v) for k, v in obj.items()
                if k not in TIMING_KEYS and not str(k).endswith(TIMING_SUFFIXES)}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _normalise(path: Path, w: Path) -> bytes:
    """The bytes that must not change: timing fields out, absolute paths as placeholders."""
    data = path.read_bytes()
    if path.suffix in (".json", ".yaml", ".md", ".xml", ".csv", ".tum", ".g2o", ".txt"):
        text = data.decode("utf-8", "replace").replace(str(w), "$W").replace(str(REPO), "$REPO")
        if path.suffix == ".json":
            text = json.dumps(_strip(json.loads(text)), indent=1, sort_keys=True)
        elif path.name == "run.yaml":
            text = yaml.safe_dump(_strip(yaml.safe_load(text)), sort_keys=True)
        elif path.suffix == ".xml":
            text = re.sub(r'time="[^"]*"', 'time=""', text)
        return text.encode()
    return data


def _walk(obj: Any, path: str, text: list[str], sums: dict[str, list[float]]) -> None:
    """A decoded ROS message: everything but its floats as text, the floats summed per
    field (their sum and the sum of their magnitudes)."""
    import numpy as np

    if isinstance(obj, float) or (isinstance(obj, np.ndarray) and obj.dtype.kind == "f"):
        v = np.asarray(obj, float).ravel()
        acc = sums.setdefault(path, [0.0, 0.0, 0])
        acc[0] += float(v.sum())
        acc[1] += float(np.abs(v).sum())
        acc[2] += v.size
    elif isinstance(obj, (bool, int, str, bytes, np.ndarray)):
        text.append(f"{path}={obj.tolist() if isinstance(obj, np.ndarray) else obj!r};")
    elif isinstance(obj, (list, tuple)):
        text.append(f"{path}[{len(obj)}];")
        for v in obj:
            _walk(v, path, text, sums)
    else:
        for name in getattr(obj, "__slots__", None) or sorted(vars(obj)):
            _walk(getattr(obj, name), f"{path}.{name}", text, sums)


def mcap_summary(path: Path) -> dict[str, Any]:
    """result.mcap as what must not change: the messages' topics, stamps, schemas and every
    non-float field (a digest), and each float field's sum and sum of magnitudes (compared
    to 1e-7 relative: values written from memory carry more digits than the text artefacts
    they used to be re-read from, and the writer library's bytes may change)."""
    from mcap_ros2.reader import read_ros2_messages

    text: list[str] = []
    sums: dict[str, list[float]] = {}
    for m in read_ros2_messages(str(path)):
        text.append(f"\n{m.channel.topic} {m.log_time_ns} {m.schema.name} ")
        _walk(m.ros_msg, m.channel.topic, text, sums)
    return {"structure": hashlib.sha256("".join(text).encode()).hexdigest()[:16],
            "sums": {k: [float(f"{a:.10g}"), float(f"{b:.10g}"), n]
                     for k, (a, b, n) in sorted(sums.items())}}


def same(ref: Any, got: Any) -> bool:
    """Equal digests, or mcap summaries equal within the float tolerance."""
    if isinstance(ref, str) or isinstance(got, str):
        return ref == got
    if ref["structure"] != got["structure"] or set(ref["sums"]) != set(got["sums"]):
        return False
    for k, (a, b, n) in ref["sums"].items():
        a2, b2, n2 = got["sums"][k]
        if n != n2 or abs(b - b2) > 1e-7 * max(abs(b), 1.0) + 1e-9 * n or \
                abs(a - a2) > 1e-7 * max(abs(b), 1.0) + 1e-9 * n:
            return False
    return True


def digest(folder: Path, w: Path) -> dict[str, Any]:
    """sha256 of every artefact of a run folder (run.log left out; result.mcap summarised)."""
    return {str(p.relative_to(folder)): mcap_summary(p) if p.suffix == ".mcap" else
            hashlib.sha256(_normalise(p, w)).hexdigest()[:16]
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != "run.log"}


def _clouds(folder: Path) -> None:
    """Two overlapping synthetic clouds (a box room) for `register`, written by open3d."""
    import numpy as np
    import open3d as o3d

    rng = np.random.default_rng(0)
    walls = []
    for axis, c in ((0, -4.0), (0, 4.0), (1, -3.0), (1, 3.0)):
        p = rng.uniform([-4, -3, 0], [4, 3, 2.5], (3000, 3))
        p[:, axis] = c
        walls.append(p)
    walls.append(np.column_stack([rng.uniform(-1, 0, 800), rng.uniform(0, 1, 800),
                                  rng.uniform(0, 1, 800)]))
    tgt = np.vstack(walls)
    a = 0.05
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    src = (tgt - [0.2, 0.1, 0.0]) @ R
    folder.mkdir(parents=True, exist_ok=True)
    for name, pts in (("source", src), ("target", tgt)):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        o3d.io.write_point_cloud(str(folder / f"{name}.ply"), pc, write_ascii=True)


def run_all(w: Path, only: set[str] | None, loctool: str) -> dict[str, Any]:
    """Run the commands into ``w``; {name: {file: digest}} and the seconds each took."""
    if not (w / "clouds").is_dir():
        _clouds(w / "clouds")
    out: dict[str, Any] = {}
    for name, argv in COMMANDS:
        if only and name not in only:
            continue
        args = [a.replace("$REPO", str(REPO)).replace("$W", str(w)) for a in argv]
        t = time.perf_counter()
        r = subprocess.run([loctool, "-q", *args, "-o", str(w / name), "--mcap"],
                           capture_output=True, text=True)
        secs = time.perf_counter() - t
        if r.returncode != 0:
            raise SystemExit(f"golden: {name} failed (exit {r.returncode}): {r.stderr.strip()}")
        out[name] = digest(w / name, w)
        print(f"{name:<24} {len(out[name]):>3} files {secs:6.1f} s", file=sys.stderr)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--update", action="store_true", help="rewrite golden.json")
    ap.add_argument("--only", nargs="*", help="run only these commands")
    ap.add_argument("--keep", type=Path, help="scratch folder to keep (default: a temp one)")
    ap.add_argument("--reuse", action="store_true", help="with --keep and --only: keep the "
                    "other commands' folders in it (their outputs are the inputs of these)")
    ap.add_argument("--loctool", default=str(Path(sys.executable).with_name("loctool")))
    a = ap.parse_args()
    w = a.keep or Path(tempfile.mkdtemp(prefix="loctool-golden-"))
    if a.keep and w.exists() and not a.reuse:
        shutil.rmtree(w)
    if a.reuse and a.only:
        for name in a.only:
            shutil.rmtree(w / name, ignore_errors=True)
    w.mkdir(parents=True, exist_ok=True)
    try:
        got = run_all(w.resolve(), set(a.only) if a.only else None, a.loctool)
    finally:
        if not a.keep:
            shutil.rmtree(w, ignore_errors=True)
    if a.update:
        old = json.loads(GOLDEN.read_text()) if GOLDEN.is_file() and a.only else {}
        GOLDEN.write_text(json.dumps({**old, **got}, indent=1, sort_keys=True) + "\n")
        print(f"golden: wrote {GOLDEN} ({len(got)} run folders)")
        return 0
    want = json.loads(GOLDEN.read_text())
    bad = []
    for name, files in got.items():
        ref = want.get(name)
        if ref is None:
            bad.append(f"{name}: not in golden.json")
            continue
        for f in sorted(set(files) | set(ref)):
            if f not in files or f not in ref or not same(ref[f], files[f]):
                bad.append(f"{name}/{f}: {str(ref.get(f))[:60]} -> {str(files.get(f))[:60]}")
    for line in bad:
        print(f"golden: differs: {line}")
    n = sum(len(v) for v in got.values())
    print(f"golden: {len(got)} run folders, {n} files, {len(bad)} differ")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
