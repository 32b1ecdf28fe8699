"""The ``warpdrr`` command: ``render``, ``register`` and ``demo``.

    warpdrr render --phantom 20 --pose 10 0 -5 0 0 20 --out drr.png
    warpdrr register --ct ct.nii.gz --labels seg.nii.gz --keep sacrum hip_left hip_right \\
        --xray image.dcm --initializer cohort --detector 128 --json result.json
    warpdrr register --phantom 20 --xray drr.png --init 0 0 0 0 0 0 --trace run.rrd
    warpdrr demo                      # register a random Gao-range target from the zero start
    warpdrr demo --patient --ct ct.nii.gz --train-budget 300   # train on the CT, register an X-ray-like image

Poses are six numbers: rx ry rz in degrees, tx ty tz in mm (see :mod:`warpdrr.geometry`); the JSON
that ``register --json`` writes also holds the 4x4 matrices of the result in the CT file's world
frame (:mod:`warpdrr.interchange`).

Exit status: 0 done; 1 a failure while working (tracebacks only with ``--debug``); 2 a bad
argument, printed as one line naming the option and its value, before any work starts (files are
read and outputs checked first); 3 ``register`` finished but no case is credible (the check of
the result that is not the stopping rule: see ``register --help``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from .cli_support import (
    DETECTOR_RANGE,
    SHAPE_RANGE,
    Parser,
    UsageError,
    check_device,
    finite_float,
    int_in,
    positive_float,
)
from .geometry import GEOMETRY_PRESETS

__all__ = ["main", "build_parser", "register_starts", "format_table", "EXIT_BAD_ARGUMENT", "EXIT_NOT_CREDIBLE"]

POSE_HELP = "six numbers: rx ry rz (deg) tx ty tz (mm)"
EXIT_FAILED, EXIT_BAD_ARGUMENT, EXIT_NOT_CREDIBLE = 1, 2, 3

# Limits of option values beyond warpdrr.cli_support's: beyond them a value is a mistake.
MAX_ITERS_RANGE = (1, 100_000)
# A pose outside these is no C-arm view: angles beyond a full turn, in-plane shifts beyond any
# detector, depth behind the source or beyond the detector (checked against the geometry).
MAX_ANGLE_DEG = 180.0
MAX_SHIFT_MM = 1000.0


@contextmanager
def _option(name: str, value=None):
    """Turn a library error while reading an option's input into a UsageError naming the option."""
    try:
        yield
    except UsageError:
        raise
    except (ValueError, TypeError, FileNotFoundError, OSError) as exc:
        shown = f" {value}" if value is not None else ""
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise UsageError(f"{name}{shown}: {text}") from exc


# ------------------------------------------------------------------ defaults


def _default_device() -> str:
    return "cuda" if torch.cuda.is_available() else "cpu"


# ------------------------------------------------------------------ parser


def _add_common(p: argparse.ArgumentParser, detector_help: str) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--ct", metavar="CT", help="CT: a NIfTI file (.nii, .nii.gz) or a folder holding one DICOM series")
    src.add_argument("--phantom", type=int_in(0, 24), metavar="N",
                     help="built-in pelvis phantom subject instead of a CT (0-19 train, 20-24 test)")
    p.add_argument("--labels", metavar="L", help="label map of the CT (same grid, e.g. TotalSegmentator's): mask the CT to it")
    p.add_argument("--keep", nargs="+", metavar="ID",
                   help="labels of --labels to keep: integer ids or TotalSegmentator names (e.g. 25 26 27 or "
                        "sacrum hip_left hip_right; commas also separate); default every positive label")
    p.add_argument("--shape", type=int_in(*SHAPE_RANGE), default=128, metavar="N",
                   help=f"volume voxels per side, {SHAPE_RANGE[0]}-{SHAPE_RANGE[1]} (default 128)")
    p.add_argument("--max-memory", type=positive_float, default=4.0, metavar="GB",
                   help="refuse to load a CT needing more than this many GiB (default 4)")
    p.add_argument("--geometry", choices=sorted(GEOMETRY_PRESETS), default=None,
                   help="C-arm preset: paper (sdd 1020, sid 800, 2.176 mm pixels at 128) or prost-code (the "
                        "authors' code: sid 620, 2.92 mm); default paper; a DICOM X-ray's header takes precedence")
    p.add_argument("--detector", type=int_in(*DETECTOR_RANGE), default=None, metavar="N", help=detector_help)
    p.add_argument("--step", type=positive_float, default=1.0, metavar="MM", help="ray sampling step in mm (default 1)")
    p.add_argument("--device", default=_default_device(),
                   help=f"cpu, cuda or cuda:N (default {_default_device()})")
    p.add_argument("--overwrite", action="store_true", help="allow replacing existing output files")
    p.add_argument("--debug", action="store_true", help="print full tracebacks of failures")


def _add_registration(p: argparse.ArgumentParser) -> None:
    from .register import DEFAULT_METHOD, METHODS
    from .similarity import SIMILARITIES

    p.add_argument("--method", choices=sorted(METHODS), default=DEFAULT_METHOD,
                   help=f"registration method (default {DEFAULT_METHOD}; the paper's estimator is intensity with "
                        "--similarity grad_ncc)")
    p.add_argument("--similarity", choices=sorted(SIMILARITIES), default=None,
                   help="similarity of every stage (default: the method's own: multiscale_ncc for xray, grad_ncc for "
                        "intensity)")
    p.add_argument("--optimizer", choices=("sgd", "adam"), default=None,
                   help="optimiser of every stage (default: the method's own: adam for xray, sgd for intensity, as the "
                        "authors')")
    p.add_argument("--lr-rot", type=positive_float, default=None, metavar="RAD",
                   help="rotation learning rate (radians); default the measured one")
    p.add_argument("--lr-trans", type=positive_float, default=None, metavar="MM",
                   help="translation learning rate (mm); default the measured one")
    p.add_argument("--max-iters", type=int_in(*MAX_ITERS_RANGE), default=None, metavar="N",
                   help="iteration cap per stage (default: the method's: 60, 60, 100 for the xray levels, 300 for "
                        "intensity)")
    p.add_argument("--tol", type=positive_float, default=None,
                   help="stop a stage when the std of its last 10 losses is below this (default 1e-4, the authors')")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = Parser(prog="warpdrr", description="Differentiable DRRs and 2D/3D pelvis registration.",
                     epilog="Exit status: 0 done, 1 failed while working, 2 bad argument, 3 no credible registration.")
    parser.add_argument("--version", action="version", version=f"warpdrr {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)

    p = sub.add_parser("render", help="render a DRR of a CT or phantom at a pose",
                       description="Render a DRR (line integrals, bone bright) of a CT or phantom at a pose.")
    _add_common(p, "detector pixels per side, same field of view as --geometry's 128")
    p.add_argument("--pose", type=finite_float, nargs=6, required=True, metavar="X", help=POSE_HELP)
    p.add_argument("--out", required=True, metavar="FILE",
                   help="output image: .png (8-bit, min-max scaled) or .npy (float32 line integrals)")

    p = sub.add_parser(
        "register", help="find the pose of a CT or phantom in an X-ray",
        description="Register a CT (or phantom) to an X-ray: prints the pose and writes it, with the 4x4 "
                    "camera-from-CT-world matrix, to --json. The result is checked by more than the stopping "
                    "rule: it is credible when it stayed finite, the CT still projects onto the detector at a "
                    "depth between source and detector, and the similarity is better than at the start. Exit "
                    "status 3 when no case is credible. It also reports the share of the detector whose rays "
                    "see no anatomy beyond the CT's cut faces, and warns where that is small.")
    _add_common(p, "resample the X-ray to N x N pixels over the same field of view (default: its own size)")
    xray = p.add_argument_group("X-ray (geometry from a DICOM header, else from --geometry and these)")
    xray.add_argument("--xray", "--target", dest="xray", required=True, metavar="FILE",
                      help="the X-ray: DICOM DX/CR/XA/RF (.dcm), .png/.tif/.jpg or .npy (line integrals); "
                           "--target is the same option")
    xray.add_argument("--sdd", type=positive_float, metavar="MM", help="source-detector distance, mm (replaces the header's)")
    xray.add_argument("--sid", type=positive_float, metavar="MM", help="source-isocentre distance, mm (replaces the header's)")
    xray.add_argument("--pixel-size", type=positive_float, metavar="MM",
                      help="detector column pitch of the file's pixels, mm (replaces the header's)")
    xray.add_argument("--pixel-size-y", type=positive_float, metavar="MM", help="row pitch, mm (default: --pixel-size)")
    xray.add_argument("--x0", type=finite_float, metavar="MM", help="detector centre's offset from the principal point along x, mm")
    xray.add_argument("--y0", type=finite_float, metavar="MM", help="detector centre's offset from the principal point along y, mm")
    xray.add_argument("--frame", type=int_in(0, 10**6), metavar="N", help="frame of a multi-frame X-ray")
    xray.add_argument("--intensity", choices=("auto", "log", "linear", "line_integral"), default="auto",
                      help="what the pixels are: auto (from the header / file type), log (display values), linear "
                           "(transmitted intensity: -log(I/I0) is taken), line_integral (as warpdrr render --out .npy)")
    xray.add_argument("--i0", type=positive_float, metavar="I", help="unattenuated intensity of a linear X-ray (default: estimated)")
    xray.add_argument("--invert", action="store_true", help="flip the polarity of a display image (if bone is dark)")
    xray.add_argument("--crop", default="header", metavar="HOW",
                      help="collimator border to cut: header (DICOM shutter/collimator tags; default), auto (header, "
                           "else flat edges), none, or T,B,L,R pixels")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--init", type=finite_float, nargs=6, default=None, metavar="X",
                       help="start pose, " + POSE_HELP + " (default 0 0 0 0 0 0)")
    start.add_argument("--initializer", metavar="cohort|CKPT",
                       help="start from a learned initializer: 'cohort' (the shipped one, trained on the phantom "
                            "cohort) or a checkpoint file (init_net.Initializer.load)")
    p.add_argument("--truth", type=finite_float, nargs=6, default=None, metavar="X", help="true pose, to report errors")
    p.add_argument("--json", default=None, metavar="OUT", help="write the result as JSON (.json)")
    p.add_argument("--trace", default=None, metavar="RRD", help="write a rerun recording (.rrd)")
    _add_registration(p)

    p = sub.add_parser("demo", help="register a random Gao-range DRR of a test phantom from the zero start and the learned start")
    p.add_argument("--subject", type=int_in(20, 24), default=20, metavar="N", help="test phantom subject, 20-24 (default 20)")
    p.add_argument("--seed", type=int_in(0, 2**31 - 1), default=None, help="seed of the random target pose (default: random)")
    p.add_argument("--shape", type=int_in(*SHAPE_RANGE), default=128, metavar="N", help="phantom voxels per side (default 128)")
    p.add_argument("--detector", type=int_in(*DETECTOR_RANGE), default=128, metavar="N", help="detector pixels per side (default 128)")
    p.add_argument("--step", type=positive_float, default=1.0, metavar="MM", help="ray sampling step in mm (default 1)")
    p.add_argument("--geometry", choices=sorted(GEOMETRY_PRESETS), default="paper", help="C-arm preset (default paper)")
    p.add_argument("--device", default=_default_device(), help=f"cpu, cuda or cuda:N (default {_default_device()})")
    p.add_argument("--trace", default="demo.rrd", metavar="RRD", help="rerun recording to write (default demo.rrd); 'none' to skip")
    p.add_argument("--overwrite", action="store_true", help="allow replacing an existing trace (and --patient-out checkpoint)")
    p.add_argument("--debug", action="store_true", help="print full tracebacks of failures")
    pt = p.add_argument_group("patient-specific path (--patient)")
    pt.add_argument("--patient", action="store_true",
                    help="train a patient-specific initializer on the CT first (init_net.fit), then register an "
                         "X-ray-like image of it (warpdrr.simulate_xray) from the zero, cohort and patient starts")
    pt.add_argument("--ct", default=None, metavar="CT",
                    help="--patient: the patient's CT (NIfTI or DICOM folder), loaded whole; default the test "
                         "phantom --subject with soft tissue")
    pt.add_argument("--train-budget", type=positive_float, default=60.0, metavar="S",
                    help="--patient: seconds of training (default 60; ~300 on a GPU is the real thing)")
    pt.add_argument("--realism", choices=DEMO_REALISM, default="full",
                    help="--patient: realism level of the X-ray-like target (warpdrr.simulate.REALISM_LEVELS; default full)")
    pt.add_argument("--patient-out", default=None, metavar="DIR",
                    help="--patient: keep the trained checkpoint in this folder (default: not kept)")
    _add_registration(p)
    return parser


# Realism levels the demo's --patient target can take (warpdrr.simulate.REALISM_LEVELS, mildest first).
DEMO_REALISM = ("clean", "noisy", "full")


# ------------------------------------------------------------------ checks and inputs


def _check_pose_range(values, name: str, geometry) -> torch.Tensor:
    pose = torch.tensor([values], dtype=torch.float32)
    angles, shifts = pose[0, :3], pose[0, 3:]
    if bool((angles.abs() > MAX_ANGLE_DEG).any()):
        raise UsageError(f"{name} {' '.join(f'{v:g}' for v in values)}: angles must lie in "
                         f"[-{MAX_ANGLE_DEG:g}, {MAX_ANGLE_DEG:g}] degrees")
    if bool((shifts[:2].abs() > MAX_SHIFT_MM).any()):
        raise UsageError(f"{name} {' '.join(f'{v:g}' for v in values)}: tx, ty must lie within "
                         f"+-{MAX_SHIFT_MM:g} mm")
    if not -geometry.sid < float(shifts[2]) < geometry.sdd - geometry.sid:
        raise UsageError(
            f"{name} {' '.join(f'{v:g}' for v in values)}: tz must lie between the source ({-geometry.sid:g} mm) "
            f"and the detector ({geometry.sdd - geometry.sid:g} mm)"
        )
    return pose


def _preset(args, step: float):
    return GEOMETRY_PRESETS[args.geometry or "paper"](step=step)


def _keep(tokens):
    if tokens is None:
        return None
    items = [t for token in tokens for t in token.split(",") if t.strip()]
    return [int(t) if t.strip().lstrip("+").isdigit() else t.strip() for t in items]


def _check_output(path, suffixes, option, overwrite):
    from .outputs import check_output

    try:
        return check_output(path, suffixes=suffixes, overwrite=overwrite, what=option)
    except ValueError as exc:  # its message names the option (what=option) and the path
        raise UsageError(str(exc)) from exc


def _check_sources(args) -> None:
    """--ct / --phantom / --labels / --keep make sense together (before any file is read)."""
    from .io import label_ids

    if args.ct is None and (args.labels is not None or args.keep is not None):
        raise UsageError("--labels / --keep mask a CT: they need --ct, not --phantom")
    if args.keep is not None:
        if args.labels is None:
            raise UsageError("--keep selects labels of --labels: give --labels too")
        with _option("--keep", " ".join(args.keep)):
            label_ids(_keep(args.keep))


def _load_volume(args, return_affine: bool = False):
    """The CT (or phantom) on args.device, and its world_from_volume (identity for a phantom)."""
    if args.ct is None:
        from .phantom import pelvis_phantom

        volume, world = pelvis_phantom(args.phantom, shape=args.shape), np.eye(4)
    else:
        from .io import LabelMapError, load_ct

        keep = _keep(args.keep)
        with _option("--ct", args.ct):
            try:
                volume, world = load_ct(args.ct, labels=args.labels, keep=keep, shape=args.shape, return_affine=True,
                                        max_bytes=args.max_memory * 2**30)
            except LabelMapError as exc:  # load_ct reads the label map too: name the option at fault
                value = " ".join(args.keep) if exc.option == "keep" else args.labels
                raise UsageError(f"--{exc.option} {value}: {str(exc).splitlines()[0]}") from exc
    if not bool((volume.values != 0).any()):
        name = "--phantom" if args.ct is None else ("--labels/--keep" if args.labels is not None else "--ct")
        value = args.phantom if args.ct is None else (args.labels if args.labels is not None else args.ct)
        raise UsageError(f"{name} {value}: the volume has nothing in it (every voxel is air): nothing to render "
                         "or register")
    volume = volume.to(args.device)
    return (volume, world) if return_affine else volume


def _check_step(args, volume, geometry) -> None:
    """--step against the volume (before any work): every ray gets samples, none too many."""
    from .geometry import check_step

    with _option("--step", f"{args.step:g}"):
        check_step(geometry, volume.shape, volume.spacing)


def _check_structure(args, image: torch.Tensor) -> None:
    """--xray must show something: finite pixels that do not all have one value."""
    if not bool(torch.isfinite(image).all()):
        raise UsageError(f"--xray {args.xray}: {int((~torch.isfinite(image)).sum())} pixels are not finite")
    low, high = float(image.min()), float(image.max())
    if low == high:
        raise UsageError(f"--xray {args.xray}: every pixel is {low:g} (after reading it as line integrals): "
                         "no structure to register against")


def _save_image(image: np.ndarray, path: Path, overwrite: bool) -> None:
    from .outputs import atomic_write

    if path.suffix == ".npy":
        def write(tmp):
            with open(tmp, "wb") as fh:
                np.save(fh, image.astype(np.float32))
    else:
        from PIL import Image

        lo, hi = float(image.min()), float(image.max())
        scaled = (image - lo) / (hi - lo) if hi > lo else np.zeros_like(image)

        def write(tmp):
            Image.fromarray(np.rint(scaled * 255).astype(np.uint8), mode="L").save(tmp, format="PNG")
    atomic_write(path, write, overwrite=overwrite)


# ------------------------------------------------------------------ render


def cmd_render(args) -> int:
    from .render import render

    out = _check_output(args.out, (".png", ".npy"), "--out", args.overwrite)
    geometry = _preset(args, args.step)
    if args.detector is not None:
        geometry = geometry.with_detector(args.detector)
    pose = _check_pose_range(args.pose, "--pose", geometry)
    _check_sources(args)
    volume = _load_volume(args)
    _check_step(args, volume, geometry)
    from .register.credibility import content_corners, on_detector

    if not bool(on_detector(content_corners(volume), pose.to(args.device), geometry)[0]):
        raise UsageError(f"--pose {' '.join(f'{v:g}' for v in args.pose)}: nothing of the volume projects onto the "
                         "detector at this pose (the image would be blank)")
    with torch.no_grad():
        image = render(volume, pose.to(args.device), geometry)[0].cpu().numpy()
    _save_image(image, out, args.overwrite)
    print(f"wrote {out} ({geometry.height} x {geometry.width}, pose {args.pose})")
    return 0


# ------------------------------------------------------------------ register


def format_table(rows: list[tuple[str, dict]]) -> str:
    """A plain-text table of registration outcomes, one row per named start."""
    head = f"{'start':<14}{'iters':>7}{'conv':>6}{'loss':>10}{'rot RMSE':>10}{'trans RMSE':>12}{'geod deg':>10}{'mTRE mm':>9}"
    with_truth = any("mtre" in r for _, r in rows)
    if with_truth:
        head += f"{'start mTRE':>12}"
    lines = [head, "-" * len(head)]
    for name, r in rows:
        line = f"{name:<14}{r['iterations']:>7d}{'yes' if r['converged'] else 'no':>6}{r['final_loss']:>10.5f}"
        if "mtre" in r:
            line += f"{r['rot_rmse']:>10.2f}{r['trans_rmse']:>12.2f}{r['geodesic_deg']:>10.2f}{r['mtre']:>9.2f}"
            line += f"{r['start_mtre']:>12.2f}"
        lines.append(line)
    return "\n".join(lines)


def register_starts(volume, target, geometry, starts: list[tuple[str, torch.Tensor]], truth=None, trace=None,
                    progress=True, **kwargs):
    """Register one target from several named starts in one batched call (case i = start i).

    Args:
        target: (H, W) or (1, H, W) image; starts: [(name, (6,) or (1, 6) pose)]; truth: optional (6,)
            or (1, 6). Returns (result, rows) where rows = [(name, dict of per-start numbers)] for
            :func:`format_table`, each with the case's status, ``credible`` and ``initial_loss``
            (:class:`warpdrr.register.RegistrationResult`).
    """
    from .register import register
    from .trace import TraceOptions

    if not starts:
        raise ValueError("register_starts needs at least one (name, pose) start")
    trace = TraceOptions.of(trace, names=[name for name, _ in starts])  # tabs named by the start
    device = volume.device
    init = torch.cat([pose.reshape(1, 6).float() for _, pose in starts]).to(device)
    n = init.shape[0]
    target = target.reshape(1, *target.shape[-2:]).to(device).expand(n, -1, -1)
    truth_b = None if truth is None else truth.reshape(1, 6).float().to(device).expand(n, -1)
    result = register(volume, target, geometry, init, truth=truth_b, trace=trace, progress=progress, **kwargs)
    start_errors = None
    if truth_b is not None:
        from .metrics import bone_points, pose_errors

        start_errors = pose_errors(init, truth_b, points=bone_points(volume))
    rows = []
    for i, (name, _) in enumerate(starts):
        r = {
            "iterations": int(result.iterations[i]),
            "converged": bool(result.converged[i]),
            "status": result.status[i],
            "credible": bool(result.credible[i]),
            "initial_loss": float(result.initial_loss[i]),
            "final_loss": float(result.final_loss[i]),
            "pose": result.pose[i].tolist(),
        }
        if result.errors is not None:
            for key in ("rot_rmse", "trans_rmse", "geodesic_deg", "mtre"):
                r[key] = float(result.errors[key][i])
            r["start_mtre"] = float(start_errors["mtre"][i])
        rows.append((name, r))
    return result, rows


def _fmt_pose(pose) -> str:
    return " ".join(f"{v:+.2f}" for v in pose)


def _registration_kwargs(args) -> dict:
    """register()'s method, similarity and schedule from the options (None: the method's default)."""
    from .register import Schedule

    schedule = Schedule(optimizer=args.optimizer, lr_rot=args.lr_rot, lr_trans=args.lr_trans,
                        max_iters=args.max_iters, tol=args.tol)
    return dict(method=args.method, similarity=args.similarity, schedule=schedule)


def _read_target(args):
    """(image, geometry) of --xray, with the preset / options filling what the file does not give."""
    from .geometry import Geometry
    from .io.xray import is_dicom_file, read_xray, xray_shape

    path = Path(args.xray)
    crop = args.crop
    if crop.lower() == "none":
        crop = None
    elif crop not in ("header", "auto"):
        try:
            crop = tuple(int(v) for v in crop.split(","))
        except ValueError:
            crop = ()
        if len(crop) != 4 or min(crop) < 0:
            raise UsageError(f"--crop {args.crop}: give header, auto, none or T,B,L,R (four pixel counts >= 0)")
    if args.pixel_size_y is not None and args.pixel_size is None:
        raise UsageError("--pixel-size-y needs --pixel-size (the column pitch, mm)")
    options = dict(sdd=args.sdd, sid=args.sid, pixel_size=args.pixel_size, pixel_size_y=args.pixel_size_y,
                   x0=args.x0, y0=args.y0)
    common = dict(frame=args.frame, intensity=args.intensity, i0=args.i0, invert=True if args.invert else None,
                  crop=crop, detector=args.detector, step=args.step)
    with _option("--xray", args.xray):
        if is_dicom_file(path):
            if args.geometry is not None:
                raise UsageError(f"--geometry {args.geometry}: a DICOM X-ray's geometry comes from its header; "
                                 "use --sdd / --sid / --pixel-size to replace header values")
            return read_xray(path, **options, **common)
        preset = _preset(args, args.step)
        if args.pixel_size is not None:
            options["sdd"] = args.sdd or preset.sdd
            options["sid"] = args.sid or preset.sid
            return read_xray(path, **options, **common)
        # No pixel size: the preset's C-arm with a detector of the file's size over the preset's field.
        h, w = xray_shape(path)
        g = preset.with_detector(h, w)
        g = Geometry(sdd=args.sdd or g.sdd, sid=args.sid or g.sid, height=h, width=w, pixel_size=g.pixel_size,
                     step=args.step, pixel_size_y=g.pixel_size_y, x0=args.x0 or 0.0, y0=args.y0 or 0.0)
        return read_xray(path, geometry=g, **common)


def _load_initializer(args, geometry):
    """The initializer of --initializer, checked against the X-ray's C-arm (before any work)."""
    try:
        import init_net
    except ImportError as exc:
        raise UsageError(f"--initializer {args.initializer}: the init_net package is not installed") from exc
    with _option("--initializer", args.initializer):
        if args.initializer == "cohort":
            net = init_net.pretrained("1", "gao", device=args.device)
        else:
            net = init_net.Initializer.load(args.initializer, device=args.device)
    g = net.geometry
    # The network knows one C-arm: the X-ray must be that C-arm, whatever its pixel count.
    field = (geometry.width * geometry.pixel_size, geometry.height * geometry.pixel_size_y)
    trained = (g.width * g.pixel_size, g.height * g.pixel_size_y)
    same = (math.isclose(geometry.sdd, g.sdd, rel_tol=0.02) and math.isclose(geometry.sid, g.sid, rel_tol=0.02)
            and all(math.isclose(a, b, rel_tol=0.02) for a, b in zip(field, trained))
            and abs(geometry.x0 - g.x0) < 0.02 * trained[0] and abs(geometry.y0 - g.y0) < 0.02 * trained[1])
    if not same:
        raise UsageError(
            f"--initializer {args.initializer}: it was trained for sdd {g.sdd:g}, sid {g.sid:g} mm and a "
            f"{trained[0]:.0f} x {trained[1]:.0f} mm field; the X-ray has sdd {geometry.sdd:g}, sid {geometry.sid:g} mm "
            f"and a {field[0]:.0f} x {field[1]:.0f} mm field: start from --init instead"
        )
    return net


def _initializer_start(net, image, geometry, volume, device):
    """("initializer", (1, 6) pose): the network's prediction from the X-ray resampled to its detector."""
    from .io.xray import resample_xray

    small, _ = resample_xray(image, geometry, (net.geometry.height, net.geometry.width))
    return "initializer", net.predict(small[None].to(device), volume=volume).cpu()


def _json_result(args, geometry, world_from_volume, result, row, start_name) -> dict:
    from . import __version__
    from .interchange import camera_from_world, intrinsic_matrix, pose_to_matrix, source_from_camera

    pose = torch.tensor([row["pose"]], dtype=torch.float64)
    cfw = camera_from_world(pose, world_from_volume)[0]
    world = "the CT file's world (RAS mm)" if args.ct is not None else "the phantom's volume frame (mm)"
    out = {
        "warpdrr_version": __version__,
        "ct": args.ct, "phantom": args.phantom, "labels": args.labels, "keep": args.keep, "xray": args.xray,
        "method": result.method,
        "pose": row["pose"],
        "pose_units": "rx ry rz (degrees), tx ty tz (mm): p_camera = Rx(rx) Ry(ry) Rz(rz) p_volume + t",
        "start": start_name,
        "init_pose": result.init_pose[0].tolist(),
        "camera_from_world": cfw.tolist(),
        "world_from_volume": np.asarray(world_from_volume, dtype=float).tolist(),
        "camera_from_volume": pose_to_matrix(pose)[0].tolist(),
        "source_from_world": (source_from_camera(geometry) @ cfw).tolist(),
        "intrinsics": intrinsic_matrix(geometry).tolist(),
        "frames": {
            "world": world,
            "camera": "origin at the isocentre, +z along the beam from the source at (0, 0, -sid), +x along the "
                      "detector's columns, +y along its rows (mm)",
            "source": "the camera frame moved to the source (pinhole convention); intrinsics map it to pixels "
                      "(column, row), pixel centres at integers",
        },
        "geometry": geometry.to_dict(),
        "iterations": row["iterations"],
        "status": row["status"],
        "converged": row["converged"],
        "initial_similarity": row["initial_loss"],
        "final_similarity": row["final_loss"],
        "similarity_note": "a loss: lower is better",
        "credible": row["credible"],
        "check": "credible (warpdrr.register.credibility): the values stayed finite, the CT still projects onto "
                 "the detector with its centre between source and detector, and the final similarity is better "
                 "than at the start; not the stopping rule (see converged). It does not show that the pose is "
                 "right: a wrong pose that fits as well passes (docs/estimator.md, 'What credible can tell')",
        "wall_time_s": result.wall_time,
    }
    if "mtre" in row:
        out["errors"] = {k: row[k] for k in ("rot_rmse", "trans_rmse", "geodesic_deg", "mtre", "start_mtre")}
    return out


def _trace_options(path, overwrite: bool):
    """--trace's TraceOptions, checked before any work: a bad place, an existing file (unless
    --overwrite) or a file another registration is writing is a UsageError naming --trace."""
    from .trace import TraceOptions

    _check_output(path, (".rrd",), "--trace", overwrite)
    try:
        return TraceOptions(path, overwrite=overwrite)
    except ValueError as exc:
        raise UsageError(f"--trace {path}: {exc}") from None


def _clear_fraction(volume, pose: torch.Tensor, geometry) -> float:
    """The fraction of the detector whose rays at ``pose`` (1, 6) see no anatomy beyond the CT's
    superior and inferior cut faces (:meth:`warpdrr.register.masks.CutFaces.clear_fraction`)."""
    from .register.masks import cut_faces

    try:
        cuts = cut_faces(volume)
    except ValueError:  # no voxel reaches the tissue threshold: no tissue to be cut
        return 1.0
    return float(cuts.clear_fraction(pose.to(volume.device), geometry)[0])


def cmd_register(args) -> int:
    from .outputs import atomic_write_text
    from .register.masks import LOW_CLEAR_FRACTION

    json_path = None if args.json is None else _check_output(args.json, (".json",), "--json", args.overwrite)
    trace = None if args.trace is None else _trace_options(args.trace, args.overwrite)
    _check_sources(args)
    image, geometry = _read_target(args)
    if min(image.shape) < DETECTOR_RANGE[0]:
        side = DETECTOR_RANGE[0]
        raise UsageError(f"--xray {args.xray}: a {image.shape[0]} x {image.shape[1]} image; registration needs at least "
                         f"{side} x {side} pixels")
    init = None if args.init is None else _check_pose_range(args.init, "--init", geometry)
    truth = None if args.truth is None else _check_pose_range(args.truth, "--truth", geometry)
    net = None if args.initializer is None else _load_initializer(args, geometry)
    _check_structure(args, image)
    volume, world_from_volume = _load_volume(args, return_affine=True)
    _check_step(args, volume, geometry)
    if net is not None:
        start = _initializer_start(net, image, geometry, volume, args.device)
    else:
        start = ("init", init if init is not None else torch.zeros(1, 6))

    result, rows = register_starts(volume, image, geometry, [start], truth=truth,
                                   trace=trace, **_registration_kwargs(args))
    r = rows[0][1]
    print(f"start ({start[0]}): {_fmt_pose(result.init_pose[0].tolist())}")
    print(f"final pose (rx ry rz deg, tx ty tz mm): {_fmt_pose(r['pose'])}")
    print(f"iterations: {r['iterations']} ({r['status']}), similarity {r['initial_loss']:.6f} -> {r['final_loss']:.6f}, "
          f"time: {result.wall_time:.1f} s")
    print(f"check: {'credible' if r['credible'] else 'NOT credible'}"
          + (" (not diverged; this does not show that the pose is right)" if r["credible"] else ""))
    clear = _clear_fraction(volume, result.pose[:1], geometry)
    print(f"view: {clear:.0%} of the detector clear of anatomy beyond the CT's cut faces"
          + (f" (under {LOW_CLEAR_FRACTION:.0%}: such views are often registered wrongly, docs/estimator.md)"
             if clear < LOW_CLEAR_FRACTION else ""))
    if truth is not None:
        print(format_table(rows))
    if result.trace_path:
        print(f"trace: {result.trace_path} (open with: rerun {result.trace_path})")
    if json_path is not None:
        out = _json_result(args, geometry, world_from_volume, result, r, start[0])
        out["clear_fraction"] = clear
        out["clear_note"] = (f"fraction of detector pixels whose rays at the final pose see no anatomy beyond the "
                             f"CT's cut faces; under {LOW_CLEAR_FRACTION} the view shows mostly anatomy the CT "
                             "does not hold, and registrations of such views are often wrong")
        text = json.dumps(out, indent=2)
        atomic_write_text(json_path, text + "\n", overwrite=args.overwrite)
        print(f"wrote {json_path}")
    if not any(row["credible"] for _, row in rows):
        print("warpdrr register: no credible registration (see 'check' above)", file=sys.stderr)
        return EXIT_NOT_CREDIBLE
    return 0


# ------------------------------------------------------------------ demo


def demo_starts(volume, target: torch.Tensor, geometry) -> tuple[list[tuple[str, torch.Tensor]], list[str]]:
    """The starts the demo compares, and notes on starts it had to leave out.

    "zero" is the paper's "(Original)" start; "Proposed,1" is the shipped initializer's prediction
    (init_net variant "1", Gao range) from the target alone, used when its checkpoint is shipped and
    was trained for this geometry. The CLI is the application layer, so it may import init_net.
    """
    starts = [("zero", torch.zeros(1, 6))]
    notes = []
    try:
        import init_net

        net = init_net.pretrained("1", "gao", device=target.device)
    except FileNotFoundError as exc:
        notes.append(f"Proposed,1 start skipped: {str(exc).splitlines()[0]}")
        return starts, notes
    if net.geometry != geometry:
        notes.append(
            f"Proposed,1 start skipped: the shipped initializer was trained for {net.geometry}, "
            f"the demo renders with {geometry}"
        )
        return starts, notes
    starts.append(("Proposed,1", net.predict(target, volume=volume).cpu()))
    return starts, notes


def _register_and_print(args, volume, target, geometry, starts, truth, trace) -> int:
    """The demos' end: register from every start, print each start's pose, the table and the time."""
    result, rows = register_starts(volume, target, geometry, starts, truth=truth, trace=trace, **_registration_kwargs(args))
    for name, r in rows:
        print(f"{name} start -> pose {_fmt_pose(r['pose'])} ({'credible' if r['credible'] else 'NOT credible'})")
    print(format_table(rows))
    print(f"registration time: {result.wall_time:.1f} s on {args.device}")
    if result.trace_path:
        print(f"wrote {result.trace_path}; open it with: rerun {result.trace_path}")
    return 0


def cmd_demo(args) -> int:
    from .geometry import sample_poses
    from .phantom import pelvis_phantom
    from .render import render

    trace = None if args.trace.lower() == "none" else _trace_options(args.trace, args.overwrite)
    if args.patient:
        return _demo_patient(args, trace)
    for option in ("ct", "patient_out"):
        if getattr(args, option) is not None:
            raise UsageError(f"--{option.replace('_', '-')} applies to the --patient demo only")
    seed = args.seed if args.seed is not None else int(torch.randint(0, 2**31 - 1, (1,)).item())
    truth = sample_poses(1, "gao", generator=torch.Generator().manual_seed(seed))
    volume = pelvis_phantom(args.subject, shape=args.shape).to(args.device)
    geometry = _preset(args, args.step).with_detector(args.detector)
    with torch.no_grad():
        target = render(volume, truth.to(args.device), geometry)
    print(f"phantom {args.subject} ({args.shape}^3), detector {geometry.height}x{geometry.width}, seed {seed}")
    print(f"true pose (rx ry rz deg, tx ty tz mm): {_fmt_pose(truth[0].tolist())}")
    starts, notes = demo_starts(volume, target, geometry)
    for note in notes:
        print(note)
    return _register_and_print(args, volume, target, geometry, starts, truth, trace)


# Training sizes of the demo's patient-specific initializer: small batches on a CPU, where a step of
# 128 simulated X-rays would take minutes; the init_net defaults on a GPU.
_DEMO_TRAINING = {"cpu": dict(batch_size=16, val_samples=32, val_every=5), "cuda": dict()}


def _demo_patient(args, trace) -> int:
    """``warpdrr demo --patient``: the patient-specific path, end to end on one CT.

    1. the CT (``--ct``, loaded whole: soft tissue, table and the scan's cut faces, as a radiograph
       shows them) or the test phantom with a soft-tissue body;
    2. :func:`init_net.fit` trains an initializer (variant "1", Gao range, from the shipped cohort
       weights) on X-ray-like images of it for ``--train-budget`` seconds;
    3. a target at a random Gao-range pose through :func:`warpdrr.simulate_xray` at ``--realism``;
    4. registration from the zero start, the cohort initializer's and the patient initializer's.
    """
    import init_net

    from .geometry import sample_poses
    from .phantom import pelvis_phantom
    from .simulate import REALISM_LEVELS, simulate_xray

    if args.patient_out is not None:
        from .training import output_folder

        try:
            output_folder(args.patient_out, "demo", [], what="--patient-out")
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    seed = args.seed if args.seed is not None else int(torch.randint(0, 2**31 - 1, (1,)).item())
    geometry = _preset(args, args.step).with_detector(args.detector)
    if args.ct is not None:
        from .io import load_ct

        if not Path(args.ct).exists():
            raise UsageError(f"--ct {args.ct!r}: no such file or folder")
        try:
            volume = load_ct(args.ct, shape=args.shape)
        except (ValueError, TypeError, OSError) as exc:
            raise UsageError(f"--ct {args.ct!r}: {str(exc).splitlines()[0]}") from None
        record = init_net.ct_record(volume, args.ct, load_options={"shape": args.shape})
        what = f"CT {Path(args.ct).name}"
    else:
        volume = pelvis_phantom(args.subject, shape=args.shape, soft_tissue=True)
        record, what = None, f"phantom {args.subject} with soft tissue"
    volume = volume.to(args.device)
    truth = sample_poses(1, "gao", generator=torch.Generator().manual_seed(seed))
    target = simulate_xray(volume, truth.to(args.device), geometry, **REALISM_LEVELS[args.realism], seed=seed)
    print(f"{what} ({args.shape}^3), detector {geometry.height}x{geometry.width}, seed {seed}; "
          f"target: realism {args.realism!r}")
    print(f"true pose (rx ry rz deg, tx ty tz mm): {_fmt_pose(truth[0].tolist())}")

    print(f"training the patient-specific initializer for {args.train_budget:g} s on {args.device} ...")
    device_type = torch.device(args.device).type
    net = init_net.fit(
        volume, ct=record, variant="1", pose_range="gao", geometry=geometry.to_dict(), time_budget=args.train_budget,
        level_samples=0, device=args.device, save=args.patient_out is not None, out_dir=args.patient_out,
        overwrite=args.overwrite, **_DEMO_TRAINING[device_type],
    )
    m = net.metadata
    print(f"trained {m['steps']} steps ({m['samples_seen']} simulated X-rays) in {m['train_seconds']} s; validation "
          f"RMSE {m['val_rot_rmse_deg']:.2f} deg / {m['val_trans_rmse_mm']:.2f} mm"
          + (f"; wrote {net.saved_path}" if net.saved_path is not None else ""))
    starts, notes = demo_starts(volume, target, geometry)
    for note in notes:
        print(note)
    starts.append(("patient", net.predict(target, volume=volume).cpu()))
    return _register_and_print(args, volume, target, geometry, starts, truth, trace)


# ------------------------------------------------------------------ main


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    command = {"render": cmd_render, "register": cmd_register, "demo": cmd_demo}[args.command]
    try:
        check_device(args.device)
        return command(args)
    except UsageError as exc:
        if args.debug:
            raise
        print(f"warpdrr {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_ARGUMENT
    except KeyboardInterrupt:
        print(f"warpdrr {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - one line per failure; --debug shows the traceback
        if args.debug:
            raise
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"warpdrr {args.command}: error: {text}", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
