"""warpdrr.mesh: iso-surfaces are closed, consistently oriented and in the volume frame (mm)."""

import math

import numpy as np
import pytest
import torch

from warpdrr import Volume
from warpdrr.mesh import bone_mesh, isosurface, vertex_normals


def _grid(n, spacing):
    axes = [(np.arange(n) - (n - 1) / 2) * s for s in spacing]
    z, y, x = np.meshgrid(*axes, indexing="ij")
    return x, y, z


def _edges(triangles):
    return np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])


def _signed_volume(vertices, triangles):
    v = vertices.astype(np.float64)
    return np.einsum("ij,ij->i", v[triangles[:, 0]], np.cross(v[triangles[:, 1]], v[triangles[:, 2]])).sum() / 6


def test_sphere_is_closed_outward_and_in_millimetres():
    spacing = (1.0, 1.5, 0.8)  # (z, y, x) mm: anisotropic on purpose
    x, y, z = _grid(40, spacing)
    radius = 12.0
    vertices, triangles = isosurface(radius - np.sqrt(x**2 + y**2 + z**2), 0.0, spacing)
    assert vertices.dtype == np.float32 and triangles.dtype == np.int64 and len(triangles) > 1000
    # Closed and consistently oriented: every directed edge once, so every undirected edge twice.
    directed, counts = np.unique(_edges(triangles), axis=0, return_counts=True)
    assert counts.max() == 1
    assert np.unique(np.sort(directed, 1), axis=0, return_counts=True)[1].min() == 2
    # Vertices on the sphere (linear interpolation of a distance field is exact up to its curvature).
    r = np.linalg.norm(vertices, axis=1)
    assert np.abs(r - radius).max() < 0.1
    # Outward normals give a positive enclosed volume, within 1 % of the ball's.
    assert _signed_volume(vertices, triangles) == pytest.approx(4 / 3 * math.pi * radius**3, rel=0.01)
    normals = vertex_normals(vertices, triangles)
    assert np.einsum("ij,ij->i", normals, vertices / r[:, None]).min() > 0.9


def test_an_off_centre_box_lands_where_its_voxels_are():
    values = np.zeros((10, 12, 14), np.float32)
    values[2:5, 3:9, 8:12] = 1.0  # z 2..4, y 3..8, x 8..11 voxels
    vertices, triangles = isosurface(values, 0.5, (2.0, 1.0, 3.0))
    lo, hi = vertices.min(0), vertices.max(0)
    # The 0.5 crossing lies half-way between the last inside and first outside voxel centres.
    np.testing.assert_allclose(lo, [(7.5 - 6.5) * 3.0, (2.5 - 5.5) * 1.0, (1.5 - 4.5) * 2.0], atol=1e-5)
    np.testing.assert_allclose(hi, [(11.5 - 6.5) * 3.0, (8.5 - 5.5) * 1.0, (4.5 - 4.5) * 2.0], atol=1e-5)
    box = 12.0 * 6.0 * 6.0  # x, y, z extents (mm) of the crossings: the corners are bevelled inside it
    assert 0.7 * box < _signed_volume(vertices, triangles) < box


def test_no_crossing_gives_an_empty_mesh_and_bad_input_is_refused():
    v, t = isosurface(np.zeros((4, 4, 4)), 0.5)
    assert v.shape == (0, 3) and t.shape == (0, 3)
    with pytest.raises(ValueError, match="must be a \\(D, H, W\\) grid"):
        isosurface(np.zeros((4, 4)), 0.5)
    with pytest.raises(ValueError, match="NaN"):
        isosurface(np.full((3, 3, 3), np.nan), 0.5)
    with pytest.raises(ValueError, match="spacing"):
        isosurface(np.zeros((3, 3, 3)), 0.5, (1.0, -1.0, 1.0))


def test_bone_mesh_bounds_the_grid_and_keeps_the_frame():
    x, y, z = _grid(64, (2.0, 2.0, 2.0))
    values = torch.from_numpy(((x**2 + y**2 + z**2) < 30.0**2).astype(np.float32) * 0.05)
    volume = Volume(values, (2.0, 2.0, 2.0))
    full_v, full_t = bone_mesh(volume, max_size=64)
    small_v, small_t = bone_mesh(volume, max_size=24)
    assert 0 < len(small_t) < len(full_t) / 4
    for vertices in (full_v, small_v):  # the same ball, whatever the display resolution
        assert np.linalg.norm(vertices, axis=1).mean() == pytest.approx(30.0, rel=0.03)
    with pytest.raises(TypeError, match="warpdrr.Volume"):
        bone_mesh(values)
