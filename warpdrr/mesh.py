"""Iso-surfaces of a voxel grid as triangle meshes (for the 3-D view of registration traces).

:func:`isosurface` is marching cubes with every cube split into six tetrahedra around its main
diagonal (the Freudenthal / Kuhn split, "marching tetrahedra"). Splitting removes the ambiguous cube
configurations that make the classic 256-case tables leave holes, so the surface is closed and
consistently oriented wherever the level set is closed inside the grid, with vertices interpolated
linearly along grid edges exactly as marching cubes places them. It needs no lookup tables and no
dependency (scikit-image's Lewiner marching cubes would add about 15 MB of wheels for this one
function); the price is about twice as many triangles, which :func:`bone_mesh` bounds by averaging
the grid down first.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .geometry import Volume

__all__ = ["isosurface", "vertex_normals", "bone_mesh"]

# The eight cube corners as (dz, dy, dx) offsets; corner k has bits (dz, dy, dx) = k >> 2, k >> 1, k.
_CORNERS = np.array([[(k >> 2) & 1, (k >> 1) & 1, k & 1] for k in range(8)])
# Six tetrahedra per cube, all sharing the diagonal corner 0 -> corner 7: one per order in which
# the path from 0 to 7 steps along the three axes (z = 4, y = 2, x = 1). Neighbouring cubes cut their
# common face along the same diagonal, so the tetrahedra tile the grid face to face.
_TETS = np.array([[0, a, a + b, 7] for a, b in ((4, 2), (4, 1), (2, 4), (2, 1), (1, 4), (1, 2))])
# The six edges of a tetrahedron (pairs of its vertex slots).
_TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def _edge_slot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Index into _TET_EDGES of the edge between vertex slots a and b (arrays of equal shape)."""
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    table = np.full((4, 4), -1)
    table[_TET_EDGES[:, 0], _TET_EDGES[:, 1]] = np.arange(6)
    return table[lo, hi]


def isosurface(values, level: float, spacing=(1.0, 1.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """The surface ``values == level`` of a (D, H, W) grid as (vertices (V, 3) float32, triangles (T, 3) int64).

    Args:
        values: (D, H, W) samples (numpy array or tensor) at voxel centres; "inside" is ``> level``.
        level: the iso value, same units as ``values``.
        spacing: voxel size in mm along axes (0, 1, 2).

    Vertices are in the volume frame of :class:`warpdrr.Volume` (x, y, z mm, origin at the grid's
    centre: column j is at x = (j - (W-1)/2) * spacing[2], and so on). Triangles wind
    counter-clockwise seen from outside (their right-hand normals point from inside to outside).
    Vertices on a grid edge are shared by every triangle that uses it, so a closed level set gives a
    closed mesh; one cut by the grid's border stays open there. Empty arrays when nothing crosses.
    """
    f = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)
    if f.ndim != 3:
        raise ValueError(f"values must be a (D, H, W) grid, got shape {f.shape}")
    if not np.isfinite(level):
        raise ValueError(f"level must be a finite number, got {level!r}")
    spacing = np.asarray(spacing, dtype=np.float64)
    if spacing.shape != (3,) or not np.all(np.isfinite(spacing) & (spacing > 0)):
        raise ValueError(f"spacing must be three positive numbers of mm, got {spacing.tolist()}")
    f = f.astype(np.float64)
    if not np.isfinite(f).all():
        raise ValueError("values contain NaN or infinity")
    empty = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64)
    D, H, W = f.shape
    if min(D, H, W) < 2:
        return empty
    inside = f > level
    # Cubes whose eight corners do not all agree: only they can hold surface.
    corner_in = np.stack([inside[dz : D - 1 + dz, dy : H - 1 + dy, dx : W - 1 + dx] for dz, dy, dx in _CORNERS], -1)
    n_in = corner_in.sum(-1)
    cubes = np.argwhere((n_in > 0) & (n_in < 8))  # (N, 3) cube origins (z, y, x)
    if cubes.shape[0] == 0:
        return empty

    # Grid points of every tetrahedron: (N, 6, 4, 3) indices, flattened to (M, 4) point ids.
    points = cubes[:, None, None, :] + _CORNERS[_TETS][None]
    ids = np.ravel_multi_index(points.reshape(-1, 3).T, (D, H, W)).reshape(-1, 4)
    vals = f.reshape(-1)[ids]
    ins = vals > level
    count = ins.sum(-1)
    keep = (count > 0) & (count < 4)
    ids, vals, ins, count = ids[keep], vals[keep], ins[keep], count[keep]

    # One triangle where one vertex is alone on its side (1 or 3 inside), a quad (two triangles)
    # where the tetrahedron splits 2 : 2. Each is given as tetrahedron edges (slot pairs).
    order = np.argsort(~ins, axis=1, kind="stable")  # inside slots first
    tri_edges, tri_tet = [], []
    for k in (1, 3):
        sel = np.nonzero(count == k)[0]
        if sel.size:
            lone = order[sel, 0] if k == 1 else order[sel, 3]  # the vertex alone on its side
            others = np.stack([order[sel, j] for j in range(4) if j != (0 if k == 1 else 3)], 1)
            tri_edges.append(np.stack([_edge_slot(lone, others[:, j]) for j in range(3)], 1))
            tri_tet.append(sel)
    sel = np.nonzero(count == 2)[0]
    if sel.size:
        a, b, c, d = (order[sel, j] for j in range(4))  # a, b inside; c, d outside
        # The quad's corners in cyclic order around it: a-c, a-d, b-d, b-c.
        quad = np.stack([_edge_slot(a, c), _edge_slot(a, d), _edge_slot(b, d), _edge_slot(b, c)], 1)
        tri_edges += [quad[:, [0, 1, 2]], quad[:, [0, 2, 3]]]
        tri_tet += [sel, sel]
    tri_edges = np.concatenate(tri_edges)
    tri_tet = np.concatenate(tri_tet)

    # Every triangle corner is a crossing on one grid edge: key it by the edge's two point ids so
    # that all triangles meeting there share one vertex.
    slot_a, slot_b = _TET_EDGES[tri_edges, 0], _TET_EDGES[tri_edges, 1]
    pa, pb = ids[tri_tet[:, None], slot_a], ids[tri_tet[:, None], slot_b]
    lo, hi = np.minimum(pa, pb), np.maximum(pa, pb)
    keys, triangles = np.unique((lo * (D * H * W) + hi).reshape(-1), return_inverse=True)
    triangles = triangles.reshape(-1, 3)
    lo_id, hi_id = keys // (D * H * W), keys % (D * H * W)
    flat = f.reshape(-1)
    f_lo, f_hi = flat[lo_id], flat[hi_id]
    t = (level - f_lo) / (f_hi - f_lo)  # the edge crosses the level, so f_lo != f_hi
    p_lo = np.stack(np.unravel_index(lo_id, (D, H, W)), -1).astype(np.float64)
    p_hi = np.stack(np.unravel_index(hi_id, (D, H, W)), -1).astype(np.float64)
    zyx = p_lo + t[:, None] * (p_hi - p_lo)
    centre = (np.array([D, H, W]) - 1) / 2
    xyz = ((zyx - centre) * spacing)[:, ::-1]  # (z, y, x) index -> (x, y, z) mm

    # Orient each triangle so that its normal points away from its tetrahedron's inside vertices.
    tet_xyz = ((np.stack(np.unravel_index(ids[tri_tet], (D, H, W)), -1) - centre) * spacing)[..., ::-1]
    tet_in = ins[tri_tet]
    n_tin = tet_in.sum(-1, keepdims=True)
    towards_inside = (tet_xyz * tet_in[..., None]).sum(1) / n_tin - (tet_xyz * ~tet_in[..., None]).sum(1) / (4 - n_tin)
    v0, v1, v2 = xyz[triangles[:, 0]], xyz[triangles[:, 1]], xyz[triangles[:, 2]]
    normal = np.cross(v1 - v0, v2 - v0)
    flip = (normal * towards_inside).sum(-1) > 0
    triangles[flip] = triangles[flip][:, [0, 2, 1]]
    # Degenerate triangles (a level value exactly at a grid point puts two corners on one point).
    area2 = np.linalg.norm(normal, axis=-1)
    triangles = triangles[area2 > 1e-12 * max(1.0, float(np.abs(xyz).max()) ** 2)]
    return xyz.astype(np.float32), triangles.astype(np.int64)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V, 3) unit normals: the area-weighted mean of the adjacent triangles' normals."""
    v = vertices.astype(np.float64)
    n = np.cross(v[triangles[:, 1]] - v[triangles[:, 0]], v[triangles[:, 2]] - v[triangles[:, 0]])
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, triangles[:, k], n)
    length = np.linalg.norm(out, axis=-1, keepdims=True)
    return (out / np.where(length > 0, length, 1.0)).astype(np.float32)


def bone_mesh(volume: Volume, threshold: float | None = None, max_size: int = 96):
    """The bone surface of ``volume`` as (vertices (V, 3) float32 mm, triangles (T, 3) int64).

    The grid is first area-averaged to at most ``max_size`` voxels per axis (a display mesh; this
    bounds it to a few hundred thousand triangles), then :func:`isosurface` is taken at
    ``threshold`` (1/mm; default :func:`warpdrr.metrics.bone_threshold`, the level that defines
    bone for mTRE). Vertices are in the volume frame (x, y, z mm).
    """
    from .metrics import bone_threshold

    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
    if not isinstance(max_size, int) or max_size < 2:
        raise ValueError(f"max_size must be an integer of at least 2 voxels, got {max_size!r}")
    level = bone_threshold(volume) if threshold is None else float(threshold)
    values = volume.values.detach().to("cpu", torch.float32)
    shape = tuple(min(n, max_size) for n in volume.shape)
    spacing = volume.spacing
    if shape != tuple(volume.shape):
        values = F.interpolate(values[None, None], size=shape, mode="area")[0, 0]
        spacing = tuple(e / n for e, n in zip(volume.extent, shape))
    return isosurface(values, level, spacing)
