"""VTK XML PolyData (``.vtp``) export of grains and contacts for ParaView (capabilities X4).

Written with numpy and the standard library only (format: VTK "XML File
Formats", PolyData; ParaView and the VTK readers open it). Two encodings:
``"ascii"`` (readable, larger) and ``"raw"`` (binary appended data block with
UInt64 size headers, for large 3D packings). `read_vtp` reads both back (used
by the tests and handy for checks without VTK installed).

Cells of a PolyData piece are ordered Verts, Lines, Polys; cell data follows
that order. Each writer below emits one kind of cell per file.
"""

from __future__ import annotations

import io
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Mapping

import numpy as np

from granjax.io.results import atomic_write

__all__ = ["read_vtp", "write_contacts", "write_grains", "write_vtp"]

_VTK_TYPES = {np.dtype(np.float64): "Float64", np.dtype(np.float32): "Float32",
              np.dtype(np.int64): "Int64", np.dtype(np.int32): "Int32", np.dtype(np.uint8): "UInt8",
              np.dtype(np.int8): "Int8", np.dtype(np.int16): "Int16", np.dtype(np.uint16): "UInt16",
              np.dtype(np.uint32): "UInt32", np.dtype(np.uint64): "UInt64"}
_NP_TYPES = {v: k for k, v in _VTK_TYPES.items()}


def _array(a) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype == bool:
        a = a.astype(np.uint8)
    if a.dtype not in _VTK_TYPES:
        a = a.astype(np.float64 if a.dtype.kind == "f" else np.int64)
    return np.ascontiguousarray(a.astype(a.dtype.newbyteorder("<")))


def _cells(cells) -> tuple[np.ndarray, np.ndarray]:
    """(connectivity, offsets) from a list of index arrays or an [C, k] array."""
    if isinstance(cells, np.ndarray) and cells.ndim == 2:
        conn = cells.reshape(-1).astype(np.int64)
        offs = np.arange(1, len(cells) + 1, dtype=np.int64) * cells.shape[1]
        return conn, offs
    cells = [np.asarray(c, dtype=np.int64).reshape(-1) for c in cells]
    if not cells:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(cells), np.cumsum([len(c) for c in cells]).astype(np.int64)


