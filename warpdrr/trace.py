"""Registration traces for the rerun viewer (rerun-sdk 0.41): ``warpdrr.register(..., trace="run.rrd")``.

``trace`` is a ``.rrd`` path, an open ``rr.RecordingStream`` (the caller's: logged into, never closed)
or a :class:`TraceOptions` (target, image interval, which cases, a tab name per case). Open a trace
with ``rerun run.rrd``.

Files. The target path is checked when the options are made, before any work: it must end in
``.rrd``, lie in an existing writable folder outside the installed package, not exist unless
``overwrite``, and not be being written by another registration. The recording is written to ``<stem>.incomplete.rrd`` beside the target, which is
locked (``flock``) while written: a second registration tracing to the same target gets a ValueError
at once instead of both writing one file. :meth:`RegistrationTracer.close` renames it into place; a
trace that was interrupted (an exception, Ctrl-C, a killed process) or stopped after a logging error
keeps the ``.incomplete.rrd`` name, and rerun still opens it. The next trace to that target warns
and replaces such a leftover.

Everything goes to a dedicated ``rr.RecordingStream`` (never rerun's global or thread-local
recording), so tracing is thread-safe and leaves the user's own recording alone. Once the recording
is set up, a failure while logging only warns and stops the trace; it never stops the registration.

Entities (``c`` is the case index), on the sequence timeline ``"iteration"`` (each case's own count,
summed over stages):

* ``case/c/target``, ``world/case_c/carm/moving``: uint8 images at the detector size of the stage
  running (a coarse-to-fine method such as ``"xray"`` renders and compares its early stages on
  coarser detectors: the stage's ``geometry`` and ``target``), on one intensity window per case and
  stage, shared by target and moving and fixed over the stage (the range of the stage's target and
  of its first moving image together; later values outside it saturate), so within a stage equal
  grey means equal line integral and brightness changes over iterations are real. The target is
  logged once per stage, with the stage's first moving image. The moving image lies under the
  C-arm's pinhole, so the 3-D view shows it on the detector plane; the 2-D view shows the same
  entity.
* ``case/c/difference``: (moving - target) / window width, colour-mapped (blue < 0 < red) over the
  fixed range [-1, 1].
* ``case/c/loss``: the stage's loss; ``case/c/pose/{rx,ry,rz,tx,ty,tz}``: the pose (deg, mm).
* ``case/c/error/{rotation_deg,translation_mm,mtre_mm}`` when a ground truth is given: geodesic
  rotation error, translation distance and mTRE over the bone points.
* ``world/volume`` (Boxes3D, the voxel grid's box), ``world/bone`` (Mesh3D, the bone surface of
  :func:`warpdrr.mesh.bone_mesh`): static, in the volume frame (mm). ``world/case_c/carm``:
  Transform3D (camera -> volume frame, the source at the camera's origin) every ``every``
  iterations and a Pinhole with the intrinsics of the stage's detector, logged with the case's first
  image on that detector (camera_xyz RDF = +x columns, +y rows, +z beam, the convention of
  :mod:`warpdrr.geometry`; image plane at sdd, the detector; the field of view is the same at every
  stage, the pixel count is the stage's); ``world/case_c/truth``: a static Pinhole of the target's
  detector at the true pose, when given. Images and the C-arm pose are logged every ``every``
  iterations and at each stage's first iteration (where the detector size may change).
* ``case/c/stage``: a text entry when the case starts (its name), enters a stage, and ends.

The default blueprint has one tab per traced case, named by :attr:`TraceOptions.names` (e.g. the
start: "zero", "Proposed,1") or "case c": the three images, the loss / pose / error plots and the
3-D view. :func:`read_entities` and :func:`read_tab_names` read a recording back.
"""

from __future__ import annotations

import dataclasses
import errno
import os
import uuid
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .geometry import Geometry, Volume, euler_to_matrix
from .outputs import FILE_MODE, check_output

try:
    import fcntl
except ImportError:  # Windows: no flock; an existing .incomplete.rrd then blocks the target (see _LockedFile)
    fcntl = None

__all__ = [
    "TraceOptions",
    "RegistrationTracer",
    "recording_blueprint",
    "incomplete_path",
    "read_entities",
    "read_tab_names",
    "DEFAULT_CASES",
]

_POSE_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")
DEFAULT_CASES = 8  # cases traced when none are named: images of more are rarely looked at
_INCOMPLETE = ".incomplete.rrd"


def incomplete_path(target) -> Path:
    """Where the trace to ``target`` is written until it is complete: ``run.rrd`` -> ``run.incomplete.rrd``."""
    target = Path(target)
    return target.with_name(target.name[: -len(".rrd")] + _INCOMPLETE)


def _is_stream(obj) -> bool:
    try:
        import rerun as rr
    except ImportError:  # rerun not installed: nothing can be a stream
        return False
    return isinstance(obj, rr.RecordingStream)


@dataclass(frozen=True)
class TraceOptions:
    """What to trace and where.

    Args:
        target: a ``.rrd`` path (checked here, see the module docstring) or an open
            ``rerun.RecordingStream`` (logged into; its owner closes it).
        every: log the images and the C-arm every this many iterations (scalars every iteration).
        cases: case indices to trace (default: the first :data:`DEFAULT_CASES`, or as many as
            ``names``).
        names: one tab name per traced case, in the order of ``cases`` (e.g. the start each case
            registers from: "zero", "Proposed,1"); default "case c".
        overwrite: replace an existing file at ``target`` (default: an existing file is an error).
    """

    target: object
    every: int = 1
    cases: Sequence[int] | None = None
    names: Sequence[str] | None = None
    overwrite: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.every, int) or isinstance(self.every, bool) or self.every < 1:
            raise ValueError(f"trace every must be a positive integer, got {self.every!r}")
        if not isinstance(self.overwrite, bool):
            raise TypeError(f"trace overwrite must be True or False, got {self.overwrite!r}")
        if self.cases is not None:
            cases = _sequence(self.cases, "cases")
            if any(not isinstance(c, (int, np.integer)) or isinstance(c, bool) or c < 0 for c in cases):
                raise ValueError(f"trace cases must be non-negative case indices, got {list(cases)}")
            if len(set(cases)) != len(cases):
                raise ValueError(f"trace cases must not repeat, got {list(cases)}")
            object.__setattr__(self, "cases", tuple(int(c) for c in cases))
        if self.names is not None:
            names = _sequence(self.names, "names")
            if any(not isinstance(n, str) or not n.strip() for n in names):
                raise ValueError(f"trace names must be non-empty strings, got {list(names)}")
            if len(set(names)) != len(names):
                raise ValueError(f"trace names must differ (one tab each), got {list(names)}")
            if self.cases is not None and len(names) != len(self.cases):
                raise ValueError(f"{len(names)} trace names for {len(self.cases)} traced cases: give one name per case")
            object.__setattr__(self, "names", tuple(names))
        if isinstance(self.target, (str, os.PathLike)):
            path = check_output(self.target, suffixes=(".rrd",), overwrite=self.overwrite, what="trace")
            _check_not_locked(path)
            object.__setattr__(self, "target", path)
        elif not _is_stream(self.target):
            raise TypeError(
                f"trace target must be a .rrd path or a rerun.RecordingStream, got {type(self.target).__name__}"
            )

    @classmethod
    def of(cls, trace, *, names: Sequence[str] | None = None, overwrite: bool = False) -> "TraceOptions | None":
        """``trace`` as TraceOptions: None stays None, a path or stream gets the defaults.

        ``names`` (one per case of the batch, e.g. the starts a command line registers from) name
        the tabs of a trace that has no names of its own (a TraceOptions with ``cases`` takes the
        names of those cases); ``overwrite`` applies to a path given as is. A TraceOptions keeps
        its other settings. The CLIs' one call: ``TraceOptions.of(args.trace, names=start_names,
        overwrite=args.overwrite)``.
        """
        if trace is None:
            return None
        if not isinstance(trace, TraceOptions):
            return cls(trace, names=names, overwrite=overwrite)
        if names is None or trace.names is not None:
            return trace
        names = list(names)
        if trace.cases is not None:
            if any(c >= len(names) for c in trace.cases):
                return trace  # cases outside the batch: register reports them
            names = [names[c] for c in trace.cases]
        return dataclasses.replace(trace, names=names)

    @property
    def path(self) -> Path | None:
        """The file target, or None for a stream."""
        return self.target if isinstance(self.target, Path) else None

    def traced_cases(self, batch: int) -> list[int]:
        """The case indices traced in a batch of ``batch`` (ValueError for indices outside it)."""
        if self.cases is not None:
            cases = list(self.cases)
        elif self.names is not None:
            cases = list(range(len(self.names)))
        else:
            cases = list(range(min(batch, DEFAULT_CASES)))
        bad = [c for c in cases if c >= batch]
        if bad:
            raise ValueError(f"trace cases {bad} are outside the batch of {batch} cases")
        return cases

    def tab_names(self, cases: list[int]) -> list[str]:
        return list(self.names) if self.names is not None else [f"case {c}" for c in cases]


def _sequence(value, what: str) -> tuple:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence | np.ndarray | torch.Tensor | range):
        raise TypeError(f"trace {what} must be a list, got {type(value).__name__}")
    return tuple(value.tolist() if isinstance(value, (np.ndarray, torch.Tensor)) else value)


def _check_not_locked(target: Path) -> None:
    """ValueError if another registration holds the lock on ``target``'s ``.incomplete.rrd`` now
    (checked when the options are made, so a command line reports it before any work; the lock
    itself is taken when the trace opens)."""
    partial = incomplete_path(target)
    if fcntl is None or not partial.is_file():
        return
    try:
        handle = open(partial, "rb")
    except OSError:
        return  # unreadable: opening the trace reports it
    try:
        fcntl.flock(handle.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            raise ValueError(_busy_message(target, partial)) from None
    finally:
        handle.close()


def _busy_message(target: Path, partial: Path) -> str:
    return (f"trace {str(target)!r} is being written by another registration ({partial.name} is locked); "
            "choose another trace file")


class _LockedFile:
    """The ``.incomplete.rrd`` file of a trace, held under an exclusive flock while it is written."""

    def __init__(self, target: Path, overwrite: bool) -> None:
        self.target = target
        self.overwrite = overwrite
        self.partial = incomplete_path(target)
        if fcntl is None:
            try:
                self.handle = open(self.partial, "xb")
            except FileExistsError:
                raise ValueError(
                    f"trace {str(target)!r}: {self.partial.name} exists (another registration is writing it, or "
                    "one was interrupted: remove it)"
                ) from None
            return
        for _ in range(3):
            handle = open(self.partial, "ab")  # never truncates before the lock is ours
            try:
                fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                handle.close()
                if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    raise ValueError(_busy_message(target, self.partial)) from None
                raise
            # The previous holder may have renamed the file into place between our open and lock.
            try:
                same = os.stat(self.partial).st_ino == os.fstat(handle.fileno()).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            handle.close()
        else:
            raise ValueError(f"trace {str(target)!r}: could not lock {self.partial.name} (it keeps being replaced)")
        self.handle = handle
        if target.exists() and not overwrite:
            self.release(remove=os.fstat(handle.fileno()).st_size == 0)
            raise ValueError(f"trace {str(target)!r} already exists (it appeared after it was checked)")
        if os.fstat(handle.fileno()).st_size:
            warnings.warn(
                f"replacing {self.partial}, an incomplete trace left by an interrupted registration",
                RuntimeWarning, stacklevel=5,
            )
        handle.truncate(0)
        os.fchmod(handle.fileno(), FILE_MODE)

    def finish(self) -> Path:
        """Move the complete file into place (never over a file that appeared, unless overwrite)."""
        if self.overwrite:
            os.replace(self.partial, self.target)
        else:
            try:
                os.link(self.partial, self.target)
            except FileExistsError:
                raise ValueError(f"trace {str(self.target)!r} appeared while it was being written") from None
            self.partial.unlink()
        self.release()
        return self.target

    def release(self, remove: bool = False) -> None:
        if remove:
            self.partial.unlink(missing_ok=True)
        if self.handle is not None:
            self.handle.close()  # closing the descriptor drops the lock
            self.handle = None


def _shared_window(*images: torch.Tensor) -> tuple[float, float]:
    lo = min(float(im.min()) for im in images)
    hi = max(float(im.max()) for im in images)
    return lo, hi


def _to_u8(image: torch.Tensor, window: tuple[float, float]) -> np.ndarray:
    """(H, W) values -> uint8 over ``window`` (values outside saturate; a flat window gives 0)."""
    lo, hi = window
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    return np.clip(np.rint((image.double().cpu().numpy() - lo) * scale), 0, 255).astype(np.uint8)


_COLORMAP = None


def _colormap(diff: np.ndarray) -> np.ndarray:
    """(H, W) values in [-1, 1] -> (H, W, 3) uint8 with matplotlib's diverging 'RdBu_r'."""
    global _COLORMAP
    if _COLORMAP is None:
        from matplotlib import colormaps

        _COLORMAP = (colormaps["RdBu_r"](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)
    index = np.clip(np.rint((diff + 1) * 127.5), 0, 255).astype(np.intp)
    return _COLORMAP[index]


def recording_blueprint(cases: list[int], with_truth: bool = False, names: list[str] | None = None):
    """The default layout: a tab per case (named ``names[i]``, default "case c") with the target,
    moving and difference images, time series and the 3-D C-arm view."""
    import rerun.blueprint as rrb

    names = [f"case {c}" for c in cases] if names is None else list(names)
    tabs = []
    for c, name in zip(cases, names):
        plots = [
            rrb.TimeSeriesView(origin=f"case/{c}/loss", name="loss"),
            rrb.TimeSeriesView(origin=f"case/{c}/pose", name="pose (deg, mm)"),
        ]
        if with_truth:
            plots.append(rrb.TimeSeriesView(origin=f"case/{c}/error", name="error (deg, mm)"))
        images = rrb.Vertical(
            rrb.Spatial2DView(origin=f"case/{c}/target", name="target"),
            rrb.Spatial2DView(origin=f"world/case_{c}/carm/moving", name="moving"),
            rrb.Spatial2DView(origin=f"case/{c}/difference", name="moving - target"),
        )
        world = rrb.Spatial3DView(
            origin="world",
            name="C-arm",
            contents=["world/volume", "world/bone", f"world/case_{c}/**"],
        )
        tabs.append(rrb.Horizontal(images, rrb.Vertical(*plots), world, name=name, column_shares=[1, 1, 2]))
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=False)


class RegistrationTracer:
    """Streams one registration to rerun. Use :meth:`open`, then :meth:`close` when the registration
    ends or :meth:`abort` when it is interrupted. Logging methods swallow and warn on errors (after the
    first failure the tracer goes quiet), so a broken trace never stops a registration."""

    def __init__(self, rec, file, volume, geometry, target, truth, cases, names, every, stage_names):
        self.rec = rec
        self.file = file
        self.geometry = geometry
        self.cases = list(cases)
        self.names = list(names)
        self._case_set = set(self.cases)
        self.every = every
        self.truth = truth
        self.stage_names = stage_names
        self.failed = False
        self._full_target = target
        self._stage_geometry = geometry  # the detector the current stage renders on
        self._target = {c: target[c].detach().float().cpu() for c in self.cases}  # the current stage's
        self._window: dict[int, tuple[float, float]] = {}  # per case, for the current stage
        self._shown_target: set[int] = set()  # cases whose target has been logged at least once
        self._pinhole_of: dict[int, Geometry] = {}  # the detector each case's C-arm pinhole shows now
        self._stage_start = {c: 0 for c in self.cases}  # the current stage's first iteration per case
        self._last = {c: 0 for c in self.cases}  # last iteration logged per case (for abort's note)
        self._points = None
        if truth is not None:
            from .metrics import bone_points

            self._points = bone_points(volume, max_points=2048).to(truth.device)
        self._guard(self._log_static, volume)

    @classmethod
    def open(cls, trace, *, volume: Volume, geometry: Geometry, target, truth=None, cases=None, every=None,
             stage_names=(), method=""):
        """A tracer for ``trace`` (a ``.rrd`` path, a ``rerun.RecordingStream`` or :class:`TraceOptions`).

        ``cases`` / ``every`` apply to a plain path or stream; a TraceOptions carries its own. Raises
        ValueError / TypeError for bad options, a bad target path, and a target another registration is writing (checked before
        anything is written). Returns None with a warning when rerun itself cannot set the recording
        up (a trace never stops a registration once the options are right).
        """
        if isinstance(trace, TraceOptions):
            options = trace
        else:
            options = TraceOptions(trace, every=1 if every is None else every,
                                   cases=None if cases is None else list(cases))
        batch = target.shape[0]
        traced = options.traced_cases(batch)
        names = options.tab_names(traced)
        if len(names) != len(traced):
            raise ValueError(f"{len(names)} trace names for {len(traced)} traced cases: give one name per case")
        blueprint_args = (traced, truth is not None, names)
        file = None
        if options.path is not None:
            file = _LockedFile(options.path, options.overwrite)
        try:
            import rerun as rr

            if file is None:
                rec = options.target
                rec.send_blueprint(recording_blueprint(*blueprint_args), make_active=False, make_default=True)
            else:
                rec = rr.RecordingStream("warpdrr", recording_id=str(uuid.uuid4()))
                rec.save(str(file.partial), default_blueprint=recording_blueprint(*blueprint_args))
            tracer = cls(rec, file, volume, geometry, target, truth, traced, names, options.every, list(stage_names))
        except Exception as exc:  # noqa: BLE001 - a trace must never break a registration
            if file is not None:
                file.release(remove=True)
            warnings.warn(f"registration trace disabled: {exc}", RuntimeWarning, stacklevel=3)
            return None
        for c, name in zip(traced, names):
            tracer._guard(tracer._text, c, 0, f"{name}: {method} registration" if method else name)
        return tracer

    def _guard(self, fn, *args):
        if self.failed:
            return
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001
            self.failed = True
            warnings.warn(f"registration trace stopped after an error: {exc}", RuntimeWarning, stacklevel=4)

    def _text(self, case: int, iteration: int, text: str) -> None:
        import rerun as rr

        self.rec.set_time("iteration", sequence=iteration)
        self.rec.log(f"case/{case}/stage", rr.TextLog(text))

    # --- static content -------------------------------------------------------------------------
    def _log_static(self, volume: Volume) -> None:
        import rerun as rr

        from .mesh import bone_mesh, vertex_normals

        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RDF, static=True)
        half = [e / 2 for e in volume.extent[::-1]]  # extent is in axis order (z, y, x)
        rec.log("world/volume", rr.Boxes3D(half_sizes=[half], colors=[[200, 200, 200]]), static=True)
        try:
            vertices, triangles = bone_mesh(volume)
        except ValueError:  # an empty volume has no bone to show; the box is still there
            vertices = np.zeros((0, 3), np.float32)
        if len(vertices):
            rec.log(
                "world/bone",
                rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles,
                          vertex_normals=vertex_normals(vertices, triangles), albedo_factor=[230, 220, 190]),
                static=True,
            )
        for c in self.cases:
            for name in _POSE_NAMES:
                rec.log(f"case/{c}/pose/{name}", rr.SeriesLines(names=name), static=True)
            if self.truth is not None:
                entity = f"world/case_{c}/truth"
                rec.log(entity, self._pinhole(self.geometry, color=[60, 200, 60]), static=True)
                rec.log(entity, self._transform(self.truth[c : c + 1]), static=True)

    def _pinhole(self, g: Geometry, color=None):
        """Detector ``g`` as a pinhole: focal lengths sdd / pitch (pixels), principal point where the
        perpendicular from the source meets the detector, image plane at sdd (the detector)."""
        import rerun as rr

        pitch_x = g.pixel_size
        pitch_y = g.pixel_size_y
        x0, y0 = g.x0, g.y0
        # Pixel j's centre is at x = x0 + (j - (W-1)/2) * pitch_x, i.e. at image coordinate j + 0.5.
        principal = [g.width / 2 - x0 / pitch_x, g.height / 2 - y0 / pitch_y]
        return rr.Pinhole(
            focal_length=[g.sdd / pitch_x, g.sdd / pitch_y], principal_point=principal, width=g.width,
            height=g.height, camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=g.sdd, color=color,
        )

    def _transform(self, pose: torch.Tensor):
        """Transform3D (camera -> volume frame) for a (1, 6) pose; the pinhole's origin is the source."""
        import rerun as rr

        R = euler_to_matrix(pose[:, :3].double())[0].cpu().numpy()
        t = pose[0, 3:].double().cpu().numpy()
        source_cam = np.array([0.0, 0.0, -self.geometry.sid])
        # p_vol = R^T (p_cam - t)
        return rr.Transform3D(translation=R.T @ (source_cam - t), mat3x3=R.T)

    def _log_target(self, c: int, window: tuple[float, float]) -> None:
        """The current stage's target of case ``c`` on ``window``, at the current time."""
        import rerun as rr

        self._window[c] = window
        self._shown_target.add(c)
        self.rec.log(f"case/{c}/target", rr.Image(_to_u8(self._target[c], window)))

    def _log_pinhole(self, c: int) -> None:
        """The C-arm's pinhole of case ``c`` sized by the current stage's detector, at the current
        time, when it is not the one shown already."""
        if self._pinhole_of.get(c) != self._stage_geometry:
            self._pinhole_of[c] = self._stage_geometry
            self.rec.log(f"world/case_{c}/carm", self._pinhole(self._stage_geometry))

    # --- per iteration --------------------------------------------------------------------------
    def stage(self, index: int, name: str, offsets: list[int], *, geometry: Geometry | None = None,
              target: torch.Tensor | None = None) -> None:
        """Stage ``index`` (``name``) starts; case c's iterations in it count from ``offsets[c]``.

        ``geometry`` and ``target`` are the stage's (:class:`warpdrr.register.methods.Stage`): the
        detector its moving images are rendered on and the (B, h, w) images it compares them with.
        None (or a target that is not one image per case on that detector, e.g. a learned method's
        features) keeps the registration's geometry and target images.
        """
        self._guard(self._stage, index, name, offsets, geometry, target)

    def _stage(self, index, name, offsets, geometry, target):
        g = self.geometry if geometry is None else geometry
        images = self._full_target
        if (isinstance(target, torch.Tensor) and target.ndim == 3 and target.shape[0] == images.shape[0]
                and tuple(target.shape[-2:]) == (g.height, g.width)):
            images = target
        self._stage_geometry = g
        self._target = {c: images[c].detach().float().cpu() for c in self.cases}
        self._window = {}  # each stage gets its own window, from its target and first moving image
        for c in self.cases:
            self._stage_start[c] = offsets[c]
            self._text(c, offsets[c], f"stage {index}: {name} ({g.height} x {g.width} detector)")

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
        shown = {r: iterations[r] % self.every == 0 or iterations[r] == self._stage_start[cases[r]] for r in rows}
        images = None
        # Multi-channel moving stacks (learned similarities) have no single image to show.
        if any(shown.values()) and moving.ndim == 3:
            images = moving[rows_t].detach().float().cpu()
        rec = self.rec
        for j, r in enumerate(rows):
            c, it = cases[r], iterations[r]
            self._last[c] = it
            rec.set_time("iteration", sequence=it)
            rec.log(f"case/{c}/loss", rr.Scalars(float(loss[r])))
            for name, value in zip(_POSE_NAMES, pose_rows[j].tolist()):
                rec.log(f"case/{c}/pose/{name}", rr.Scalars(value))
            if errors is not None:
                rec.log(f"case/{c}/error/rotation_deg", rr.Scalars(float(errors["geodesic_deg"][j])))
                rec.log(f"case/{c}/error/translation_mm", rr.Scalars(float(errors["geodesic_mm"][j])))
                rec.log(f"case/{c}/error/mtre_mm", rr.Scalars(float(errors["mtre"][j])))
            if not shown[r]:
                continue
            self._log_pinhole(c)
            rec.log(f"world/case_{c}/carm", self._transform(pose[rows_t[j : j + 1]]))
            if images is not None and images[j].shape == self._target[c].shape:
                m = images[j]
                if c not in self._window:
                    self._log_target(c, _shared_window(self._target[c], m))
                lo, hi = self._window[c]
                rec.log(f"world/case_{c}/carm/moving", rr.Image(_to_u8(m, (lo, hi))))
                diff = ((m - self._target[c]) / (hi - lo if hi > lo else 1.0)).numpy()
                rec.log(f"case/{c}/difference", rr.Image(_colormap(diff)))

    def final(self, pose, loss, offsets) -> None:
        self._guard(self._final, pose, loss, offsets)

    def _final(self, pose, loss, offsets):
        for c in self.cases:
            if c not in self._shown_target:  # no moving image was ever logged: the target on its own range
                self.rec.set_time("iteration", sequence=0)
                self._log_target(c, _shared_window(self._target[c]))
            self.rec.set_time("iteration", sequence=offsets[c])
            self._log_pinhole(c)
            self.rec.log(f"world/case_{c}/carm", self._transform(pose[c : c + 1]))
            self._text(c, offsets[c], f"final loss {float(loss[c]):.6f}")

    # --- ending -----------------------------------------------------------------------------------
    def _disconnect(self) -> bool:
        try:
            self.rec.flush()
            if self.file is not None:
                self.rec.disconnect()
            return True
        except Exception as exc:  # noqa: BLE001
            warnings.warn(f"registration trace could not be finalised: {exc}", RuntimeWarning, stacklevel=3)
            return False

    def close(self) -> str | None:
        """End the trace of a registration that ran to the end. For a file trace, flush it, rename it
        into place and return its path; a trace that stopped after an error keeps its
        ``.incomplete.rrd`` name (with a warning) and gives None. A stream is flushed, never closed."""
        if self.file is None:
            self._guard(self.rec.flush)
            return None
        if self.file.handle is None:
            return None  # already closed or aborted
        ok = self._disconnect()
        if self.failed or not ok:
            self.file.release()
            warnings.warn(f"registration trace is incomplete; kept as {self.file.partial}", RuntimeWarning, stacklevel=2)
            return None
        try:
            return str(self.file.finish())
        except (OSError, ValueError) as exc:
            self.file.release()
            warnings.warn(f"registration trace kept as {self.file.partial}: {exc}", RuntimeWarning, stacklevel=2)
            return None

    def abort(self, reason: str = "interrupted") -> str | None:
        """End the trace of a registration that did not finish: log ``reason``, flush, and (a file
        trace) release the lock, keeping the ``.incomplete.rrd`` name; returns that path."""
        for c in self.cases:
            self._guard(self._text, c, self._last[c], f"registration stopped: {reason}")
        if self.file is None:
            self._guard(self.rec.flush)
            return None
        if self.file.handle is None:
            return None
        self._disconnect()
        self.file.release()
        return str(self.file.partial)


def read_entities(path) -> dict[str, int]:
    """Entity path -> number of logged rows in an .rrd recording (for tests and quick inspection)."""
    from rerun.chunk import RrdReader

    counts: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


def read_tab_names(path) -> list[str]:
    """The names of the tabs of an .rrd recording's blueprint, in order (empty without tabs)."""
    from rerun.blueprint.components import ContainerKind
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    containers: dict[str, dict] = {}  # container entity -> its latest ContainerBlueprint fields
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            if chunk.entity_path.startswith("/container/"):
                batch = chunk.to_record_batch()
                fields = containers.setdefault(chunk.entity_path, {})
                for column in batch.schema.names:
                    if column.startswith("ContainerBlueprint:"):
                        fields[column.split(":", 1)[1]] = batch.column(column).to_pylist()[-1]
    names = []
    for fields in containers.values():
        if fields.get("container_kind") == [int(ContainerKind.Tabs.value)]:
            for child in fields.get("contents") or []:
                names += (containers.get("/" + child.lstrip("/")) or {}).get("display_name") or [None]
    return names
