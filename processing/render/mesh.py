"""Triangle meshes: primitives (sphere, box, plane) and a small Wavefront OBJ parser.

A mesh is a triangle soup: ``positions`` and ``normals`` (N*3, 3) float32, three rows per triangle.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from processing.errors import InputError


@dataclass
class Mesh:
    positions: np.ndarray
    normals: np.ndarray

    def __post_init__(self):
        self.positions = np.ascontiguousarray(self.positions, dtype=np.float32)
        self.normals = np.ascontiguousarray(self.normals, dtype=np.float32)


def sphere(radius: float = 0.5, segments: int = 128, rings: int = 64) -> Mesh:
    """UV sphere centred at the origin with exact (analytic) vertex normals."""
    th = np.linspace(0.0, np.pi, rings + 1)
    ph = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    t, p = np.meshgrid(th, ph, indexing="ij")
    n = np.stack([np.sin(t) * np.sin(p), np.cos(t), np.sin(t) * np.cos(p)], axis=-1)
    a, b = n[:-1, :-1], n[:-1, 1:]
    c, d = n[1:, :-1], n[1:, 1:]
    tri = np.concatenate([np.stack([a, c, b], axis=2), np.stack([b, c, d], axis=2)], axis=0).reshape(-1, 3)
    return Mesh(tri * radius, tri)


def _grid(origin: np.ndarray, du: np.ndarray, dv: np.ndarray, n: int) -> np.ndarray:
    """Triangles (n*n*2*3, 3) of the parallelogram origin + [0,1] du + [0,1] dv cut into n x n
    quads, wound counter-clockwise seen along du x dv."""
    t = np.arange(n + 1) / n
    g = origin + t[:, None, None] * du + t[None, :, None] * dv          # (n+1, n+1, 3)
    a, b, c, d = g[:-1, :-1], g[1:, :-1], g[1:, 1:], g[:-1, 1:]
    return np.stack([a, b, c, a, c, d], axis=2).reshape(-1, 3)


def box(size=(1.0, 1.0, 1.0), divisions: int = 16) -> Mesh:
    """Axis-aligned box centred at the origin with flat face normals; each face is cut into
    divisions x divisions quads, so the per-vertex sky occlusion resolves across a face."""
    hs = np.asarray(size, dtype=np.float64) / 2.0
    pos, nor = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u, v = (axis + 1) % 3, (axis + 2) % 3   # e_u x e_v = e_axis
            if sign < 0:
                u, v = v, u                      # keep the winding outward
            o = np.zeros(3)
            o[axis], o[u], o[v] = sign * hs[axis], -hs[u], -hs[v]
            du, dv = np.zeros(3), np.zeros(3)
            du[u], dv[v] = 2 * hs[u], 2 * hs[v]
            tri = _grid(o, du, dv, divisions)
            nrm = np.zeros(3)
            nrm[axis] = sign
            pos.append(tri)
            nor.append(np.tile(nrm, (len(tri), 1)))
    return Mesh(np.concatenate(pos), np.concatenate(nor))


def plane(size=(1.0, 1.0), divisions: int = 32) -> Mesh:
    """A rectangle in the object's XZ plane facing +Y (rendered double-sided), cut into
    divisions x divisions quads for the per-vertex sky occlusion."""
    sx, sz = np.asarray(size, dtype=np.float64) / 2.0
    tri = _grid(np.array([-sx, 0.0, -sz]), np.array([0.0, 0.0, 2 * sz]), np.array([2 * sx, 0.0, 0.0]), divisions)
    return Mesh(tri, np.tile([0.0, 1.0, 0.0], (len(tri), 1)))


# ---------------------------------------------------------------- OBJ
def _polygon_triangles(pts: np.ndarray) -> list[tuple[int, int, int]]:
    """Ear-clipping triangulation of a (planar, simple) polygon given its 3D corners."""
    n = len(pts)
    if n == 3:
        return [(0, 1, 2)]
    normal = np.zeros(3)
    for i in range(n):  # Newell's method
        a, b = pts[i], pts[(i + 1) % n]
        normal += np.cross(a, b)
    if np.linalg.norm(normal) < 1e-20:
        return [(0, i, i + 1) for i in range(1, n - 1)]
    normal /= np.linalg.norm(normal)
    idx = list(range(n))
    tris = []
    guard = 0
    while len(idx) > 3 and guard < 4 * n * n:
        guard += 1
        m = len(idx)
        for k in range(m):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % m]
            a, b, c = pts[i0], pts[i1], pts[i2]
            if np.dot(np.cross(b - a, c - b), normal) <= 1e-12:
                continue  # reflex or degenerate corner
            inside = False
            for j in idx:
                if j in (i0, i1, i2):
                    continue
                p = pts[j]
                if (np.dot(np.cross(b - a, p - a), normal) >= 0 and np.dot(np.cross(c - b, p - b), normal) >= 0
                        and np.dot(np.cross(a - c, p - c), normal) >= 0):
                    inside = True
                    break
            if not inside:
                tris.append((i0, i1, i2))
                idx.pop(k)
                break
        else:
            break  # no ear found (non-simple polygon): fan the rest
    if len(idx) == 3:
        tris.append(tuple(idx))
    elif len(idx) > 3:
        tris.extend((idx[0], idx[i], idx[i + 1]) for i in range(1, len(idx) - 1))
    return tris


def _index(tok: str, count: int, path: Path, lineno: int) -> int:
    try:
        i = int(tok)
    except ValueError:
        raise InputError(f"{path}:{lineno}: bad index {tok!r}") from None
    i = i - 1 if i > 0 else count + i
    if not 0 <= i < count:
        raise InputError(f"{path}:{lineno}: index {tok} out of range")
    return i


def load_obj(path: str | Path) -> Mesh:
    """Parse v / vn / f (v, v/vt, v//vn, v/vt/vn, negative indices); other statements are ignored.

    Polygons are ear-clipped; corners without a normal get the area-weighted average of the
    face normals around their vertex (smooth shading)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"OBJ file not found: {path}")
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise InputError(f"cannot read OBJ {path}: {exc}") from None
    verts, norms = [], []
    corner_v, corner_n = [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        tag = parts[0]
        try:
            if tag == "v":
                verts.append([float(x) for x in parts[1:4]])
                if len(verts[-1]) != 3:
                    raise ValueError
            elif tag == "vn":
                norms.append([float(x) for x in parts[1:4]])
                if len(norms[-1]) != 3:
                    raise ValueError
        except ValueError:
            raise InputError(f"{path}:{lineno}: bad {tag} line") from None
        if tag != "f":
            continue
        if len(parts) < 4:
            raise InputError(f"{path}:{lineno}: a face needs at least 3 corners")
        fv, fn = [], []
        for tok in parts[1:]:
            sub = tok.split("/")
            fv.append(_index(sub[0], len(verts), path, lineno))
            fn.append(_index(sub[2], len(norms), path, lineno) if len(sub) > 2 and sub[2] else -1)
        pts = np.asarray([verts[i] for i in fv], dtype=np.float64)
        for tri in _polygon_triangles(pts):
            corner_v.extend(fv[i] for i in tri)
            corner_n.extend(fn[i] for i in tri)
    if not corner_v:
        raise InputError(f"{path}: no faces")
    V = np.asarray(verts, dtype=np.float64)
    if not np.isfinite(V).all():
        raise InputError(f"{path}: non-finite vertex coordinates")
    cv = np.asarray(corner_v)
    cn = np.asarray(corner_n)
    pos = V[cv]
    tri = pos.reshape(-1, 3, 3)
    fnorm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 x area
    acc = np.zeros_like(V)
    np.add.at(acc, cv.reshape(-1, 3), np.repeat(fnorm[:, None, :], 3, axis=1))
    smooth = acc[cv]
    nor = np.where((cn >= 0)[:, None], np.asarray(norms, dtype=np.float64)[np.maximum(cn, 0)] if norms else 0.0, smooth)
    ln = np.linalg.norm(nor, axis=1, keepdims=True)
    face_n = np.repeat(fnorm, 3, axis=0)
    fl = np.linalg.norm(face_n, axis=1, keepdims=True)
    nor = np.where(ln > 1e-20, nor / np.where(ln > 1e-20, ln, 1.0),
                   face_n / np.where(fl > 1e-20, fl, 1.0))
    return Mesh(pos, nor)
