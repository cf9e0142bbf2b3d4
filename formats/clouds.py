"""Point-cloud files: PCD and PLY through open3d, KITTI .bin (float32 x y z intensity)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from loctool.pipeline.errors import FormatError

log = logging.getLogger("loctool")


#: a PCD or PLY header is text; one longer than this is no header
_MAX_HEADER_BYTES = 65536

#: bytes per value of the PLY property types
_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
              "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
              "float": 4, "float32": 4, "double": 8, "float64": 8}

#: LZF (PCD's binary_compressed) expands a block by at most ~90 times
_LZF_MAX_RATIO = 100


def _header_lines(path: Path, first: bytes, last: bytes) -> tuple[list[str], int]:
    """The header lines of a PCD/PLY (up to and including the line starting with ``last``)
    and the byte offset where its data begins."""
    with open(path, "rb") as fh:
        head = fh.read(_MAX_HEADER_BYTES)
    if first and not head.startswith(first):
        raise FormatError(f"{path} is not a {path.suffix[1:].upper()} file (it does not start "
                          f"with {first.decode()!r})")
    lines, pos = [], 0
    while True:
        nl = head.find(b"\n", pos)
        if nl < 0:
            raise FormatError(f"{path}: header without a `{last.decode()}` line in its first "
                              f"{_MAX_HEADER_BYTES} bytes (truncated or not a point cloud)")
        line = head[pos:nl].decode("ascii", "replace").strip()
        pos = nl + 1
        lines.append(line)
        if line.startswith(last.decode()):
            return lines, pos


def _count(text: str, path: Path, key: str) -> int:
    try:
        n = int(text)
    except ValueError as err:
        raise FormatError(f"{path}: header `{key}` must be a whole number, got {text!r}") from err
    if n < 0:
        raise FormatError(f"{path}: header `{key}` must be >= 0, got {n}")
    return n


def _check_lines(path: Path, offset: int, rows: int, claim: str) -> None:
    """An ASCII body must hold a line per row (open3d returns a short file's missing rows
    as garbage); counted in blocks, without decoding."""
    lines, last = 0, b"\n"
    with open(path, "rb") as fh:
        fh.seek(offset)
        while lines < rows and (block := fh.read(1 << 22)):
            lines += block.count(b"\n")
            last = block[-1:]
    lines += last != b"\n"              # a last line without its newline
    if lines < rows:
        raise FormatError(f"{path}: the header claims {claim} but only {lines} data lines "
                          "follow it: the file is truncated or its header is wrong")


def _check_pcd(path: Path, size: int) -> int:
    """The point count a PCD header claims, once the file is known to be large enough to
    hold it (a header claiming 1e9 points would make open3d allocate for them)."""
    lines, offset = _header_lines(path, b"", b"DATA")
    head = {ln.split()[0].upper(): ln.split()[1:] for ln in lines
            if ln and not ln.startswith("#")}
    try:
        sizes = [int(v) for v in head["SIZE"]]
        counts = [int(v) for v in head.get("COUNT", ["1"] * len(sizes))]
        data = head["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as err:
        raise FormatError(f"{path}: PCD header lacks or garbles SIZE, COUNT or DATA ({err})"
                          ) from err
    if "POINTS" in head:
        points = _count(head["POINTS"][0], path, "POINTS")
    else:
        points = _count(head["WIDTH"][0], path, "WIDTH") * _count(
            head.get("HEIGHT", ["1"])[0], path, "HEIGHT")
    point_bytes = sum(a * b for a, b in zip(sizes, counts))
    left = size - offset
    if data == "binary":
        need = points * point_bytes
    elif data == "binary_compressed":
        with open(path, "rb") as fh:
            fh.seek(offset)
            sizes8 = np.frombuffer(fh.read(8).ljust(8, b"\0"), "<u4")
        need = int(sizes8[0]) + 8
        if points * point_bytes > _LZF_MAX_RATIO * max(int(sizes8[0]), 1):
            need = max(need, points * point_bytes // _LZF_MAX_RATIO)
    else:                       # ascii: a line per point
        _check_lines(path, offset, points, f"{points} points")
        need = 0
    if need > left:
        raise FormatError(f"{path}: the header claims {points} points ({data}, about {need} "
                          f"bytes) but only {left} bytes follow it: the file is truncated "
                          "or its header is wrong")
    return points


@dataclass
class _PlyElement:
    """An `element` line of a PLY header: its name, row count and bytes a row at least
    (list properties counted at their shortest)."""

    name: str
    count: int
    row_bytes: int = 0


def _ply_elements(lines: list[str], path: Path) -> tuple[str, list[_PlyElement]]:
    """The format and the elements a PLY header declares, their property types checked."""
    fmt, elements = "", []
    for ln in lines:
        tok = ln.split()
        if not tok:
            continue
        if tok[0] == "format" and len(tok) > 1:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3:
            elements.append(_PlyElement(tok[1], _count(tok[2], path, f"element {tok[1]}")))
        elif tok[0] == "property" and elements:
            typ = tok[2] if tok[1] == "list" and len(tok) > 2 else tok[1]
            if typ not in _PLY_SIZES:
                raise FormatError(f"{path}: PLY property type {typ!r} unknown ({ln!r})")
            elements[-1].row_bytes += _PLY_SIZES[typ]
    return fmt, elements


def _check_ply(path: Path, size: int) -> int:
    """The vertex count a PLY header claims, once the file is known to be large enough to
    hold every element it declares (list properties counted at their shortest)."""
    lines, offset = _header_lines(path, b"ply", b"end_header")
    fmt, elements = _ply_elements(lines, path)
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        raise FormatError(f"{path}: the PLY header declares no `element vertex`")
    if fmt.startswith("binary"):
        need = sum(e.count * e.row_bytes for e in elements)
    else:                       # ascii: a line per element row
        rows = sum(e.count for e in elements)
        claim = f"{vertex.count} vertices" + (f" ({rows} rows in all)"
                                              if rows != vertex.count else "")
        _check_lines(path, offset, rows, claim)
        need = 0
    left = size - offset
    if need > left:
        raise FormatError(f"{path}: the header claims {vertex.count} vertices ({fmt or 'ascii'}"
                          f", at least {need} bytes) but only {left} bytes follow it: "
                          "the file is truncated or its header is wrong")
    return vertex.count


def _finite_points(pts: np.ndarray, path: Path) -> np.ndarray:
    """The points with finite coordinates (NaN marks no return in organised clouds)."""
    ok = np.isfinite(pts).all(axis=1)
    if not ok.all():
        log.info("%s: %d of %d points have NaN/inf coordinates and are left out", path,
                 int((~ok).sum()), len(pts))
        pts = pts[ok]
    if len(pts) == 0:
        raise FormatError(f"{path}: no point has finite coordinates")
    return pts


def read_cloud(path: Path) -> np.ndarray:
    """The (N, 3) points of a .pcd, .ply or KITTI .bin file (points with NaN/inf
    coordinates left out). A header claiming more data than the file holds (truncated, or
    1e9 points) is a FormatError before anything is allocated."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".bin":
        raw = np.fromfile(path, dtype=np.float32)
        if raw.size == 0 or raw.size % 4:
            raise FormatError(f"{path}: a KITTI .bin holds float32 x y z intensity records; "
                              f"{raw.size * 4} bytes is not a whole number of them")
        return _finite_points(raw.reshape(-1, 4)[:, :3].astype(np.float64), path)
    if suffix not in (".pcd", ".ply"):
        raise FormatError(f"{path}: unknown point-cloud format {suffix or '(none)'}; use .pcd, "
                          ".ply or a KITTI .bin")
    size = path.stat().st_size
    claimed = (_check_pcd if suffix == ".pcd" else _check_ply)(path, size)
    import open3d as o3d  # lazily: it needs libusb and takes a second to import

    # open3d's own warnings would be extra stderr lines; its failures are reported below
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pc = o3d.io.read_point_cloud(path)
    pts = np.asarray(pc.points, float)
    if len(pts) == 0:
        raise FormatError(f"{path}: open3d read no points (not a valid {suffix[1:].upper()} "
                          "file?)")
    if len(pts) != claimed:
        raise FormatError(f"{path}: open3d read {len(pts)} of the {claimed} points its header "
                          "claims: the file is damaged")
    return _finite_points(pts, path)


def write_kitti_bin(path: Path, points: np.ndarray) -> None:
    """(N, 3) or (N, 4) points as a KITTI .bin (intensity 0 when not given)."""
    p = np.asarray(points, np.float32)
    if p.shape[1] == 3:
        p = np.column_stack([p, np.zeros(len(p), np.float32)])
    p.astype(np.float32).tofile(path)


def write_ply(path: Path, points: np.ndarray) -> int:
    """(N, 3) points as a binary PLY through open3d (Open3D, CloudCompare, Foxglove and
    PCL read it); returns the count. Thinning is the stage's choice, made before."""
    import open3d as o3d  # lazily

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
    if not o3d.io.write_point_cloud(Path(path), pc, write_ascii=False):
        raise FormatError(f"{path}: open3d could not write the point cloud")
    return len(pc.points)