def write_vtp(path: str | Path, points, *, verts=None, lines=None, polys=None,
              point_data: Mapping[str, object] | None = None,
              cell_data: Mapping[str, object] | None = None, encoding: str = "ascii") -> Path:
    """Write a PolyData file (atomic).

    Args:
      points: [P, 2] or [P, 3] coordinates (2D padded with z = 0).
      verts / lines / polys: cells as lists of point-index arrays or [C, k] arrays.
      point_data: name → [P] or [P, c] arrays. cell_data: name → [C_total] or
        [C_total, c] arrays, C_total = #verts + #lines + #polys in that order.
      encoding: "ascii" or "raw" (binary appended).
    """
    if encoding not in ("ascii", "raw"):
        raise ValueError(f"encoding must be 'ascii' or 'raw', got {encoding!r}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f"points must be [P, 2] or [P, 3], got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points contain NaN or Inf")
    if pts.shape[1] == 2:
        pts = np.concatenate([pts, np.zeros((len(pts), 1))], 1)
    n_pts = len(pts)
    groups = {}
    for name, cells in (("Verts", verts), ("Lines", lines), ("Polys", polys)):
        conn, offs = _cells([] if cells is None else cells)
        if len(conn) and (conn.min() < 0 or conn.max() >= n_pts):
            raise ValueError(f"{name} refer to point indices outside [0, {n_pts})")
        groups[name] = (conn, offs)
    n_cells = sum(len(o) for _, o in groups.values())
    blocks: list[bytes] = []
    offset = [0]

    def data_array(name: str | None, a, n_comp: int | None = None) -> str:
        a = _array(a)
        attrs = f'type="{_VTK_TYPES[a.dtype]}"' + (f' Name="{name}"' if name else "")
        if n_comp is not None:
            attrs += f' NumberOfComponents="{n_comp}"'
        if encoding == "ascii":
            text = " ".join(map(repr, a.reshape(-1).tolist())) if a.dtype.kind == "f" else \
                " ".join(map(str, a.reshape(-1).tolist()))
            return f'<DataArray {attrs} format="ascii">{text}</DataArray>'
        raw = a.tobytes()
        block = np.asarray(len(raw), dtype="<u8").tobytes() + raw
        attrs += f' format="appended" offset="{offset[0]}"'
        offset[0] += len(block)
        blocks.append(block)
        return f"<DataArray {attrs}/>"

    def attributes(data, n, tag):
        out = [f"<{tag}>"]
        for name, a in (data or {}).items():
            a = np.asarray(a)
            if a.shape[:1] != (n,) or a.ndim > 2:
                raise ValueError(f"{tag} '{name}' must have shape [{n}] or [{n}, c], got {a.shape}")
            out.append(data_array(name, a, a.shape[1] if a.ndim == 2 else None))
        out.append(f"</{tag}>")
        return out

    body = [f'<Piece NumberOfPoints="{n_pts}" NumberOfVerts="{len(groups["Verts"][1])}" '
            f'NumberOfLines="{len(groups["Lines"][1])}" NumberOfStrips="0" '
            f'NumberOfPolys="{len(groups["Polys"][1])}">']
    body += attributes(point_data, n_pts, "PointData")
    body += attributes(cell_data, n_cells, "CellData")
    body += ["<Points>", data_array("Points", pts, 3), "</Points>"]
    for name, (conn, offs) in groups.items():
        body += [f"<{name}>", data_array("connectivity", conn), data_array("offsets", offs), f"</{name}>"]
    body.append("</Piece>")
    head = ('<?xml version="1.0"?>\n<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian" '
            'header_type="UInt64">\n<PolyData>\n')
    xml = head + "\n".join(body) + "\n</PolyData>\n"
    if encoding == "raw":
        payload = xml.encode() + b'<AppendedData encoding="raw">\n_' + b"".join(blocks) + \
            b"\n</AppendedData>\n</VTKFile>\n"
    else:
        payload = (xml + "</VTKFile>\n").encode()
    return atomic_write(path, payload)


def write_grains(path: str | Path, nodes, node_mask=None, *, grain_data: Mapping[str, object] | None = None,
                 faces=None, encoding: str = "ascii") -> Path:
    """Grains as one cell each: 2D outline polygons, 3D node clouds or triangle meshes.

    Args:
      nodes: [N, M, d] world-frame surface nodes (2D: ordered along the outline).
      node_mask: [N, M] real nodes (default all).
      grain_data: name → [N] or [N, c] per-grain values (e.g. template index,
        speed, F^n); a ``grain`` id array is always added.
      faces: 3D only, [F, 3] node indices of a triangle mesh shared by all grains
        (indices into each grain's M nodes): writes triangles instead of point clouds.

    2D grains become polygons (Polys); 3D grains without faces become one
    poly-vertex cell (Verts) per grain; with faces, F triangles per grain carry
    the grain's data.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    if nodes.ndim != 3 or nodes.shape[-1] not in (2, 3):
        raise ValueError(f"nodes must be [N, M, 2] or [N, M, 3], got {nodes.shape}")
    n, m, d = nodes.shape
    mask = np.ones((n, m), bool) if node_mask is None else np.asarray(node_mask, bool)
    if mask.shape != (n, m):
        raise ValueError(f"node_mask must have shape [{n}, {m}], got {mask.shape}")
    data = {"grain": np.arange(n, dtype=np.int64)}
    for k, v in (grain_data or {}).items():
        v = np.asarray(v)
        if v.shape[:1] != (n,):
            raise ValueError(f"grain_data '{k}' must have leading size N={n}, got {v.shape}")
        data[k] = v
    pts = nodes[mask]
    start = np.concatenate([[0], np.cumsum(mask.sum(1))[:-1]])
    cells = [start[i] + np.arange(mask[i].sum()) for i in range(n)]
    if d == 2:
        return write_vtp(path, pts, polys=cells, cell_data=data, encoding=encoding)
    if faces is None:
        return write_vtp(path, pts, verts=cells, cell_data=data, encoding=encoding)
    faces = np.asarray(faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= m:
        raise ValueError(f"faces must be [F, 3] node indices in [0, {m}), got shape {faces.shape}")
    if not mask.all():
        raise ValueError("faces need every node of every grain (node_mask all True)")
    tris = (np.arange(n)[:, None, None] * m + faces[None]).reshape(-1, 3)
    return write_vtp(path, nodes.reshape(-1, d), polys=tris,
                     cell_data={k: np.repeat(v, len(faces), axis=0) for k, v in data.items()},
                     encoding=encoding)


def write_contacts(path: str | Path, centroids, pairs, force, *, pair_mask=None,
                   encoding: str = "ascii") -> Path:
    """Grain–grain contacts as lines between centroids with the force magnitude as cell data.

    Args:
      centroids: [N, d] grain centroids, m.
      pairs: [K, 2] contacting grains (negative index = wall; such rows are skipped).
      force: [K] normal force magnitude, N, or [K, d] force vectors (magnitude and vector written).
      pair_mask: [K] valid rows of a fixed-capacity list.
    """
    c = np.asarray(centroids, dtype=np.float64)
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    f = np.asarray(force, dtype=np.float64)
    if f.shape[:1] != (len(p),):
        raise ValueError(f"force must have leading size K={len(p)}, got {f.shape}")
    keep = (p >= 0).all(1)
    if pair_mask is not None:
        keep &= np.asarray(pair_mask, bool)
    if np.any(p[keep] >= len(c)):
        raise ValueError(f"pairs refer to grains outside [0, {len(c)})")
    p, f = p[keep], f[keep]
    data = {"force": np.linalg.norm(f, axis=1) if f.ndim == 2 else np.abs(f),
            "grain_i": p[:, 0], "grain_j": p[:, 1]}
    if f.ndim == 2:
        data["force_vector"] = np.concatenate([f, np.zeros((len(f), 3 - f.shape[1]))], 1)
    return write_vtp(path, c, lines=p, cell_data=data, encoding=encoding)


def read_vtp(path: str | Path) -> dict:
    """Read a PolyData file written by `write_vtp` (ascii or raw appended).

    Returns {"points": [P, 3], "verts"/"lines"/"polys": list of index arrays,
    "point_data": {...}, "cell_data": {...}}.
    """
    raw = Path(path).read_bytes()
    appended = b""
    marker = raw.find(b'<AppendedData encoding="raw">')
    if marker >= 0:
        start = raw.index(b"_", marker) + 1
        end = raw.rindex(b"</AppendedData>")
        appended = raw[start:end]
        raw = raw[:marker] + b"</VTKFile>"
    root = ET.parse(io.BytesIO(raw)).getroot()
    if root.get("type") != "PolyData":
        raise ValueError(f"{path}: not a PolyData file")
    piece = root.find("PolyData/Piece")

    def decode(el) -> np.ndarray:
        dtype = _NP_TYPES[el.get("type")]
        if el.get("format") == "appended":
            off = int(el.get("offset"))
            nbytes = int(np.frombuffer(appended[off: off + 8], "<u8")[0])
            a = np.frombuffer(appended[off + 8: off + 8 + nbytes], dtype.newbyteorder("<")).astype(dtype)
        else:
            text = (el.text or "").split()
            a = np.array([float(t) for t in text] if dtype.kind == "f" else [int(t) for t in text], dtype=dtype)
        k = int(el.get("NumberOfComponents", "1"))
        return a.reshape(-1, k) if k > 1 else a

    out = {"points": decode(piece.find("Points/DataArray")), "point_data": {}, "cell_data": {}}
    for tag, key in (("PointData", "point_data"), ("CellData", "cell_data")):
        section = piece.find(tag)
        for el in (section if section is not None else []):
            out[key][el.get("Name")] = decode(el)
    for tag in ("Verts", "Lines", "Polys"):
        el = piece.find(tag)
        arrays = {a.get("Name"): decode(a) for a in el} if el is not None else {}
        conn = arrays.get("connectivity", np.zeros(0, np.int64))
        offs = arrays.get("offsets", np.zeros(0, np.int64))
        out[tag.lower()] = np.split(conn, offs[:-1]) if len(offs) else []
        declared = int(piece.get(f"NumberOf{tag}", "0"))
        if declared != len(out[tag.lower()]):
            raise ValueError(f"{path}: {tag} count {len(out[tag.lower()])} != declared {declared}")
    return out
