"""Signed-distance primitives on torch tensors (mm; negative inside), for the procedural pelvis.

Every function takes point coordinates as broadcastable tensors (x, y, z) and returns the signed
distance (exact for spheres, capsules and planes; a close bound for ellipsoids and blends, which is
enough because distances are only used within a few mm of a surface to draw cortices).
"""

from __future__ import annotations

import torch


def sphere(x, y, z, c, r):
    return torch.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - r


def ellipsoid(x, y, z, c, radii):
    """Inigo Quilez's ellipsoid bound k0 (k0 - 1) / k1: exact on the surface, close nearby."""
    px, py, pz = (x - c[0]) / radii[0], (y - c[1]) / radii[1], (z - c[2]) / radii[2]
    k0 = torch.sqrt(px * px + py * py + pz * pz)
    k1 = torch.sqrt((px / radii[0]) ** 2 + (py / radii[1]) ** 2 + (pz / radii[2]) ** 2)
    return k0 * (k0 - 1.0) / k1.clamp_min(1e-6)


def capsule(x, y, z, a, b, ra, rb=None):
    """Segment a-b swept by a radius going linearly from ra (at a) to rb (at b)."""
    rb = ra if rb is None else rb
    bax, bay, baz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    pax, pay, paz = x - a[0], y - a[1], z - a[2]
    h = ((pax * bax + pay * bay + paz * baz) / (bax * bax + bay * bay + baz * baz)).clamp(0.0, 1.0)
    dist = torch.sqrt((pax - h * bax) ** 2 + (pay - h * bay) ** 2 + (paz - h * baz) ** 2)
    return dist - (ra + (rb - ra) * h)


def smooth_union(a, b, k):
    """Polynomial smooth minimum: a fillet of about k mm where two bones meet."""
    h = (0.5 + 0.5 * (b - a) / k).clamp(0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def union(*ds):
    out = ds[0]
    for d in ds[1:]:
        out = torch.minimum(out, d)
    return out


def intersect(*ds):
    out = ds[0]
    for d in ds[1:]:
        out = torch.maximum(out, d)
    return out


def subtract(a, b):
    return torch.maximum(a, -b)


def occupancy(d, voxel):
    """Occupancy: the fraction of a voxel of size ``voxel`` mm inside the surface at signed distance
    ``d`` mm (a linear ramp over one voxel), i.e. partial volume, so that cortices thinner than a
    voxel keep their projected mass. (The renderer's empty-space map is a different thing, its
    "occupied cells": see warpdrr.bridge.)"""
    return (0.5 - d / voxel).clamp(0.0, 1.0)
