"""Masks of detector pixels for registration against radiographs.

A CT holds a slab of the patient: its field of view cuts the body at the superior and inferior ends
(and sometimes at a side). A radiograph of the patient shows the anatomy beyond those cut faces; a
DRR of the CT shows air there, and bright, straight edges where the rays leave the CT through tissue.
Those pixels compare two different things, so a similarity should not read them.

:class:`CutFaces` describes the cut faces of one volume as an *extrusion*: for each cut face, the
tissue of its outermost slices continued outwards along the face's normal for ``extend_mm``. The
extrusion is a binary :class:`warpdrr.Volume` on the volume's grid, padded outwards (1 inside, in the moving volume's frame), so the
path length of each ray through it is one forward DRR of it; :meth:`CutFaces.mask` marks a pixel
usable when that path is shorter than ``min_path_mm``. That covers both the rays that enter or leave
the CT through a cut face and the rays that miss the CT but cross where the anatomy continues.

On an oblique view nearly every ray can cross a cut face (on the extended pose range, 6 % of poses
leave under 5 % of a 32 x 32 detector, some none). A mask that empty leaves a similarity nothing to
read, so its gradient is zero and the registration stalls where it started. The mask therefore keeps
at least ``min_fraction`` of the pixels: where too few rays are clear of the continued anatomy, those
with the shortest paths through it, the least affected.

:func:`border_mask` drops a band of pixels along the detector's edges (a collimated border, or the
zero padding a Sobel filter sees there).

Masks are (B, H, W) bool tensors, True where a pixel is used, on the pose's device. They depend on
the pose but are not differentiated: a similarity treats them as constant weights.
"""

from __future__ import annotations

import math

import torch

from ..geometry import Geometry, Volume
from ..render import render

__all__ = ["FACES", "DEFAULT_MIN_FRACTION", "LOW_CLEAR_FRACTION", "CutFaces", "cut_faces", "border_mask"]

# Face name -> (storage axis, end): axis 0 runs anterior -> posterior, axis 1 superior -> inferior,
# axis 2 from the patient's right to the left (see warpdrr.Volume); end 0 is the low index side.
FACES = {
    "anterior": (0, 0),
    "posterior": (0, 1),
    "superior": (1, 0),
    "inferior": (1, 1),
    "right": (2, 0),
    "left": (2, 1),
}

# Attenuation (1/mm) above which a voxel counts as tissue: a quarter of water's 0.0192 /mm at ~70 keV,
# about -750 HU, so fat (-100 HU) and lung (-500 HU) count and air does not.
DEFAULT_TISSUE = 0.0048

# The least fraction of the detector a cut-face mask keeps: below the 0.14 of the most oblique truth
# pose among 24 extended-range cases, so it changes nothing where the clear rays suffice.
DEFAULT_MIN_FRACTION = 0.1

# Below this clear fraction a view is mostly covered by anatomy the CT does not hold. Of 14 such
# views among 96 extended-range radiographs of the real CT (CPU), the default recovered 5 from near
# starts, REFINE_LEVELS 4 and register_best_of 6; of the other views 70-87 % (docs/estimator.md).
LOW_CLEAR_FRACTION = 0.2


class CutFaces:
    """The cut faces of a volume and the extrusion of their tissue (see the module docstring).

    Build it with :func:`cut_faces`. Attributes: ``faces`` (names of the faces that hold tissue),
    ``extrusion`` (a :class:`warpdrr.Volume` of 1 inside the extruded tissue, same frame as the
    volume it was made from; None when no face holds tissue), ``min_path_mm``, ``min_fraction``.
    """

    def __init__(self, faces: tuple, extrusion: Volume | None, min_path_mm: float, min_fraction: float = 0.0):
        self.faces = tuple(faces)
        self.extrusion = extrusion
        self.min_path_mm = float(min_path_mm)
        self.min_fraction = float(min_fraction)

    def to(self, device) -> "CutFaces":
        extrusion = None if self.extrusion is None else self.extrusion.to(device)
        return CutFaces(self.faces, extrusion, self.min_path_mm, self.min_fraction)

    def path_length(self, pose: torch.Tensor, geometry: Geometry) -> torch.Tensor:
        """(B, H, W) mm each pixel's ray travels through the extruded tissue (no gradient)."""
        if self.extrusion is None:
            return torch.zeros((pose.shape[0], geometry.height, geometry.width), device=pose.device)
        step = min(geometry.step, min(self.extrusion.spacing) / 2)
        march = geometry if step == geometry.step else _with_step(geometry, step)
        with torch.no_grad():
            return render(self.extrusion, pose.detach(), march)

    def clear_fraction(self, pose: torch.Tensor, geometry: Geometry) -> torch.Tensor:
        """(B,) float, the fraction of the detector's pixels whose rays at ``pose`` see no anatomy
        beyond the cut faces (path through the extrusion under ``min_path_mm``; no ``min_fraction``
        floor). Where it is small, little of the radiograph shows what the CT holds, and a
        registration there is often wrong (:data:`LOW_CLEAR_FRACTION`)."""
        return self._clear(self.path_length(pose, geometry)).float().mean((-2, -1))

    def mask(self, pose: torch.Tensor, geometry: Geometry) -> torch.Tensor:
        """(B, H, W) bool, True where the ray of a pixel sees no anatomy beyond the cut faces; in a
        case where that leaves fewer than ``min_fraction`` of the pixels, True on the
        ``ceil(min_fraction * H * W)`` pixels with the shortest paths through the extrusion (and on
        any that tie with the longest of them)."""
        path = self.path_length(pose, geometry)
        clear = self._clear(path)
        keep = math.ceil(self.min_fraction * path.shape[-2] * path.shape[-1])
        if keep == 0:
            return clear
        shortest = path.flatten(1).kthvalue(keep, dim=1).values[:, None, None]
        return clear | (path <= shortest)

    def _clear(self, path: torch.Tensor) -> torch.Tensor:
        """True where a ray's path through the extrusion (mm) is too short to count as anatomy."""
        return path < self.min_path_mm

    def __repr__(self) -> str:
        return (f"CutFaces(faces={self.faces}, extrusion={self.extrusion!r}, min_path_mm={self.min_path_mm}, "
                f"min_fraction={self.min_fraction})")


def _with_step(geometry: Geometry, step: float) -> Geometry:
    from dataclasses import replace

    return replace(geometry, step=float(step))


def cut_faces(
    volume: Volume,
    faces=("superior", "inferior"),
    *,
    threshold: float = DEFAULT_TISSUE,
    depth: int = 2,
    inset_mm: float = 15.0,
    min_ratio: float = 0.6,
    extend_mm: float | None = None,
    min_path_mm: float | None = None,
    min_fraction: float | None = None,
) -> CutFaces:
    """Find where ``volume``'s tissue is cut by its field of view and build its extrusion.

    Args:
        volume: the moving CT (attenuation per mm; whole CT or bone-only).
        faces: names from :data:`FACES` to consider; default the superior and inferior ends, where a
            pelvis CT always cuts the body (the spine above, the thighs below). A requested face is
            taken at the outermost slice that holds tissue (the volume may be padded with air).
        threshold: attenuation (1/mm) above which a voxel is tissue (default about -750 HU).
        depth: the face map is the union of tissue over this many outermost slices, so a face whose
            last slice is faint after resampling still counts.
        inset_mm, min_ratio: a face is cut when the tissue's cross-section ``depth - 1`` slices in
            from the face is at least ``min_ratio`` times its cross-section ``inset_mm`` further in:
            a field of view cuts the body straight across, while a natural boundary (the skin, the
            top of a bone) narrows to nothing towards it. The flat L5 endplate of a bone-only volume
            counts as cut, rightly: a radiograph shows L4 above it. On the real CT here the cut
            superior / inferior faces give 0.95-1.0 (whole CT) and 0.66 (bone only: femurs and
            ischia), natural boundaries 0.05-0.6. ``min_ratio=0`` takes every requested face
            that holds tissue.
        extend_mm: how far the tissue is continued beyond each face, mm; default 1.5 times the
            volume's largest side (every ray of a C-arm view in the pose ranges that crosses the
            continued anatomy crosses it within that distance).
        min_path_mm: a pixel is masked when its ray runs at least this far through the extrusion;
            default the volume's largest voxel side (a ray that grazes the extrusion's trilinear
            edge is not masked).
        min_fraction: the least fraction of the detector :meth:`CutFaces.mask` keeps, in [0, 1]
            (the module docstring says why); default :data:`DEFAULT_MIN_FRACTION`; 0 keeps only the
            clear rays, however few.

    Returns:
        :class:`CutFaces` (on the volume's device).
    """
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
    if isinstance(faces, str):
        faces = (faces,)
    unknown = [f for f in faces if f not in FACES]
    if unknown:
        raise ValueError(f"unknown faces {unknown}: choose from {sorted(FACES)}")
    if not (isinstance(threshold, (int, float)) and math.isfinite(threshold) and threshold >= 0):
        raise ValueError(f"threshold must be a non-negative attenuation in 1/mm, got {threshold!r}")
    if not isinstance(depth, int) or isinstance(depth, bool) or depth < 1:
        raise ValueError(f"depth must be a positive integer, got {depth!r}")
    for name, value in (("inset_mm", inset_mm), ("min_ratio", min_ratio)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a non-negative number, got {value!r}")
    if extend_mm is not None and not (isinstance(extend_mm, (int, float)) and math.isfinite(extend_mm) and extend_mm > 0):
        raise ValueError(f"extend_mm must be a positive number of mm or None, got {extend_mm!r}")
    if min_fraction is None:
        min_fraction = DEFAULT_MIN_FRACTION
    if not (isinstance(min_fraction, (int, float)) and not isinstance(min_fraction, bool)
            and math.isfinite(min_fraction) and 0 <= min_fraction <= 1):
        raise ValueError(f"min_fraction must be a fraction of the detector in [0, 1], got {min_fraction!r}")
    if min_path_mm is not None and not (
        isinstance(min_path_mm, (int, float)) and math.isfinite(min_path_mm) and min_path_mm > 0
    ):
        raise ValueError(f"min_path_mm must be a positive number of mm or None, got {min_path_mm!r}")

    with torch.no_grad():
        tissue = volume.values.detach() > threshold
        if not bool(tissue.any()):
            raise ValueError(f"cut_faces: no voxel of the volume is above the tissue threshold {threshold} /mm")
        shape = tissue.shape
        spacing = volume.spacing
        extend = 1.5 * max(volume.extent) if extend_mm is None else float(extend_mm)
        # Pad voxels along every axis that has a requested face (both ends, so the centre stays put).
        pad = [0, 0, 0]
        for name in faces:
            axis, _ = FACES[name]
            pad[axis] = int(math.ceil(extend / spacing[axis]))
        grid = torch.zeros([n + 2 * p for n, p in zip(shape, pad)], dtype=torch.bool, device=tissue.device)
        found = []
        for name in faces:
            axis, end = FACES[name]
            occupied = tissue.transpose(0, axis).flatten(1).any(1).nonzero().flatten()
            outer = int(occupied[0]) if end == 0 else int(occupied[-1])
            lo, hi = (outer, min(outer + depth, shape[axis])) if end == 0 else (max(outer - depth + 1, 0), outer + 1)
            face_map = tissue.narrow(axis, lo, hi - lo).any(axis, keepdim=True)
            inward = 1 if end == 0 else -1
            probe = outer + inward * (depth - 1)
            inner = probe + inward * int(round(inset_mm / spacing[axis]))
            inner = min(max(inner, 0), shape[axis] - 1)
            probe_area = int(tissue.select(axis, probe).sum()) if 0 <= probe < shape[axis] else 0
            inner_area = int(tissue.select(axis, inner).sum())
            if probe_area == 0 or probe_area < min_ratio * inner_area:
                continue
            found.append(name)
            # From the face's outer slice (padded index) to the grid's end on that side.
            start = outer + pad[axis]
            index = [slice(p, p + n) for p, n in zip(pad, shape)]
            index[axis] = slice(0, start + 1) if end == 0 else slice(start, grid.shape[axis])
            region = grid[tuple(index)]
            region |= face_map.expand_as(region)
        default_path = max(spacing)
        if not found:
            return CutFaces((), None, min_path_mm if min_path_mm is not None else default_path, min_fraction)
        extrusion = Volume(grid.to(torch.float32).contiguous(), spacing)
    return CutFaces(tuple(found), extrusion, min_path_mm if min_path_mm is not None else default_path, min_fraction)


def border_mask(geometry: Geometry, pixels: int = 1, batch: int = 1, device=None) -> torch.Tensor:
    """(batch, H, W) bool, False on a band of ``pixels`` along each detector edge, True inside."""
    if not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")
    if not isinstance(pixels, int) or isinstance(pixels, bool) or pixels < 0:
        raise ValueError(f"pixels must be a non-negative integer, got {pixels!r}")
    if 2 * pixels >= min(geometry.height, geometry.width):
        raise ValueError(f"a border of {pixels} pixels leaves nothing of a {geometry.height} x {geometry.width} detector")
    mask = torch.zeros((batch, geometry.height, geometry.width), dtype=torch.bool, device=device)
    mask[:, pixels : geometry.height - pixels, pixels : geometry.width - pixels] = True
    return mask
