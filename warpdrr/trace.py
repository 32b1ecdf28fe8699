"""Registration traces for the rerun viewer (rerun-sdk 0.41): ``warpdrr.register(..., trace="run.rrd")``.

Everything goes to a dedicated ``rr.RecordingStream`` (never rerun's global or thread-local
recording), so tracing is thread-safe and leaves the user's own recording alone. Open a trace with
``rerun run.rrd``.

Entities (``c`` is the case index), on the sequence timeline ``"iteration"`` (each case's own count,
summed over stages):

* ``case/c/target`` (static), ``case/c/moving``: uint8 images, each min-max normalised for display.
* ``case/c/difference``: moving minus target (both normalised), colour-mapped (blue < 0 < red) over
  the fixed range [-1, 1], so colours compare across iterations.
* ``case/c/loss``: the stage's loss; ``case/c/pose/{rx,ry,rz,tx,ty,tz}``: the pose (deg, mm).
* ``case/c/error/{rotation_deg,translation_mm,mtre_mm}`` when a ground truth is given: geodesic
  rotation error, translation distance and mTRE over the bone points.
* ``world/volume`` (Boxes3D, the voxel grid's box), ``world/bone`` (Points3D, bone voxels): static,
  in the volume frame (mm). ``world/case_c/carm``: Transform3D (camera -> volume frame, the source at
  the camera's origin) and a Pinhole with the detector's intrinsics (camera_xyz RDF = +x columns,
  +y rows, +z beam, the convention of :mod:`warpdrr.geometry`); ``world/case_c/truth`` likewise
  at the true pose when given.
* ``case/c/stage``: a text entry each time the case enters a stage.

The default blueprint has one tab per traced case: the three images, the loss / pose / error plots
and the 3-D view.
"""

from __future__ import annotations

import uuid
import warnings
from pathlib import Path

import numpy as np
import torch

from .geometry import Geometry, Volume, euler_to_matrix

__all__ = ["RegistrationTracer", "recording_blueprint", "read_entities"]

_POSE_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")


def _normalise_u8(image: np.ndarray) -> np.ndarray:
    lo, hi = float(image.min()), float(image.max())
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    return ((image - lo) * scale).astype(np.uint8)


def _normalise01(image: torch.Tensor) -> torch.Tensor:
    """Per-case min-max normalisation of (b, H, W) images to [0, 1] (constant images -> 0)."""
    flat = image.reshape(image.shape[0], -1)
    lo, hi = flat.min(-1).values, flat.max(-1).values
    span = torch.where(hi > lo, hi - lo, torch.ones_like(hi))
    return (image - lo[:, None, None]) / span[:, None, None]


_COLORMAP = None


def _colormap(diff: np.ndarray) -> np.ndarray:
    """(H, W) values in [-1, 1] -> (H, W, 3) uint8 with matplotlib's diverging 'RdBu_r'."""
    global _COLORMAP
    if _COLORMAP is None:
        from matplotlib import colormaps

        _COLORMAP = (colormaps["RdBu_r"](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)
    index = np.clip(np.rint((diff + 1) * 127.5), 0, 255).astype(np.intp)
    return _COLORMAP[index]


def recording_blueprint(cases: list[int], with_truth: bool = False):
    """The default layout: a tab per case with images, time series and the 3-D C-arm view."""
    import rerun.blueprint as rrb

    tabs = []
    for c in cases:
        plots = [
            rrb.TimeSeriesView(origin=f"case/{c}/loss", name="loss"),
            rrb.TimeSeriesView(origin=f"case/{c}/pose", name="pose (deg, mm)"),
        ]
        if with_truth:
            plots.append(rrb.TimeSeriesView(origin=f"case/{c}/error", name="error (deg, mm)"))
        images = rrb.Vertical(
            rrb.Spatial2DView(origin=f"case/{c}/target", name="target"),
            rrb.Spatial2DView(origin=f"case/{c}/moving", name="moving"),
            rrb.Spatial2DView(origin=f"case/{c}/difference", name="moving - target"),
        )
        world = rrb.Spatial3DView(
            origin="world",
            name="C-arm",
            contents=["world/volume", "world/bone", f"world/case_{c}/**"],
        )
        tabs.append(rrb.Horizontal(images, rrb.Vertical(*plots), world, name=f"case {c}", column_shares=[1, 1, 2]))
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=False)


