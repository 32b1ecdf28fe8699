"""Label maps on a volume's grid, and their projections: one image channel per structure.

A :class:`LabelMap` holds, for each kept structure of a segmentation, the fraction of every voxel
that lies inside it (1 inside, 0 outside, in between at the boundary after resampling), on the same
grid and in the same storage frame as the :class:`warpdrr.Volume` it belongs to
(:func:`warpdrr.load_ct` with ``return_labels=True`` makes both together).

:func:`project_labels` renders each structure to its own channel: the length in mm of each ray's
path through the structure, along exactly the rays and samples of :func:`warpdrr.render` (a channel
is the DRR of a volume whose attenuation is the structure's occupancy per mm), all structures in
one :func:`warpdrr.render_channels` march per group of four. Uses: overlays of a
registered pose, and registration masks (:func:`label_mask`: the pixels whose rays cross a
structure).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .geometry import Geometry
from .render import render_channels

__all__ = ["LabelMap", "project_labels", "label_mask"]


class LabelMap:
    """Per-structure occupancy on a volume's voxel grid.

    Args:
        channels: (C, D, H, W) float32 tensor or array, the fraction of each voxel inside structure c
            (values in [0, 1]), on the grid of the volume (same shape, spacing and storage frame).
        spacing: voxel size in mm along axes (0, 1, 2), as :attr:`warpdrr.Volume.spacing`.
        ids: the label id of each channel in the source label map.
        names: a name per channel (default ``"label <id>"``).
    """

    def __init__(self, channels, spacing, ids, names=None) -> None:
        if isinstance(channels, np.ndarray):
            if channels.dtype != np.float32:
                raise TypeError(f"LabelMap channels must be float32, got numpy {channels.dtype}")
            channels = torch.from_numpy(np.ascontiguousarray(channels))
        if not isinstance(channels, torch.Tensor) or channels.dtype != torch.float32:
            raise TypeError("LabelMap channels must be a float32 tensor or array of shape (C, D, H, W)")
        if channels.ndim != 4 or channels.shape[0] == 0 or channels.numel() == 0:
            raise ValueError(f"LabelMap channels must have shape (C, D, H, W) with C >= 1, got {tuple(channels.shape)}")
        if not bool(torch.isfinite(channels).all()) or float(channels.min()) < 0 or float(channels.max()) > 1 + 1e-6:
            raise ValueError("LabelMap channels must be occupancy fractions in [0, 1]")
        spacing = tuple(float(s) for s in spacing)
        if len(spacing) != 3 or not all(math.isfinite(s) and s > 0 for s in spacing):
            raise ValueError(f"LabelMap spacing must be three positive finite mm values, got {spacing}")
        ids = tuple(int(i) for i in ids)
        if len(ids) != channels.shape[0]:
            raise ValueError(f"LabelMap has {channels.shape[0]} channels but {len(ids)} ids")
        names = tuple(f"label {i}" for i in ids) if names is None else tuple(str(n) for n in names)
        if len(names) != len(ids):
            raise ValueError(f"LabelMap has {len(ids)} channels but {len(names)} names")
        self.channels = channels
        self.spacing = spacing
        self.ids = ids
        self.names = names

    @classmethod
    def from_labels(cls, labels, spacing, ids=None, names=None) -> "LabelMap":
        """One channel per id of an integer label volume (D, H, W) already on the volume's grid
        (e.g. a phantom's labels): 1 where ``labels == id``, else 0. ``ids``: the labels to keep, in
        channel order (default: every positive label present, ascending)."""
        arr = labels.detach().cpu().numpy() if isinstance(labels, torch.Tensor) else np.asarray(labels)
        if arr.ndim != 3:
            raise ValueError(f"labels must have shape (D, H, W), got {arr.shape}")
        if not np.issubdtype(arr.dtype, np.integer):
            raise TypeError(f"labels must hold integers, got {arr.dtype}")
        if ids is None:
            ids = [int(i) for i in np.unique(arr) if i > 0]
            if not ids:
                raise ValueError("the label volume has no positive label")
        channels = np.stack([(arr == i).astype(np.float32) for i in ids])
        return cls(channels, spacing, ids, names)

    @property
    def shape(self) -> tuple[int, int, int]:
        """The volume grid's shape (D, H, W)."""
        return tuple(self.channels.shape[1:])

    @property
    def device(self) -> torch.device:
        return self.channels.device

    def to(self, device) -> "LabelMap":
        return LabelMap(self.channels.to(device), self.spacing, self.ids, self.names)

    def __len__(self) -> int:
        return self.channels.shape[0]

    def __repr__(self) -> str:
        return f"LabelMap({len(self)} structures {list(self.names)}, grid {self.shape}, spacing {self.spacing} mm)"


def project_labels(label_map: LabelMap, pose: torch.Tensor, geometry: Geometry) -> torch.Tensor:
    """Render each structure of ``label_map`` to its own channel: (B, C, H, W) float32 path lengths
    in mm through the structure, for the (B, 6) ``pose`` (rx, ry, rz deg, tx, ty, tz mm) under
    ``geometry``. Forward only (no gradients). The label map must be on the pose's device.

    Channel c equals :func:`warpdrr.render` of a :class:`warpdrr.Volume` whose values are
    ``label_map.channels[c]`` (attenuation 1/mm inside the structure), so it lines up pixel for pixel
    with the DRR of the CT at the same pose.
    """
    if not isinstance(label_map, LabelMap):
        raise TypeError(f"label_map must be a warpdrr.LabelMap, got {type(label_map).__name__}")
    if not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")
    if not isinstance(pose, torch.Tensor):
        raise TypeError(f"pose must be a (B, 6) tensor, got {type(pose).__name__}")
    if pose.device != label_map.device:
        raise ValueError(f"the label map is on {label_map.device} but the pose is on {pose.device}; use label_map.to(...)")
    return render_channels(label_map.channels, label_map.spacing, pose, geometry)


def label_mask(label_map: LabelMap, pose: torch.Tensor, geometry: Geometry, *, min_mm: float = 1.0,
               structures=None) -> torch.Tensor:
    """(B, H, W) bool: pixels whose ray runs at least ``min_mm`` mm through any of ``structures``
    (names or ids of ``label_map``; default all), e.g. a registration mask of the bone."""
    if not (isinstance(min_mm, (int, float)) and math.isfinite(min_mm) and min_mm > 0):
        raise ValueError(f"min_mm must be a positive number of mm, got {min_mm!r}")
    if structures is None:
        index = list(range(len(label_map)))
    else:
        if isinstance(structures, (str, int)):
            structures = [structures]
        index = []
        for s in structures:
            if isinstance(s, str) and s in label_map.names:
                index.append(label_map.names.index(s))
            elif isinstance(s, (int, np.integer)) and not isinstance(s, bool) and int(s) in label_map.ids:
                index.append(label_map.ids.index(int(s)))
            else:
                raise ValueError(
                    f"structure {s!r} is not in the label map (names {list(label_map.names)}, ids {list(label_map.ids)})"
                )
    paths = project_labels(label_map, pose, geometry)
    return (paths[:, index] >= min_mm).any(1)