class RegistrationTracer:
    """Streams one registration to rerun. Use :meth:`open`; every method swallows and warns on errors
    (after the first failure the tracer goes quiet), so a broken trace never stops a registration."""

    def __init__(self, rec, path, volume, geometry, target, truth, cases, every, stage_names, method):
        self.rec = rec
        self.path = path
        self.geometry = geometry
        self.cases = sorted(set(cases))
        self._case_set = set(self.cases)
        self.every = every
        self.truth = truth
        self.stage_names = stage_names
        self.failed = False
        self._target01 = _normalise01(target.detach().float()).cpu() if self.cases else None
        self._points = None
        if truth is not None:
            from .metrics import bone_points

            self._points = bone_points(volume, max_points=2048).to(truth.device)
        self._guard(self._log_static, volume, target, method)

    @classmethod
    def open(cls, trace, *, volume: Volume, geometry: Geometry, target, truth, cases, every, stage_names, method):
        """A tracer writing to ``trace`` (a path -> .rrd file, or an open ``rr.RecordingStream``), or
        None with a warning when the recording cannot be set up."""
        try:
            import rerun as rr

            if isinstance(trace, rr.RecordingStream):
                rec, path = trace, None
                rec.send_blueprint(recording_blueprint(cases, truth is not None), make_active=False, make_default=True)
            elif isinstance(trace, (str, Path)):
                path = Path(trace)
                if path.suffix != ".rrd":
                    raise ValueError(f"trace file must end in .rrd, got {str(path)!r}")
                if not path.parent.exists():
                    raise FileNotFoundError(f"trace folder {str(path.parent)!r} does not exist")
                rec = rr.RecordingStream("warpdrr", recording_id=str(uuid.uuid4()))
                rec.save(str(path), default_blueprint=recording_blueprint(cases, truth is not None))
            else:
                raise TypeError(f"trace must be a .rrd path or a rerun.RecordingStream, got {type(trace).__name__}")
            return cls(rec, path, volume, geometry, target, truth, cases, every, stage_names, method)
        except Exception as exc:  # noqa: BLE001 - a trace must never break a registration
            warnings.warn(f"registration trace disabled: {exc}", RuntimeWarning, stacklevel=3)
            return None

    def _guard(self, fn, *args):
        if self.failed:
            return
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001
            self.failed = True
            warnings.warn(f"registration trace stopped after an error: {exc}", RuntimeWarning, stacklevel=4)

    # --- static content -------------------------------------------------------------------------
    def _log_static(self, volume: Volume, target: torch.Tensor, method: str) -> None:
        import rerun as rr
        from .metrics import bone_points

        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RDF, static=True)
        half = [e / 2 for e in volume.extent[::-1]]  # extent is in axis order (z, y, x)
        rec.log("world/volume", rr.Boxes3D(half_sizes=[half], colors=[[200, 200, 200]]), static=True)
        try:
            pts = bone_points(volume, max_points=20000).numpy()
            rec.log("world/bone", rr.Points3D(pts, radii=0.8, colors=[[230, 220, 190]]), static=True)
        except ValueError:
            pass  # an empty volume has no bone to show; the box is still there
        for c in self.cases:
            rec.log(f"case/{c}/target", rr.Image(_normalise_u8(target[c].detach().float().cpu().numpy())), static=True)
            for name in _POSE_NAMES:
                rec.log(f"case/{c}/pose/{name}", rr.SeriesLines(names=name), static=True)
            if self.truth is not None:
                self._log_camera(f"world/case_{c}/truth", self.truth[c : c + 1], static=True, color=[60, 200, 60])

    def _log_camera(self, entity: str, pose: torch.Tensor, static: bool = False, color=None) -> None:
        """Transform3D (camera -> volume frame) + Pinhole for a (1, 6) pose."""
        import rerun as rr

        g = self.geometry
        R = euler_to_matrix(pose[:, :3].double())[0].cpu().numpy()
        t = pose[0, 3:].double().cpu().numpy()
        source_cam = np.array([0.0, 0.0, -g.sid])
        # p_vol = R^T (p_cam - t); the pinhole's origin is the source.
        self.rec.log(entity, rr.Transform3D(translation=R.T @ (source_cam - t), mat3x3=R.T), static=static)
        pinhole = rr.Pinhole(
            focal_length=g.sdd / g.pixel_size, width=g.width, height=g.height,
            camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=g.sdd, color=color,
        )
        self.rec.log(entity, pinhole, static=static)

    # --- per iteration --------------------------------------------------------------------------
    def stage(self, index: int, name: str, offsets: list[int]) -> None:
        self._guard(self._stage, index, name, offsets)

    def _stage(self, index, name, offsets):
        import rerun as rr

        for c in self.cases:
            self.rec.set_time("iteration", sequence=offsets[c])
            self.rec.log(f"case/{c}/stage", rr.TextLog(f"stage {index}: {name}"))

    def log_iteration(self, cases: list[int], iterations: list[int], pose, loss, moving) -> None:
        if self.failed or not self._case_set.intersection(cases):
            return
        self._guard(self._log_iteration, cases, iterations, pose, loss, moving)

    def _log_iteration(self, cases, iterations, pose, loss, moving):
        import rerun as rr

        rows = [r for r, c in enumerate(cases) if c in self._case_set]
        rows_t = torch.tensor(rows, device=pose.device)
        pose_rows = pose[rows_t].double().cpu()
        errors = None
        if self.truth is not None:
            from .metrics import pose_errors

            ids = torch.tensor([cases[r] for r in rows], device=self.truth.device)
            errors = pose_errors(pose[rows_t].to(self.truth.device), self.truth[ids], self._points)
        images = None
        if any(iterations[r] % self.every == 0 for r in rows) and moving.ndim == 3:
            images = _normalise01(moving[rows_t].float()).cpu()
        rec = self.rec
        for j, r in enumerate(rows):
            c, it = cases[r], iterations[r]
            rec.set_time("iteration", sequence=it)
            rec.log(f"case/{c}/loss", rr.Scalars(float(loss[r])))
            for name, value in zip(_POSE_NAMES, pose_rows[j].tolist()):
                rec.log(f"case/{c}/pose/{name}", rr.Scalars(value))
            if errors is not None:
                rec.log(f"case/{c}/error/rotation_deg", rr.Scalars(float(errors["geodesic_deg"][j])))
                rec.log(f"case/{c}/error/translation_mm", rr.Scalars(float(errors["geodesic_mm"][j])))
                rec.log(f"case/{c}/error/mtre_mm", rr.Scalars(float(errors["mtre"][j])))
            if images is not None and it % self.every == 0:
                m = images[j]
                rec.log(f"case/{c}/moving", rr.Image((m.numpy() * 255).astype(np.uint8)))
                diff = (m - self._target01[c]).numpy()
                rec.log(f"case/{c}/difference", rr.Image(_colormap(diff)))
                self._log_camera(f"world/case_{c}/carm", pose[rows_t[j : j + 1]])

    def final(self, pose, loss, offsets) -> None:
        self._guard(self._final, pose, loss, offsets)

    def _final(self, pose, loss, offsets):
        import rerun as rr

        for c in self.cases:
            self.rec.set_time("iteration", sequence=offsets[c])
            self._log_camera(f"world/case_{c}/carm", pose[c : c + 1])
            self.rec.log(f"case/{c}/stage", rr.TextLog(f"final loss {float(loss[c]):.6f}"))

    def close(self) -> str | None:
        """Flush; for a file trace, close it and return its path (None after a failure)."""
        if self.path is None:
            self._guard(self.rec.flush)
            return None
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception as exc:  # noqa: BLE001
            warnings.warn(f"registration trace could not be finalised: {exc}", RuntimeWarning, stacklevel=2)
            return None
        if self.failed or not self.path.exists():
            return None
        return str(self.path)


def read_entities(path) -> dict[str, int]:
    """Entity path -> number of logged rows in an .rrd recording (for tests and quick inspection)."""
    from rerun.chunk import RrdReader

    counts: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts
