"""The ``warpdrr`` command: ``render``, ``register`` and ``demo``.

    warpdrr render --phantom 20 --pose 10 0 -5 0 0 20 --out drr.png
    warpdrr register --phantom 20 --target drr.png --init 0 0 0 0 0 0 --trace run.rrd
    warpdrr demo                      # register a random Gao-range target from the zero start

Poses are six numbers: rx ry rz in degrees, tx ty tz in mm (see README, "Conventions"). Bad
arguments print one line naming the problem and exit with status 2; failures while running (a
missing file, a wrong image size) exit with status 1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

__all__ = ["main", "register_starts", "format_table"]

POSE_HELP = "six numbers: rx ry rz (deg) tx ty tz (mm)"


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 1."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of usage + message
        self.exit(2, f"{self.prog}: error: {message}\n")


def _geometry(args, height: int | None = None, width: int | None = None):
    from .geometry import Geometry

    base = Geometry.paper(step=args.step) if args.geometry == "paper" else Geometry.prost_code(step=args.step)
    if height is not None:
        return base.with_detector(height, width)
    if args.detector is not None:
        return base.with_detector(args.detector)
    return base


def _volume(args):
    if args.ct is not None:
        from .io import load_ct

        path = Path(args.ct)
        if not path.exists():
            raise CLIError(f"CT not found: {path}")
        volume = load_ct(path, shape=args.shape)
    else:
        from .phantom import pelvis_phantom

        volume = pelvis_phantom(args.phantom, shape=args.shape)
    return volume.to(args.device)


def _pose(values, name: str) -> torch.Tensor:
    pose = torch.tensor([values], dtype=torch.float32)
    if not bool(torch.isfinite(pose).all()):
        raise CLIError(f"{name} must be finite numbers, got {values}")
    return pose


def _save_image(image: np.ndarray, path: Path) -> None:
    if path.suffix == ".npy":
        np.save(path, image.astype(np.float32))
    elif path.suffix == ".png":
        from PIL import Image

        lo, hi = float(image.min()), float(image.max())
        scaled = (image - lo) / (hi - lo) if hi > lo else np.zeros_like(image)
        Image.fromarray(np.rint(scaled * 255).astype(np.uint8), mode="L").save(path)
    else:
        raise CLIError(f"--out must end in .png or .npy, got {path.name!r}")


def _load_image(path: Path) -> np.ndarray:
    if not path.exists():
        raise CLIError(f"target image not found: {path}")
    if path.suffix == ".npy":
        try:
            image = np.load(path)
        except Exception as exc:  # noqa: BLE001 - numpy raises several types for corrupt files
            raise CLIError(f"cannot read {path}: {exc}") from exc
    elif path.suffix in (".png", ".jpg", ".jpeg", ".tif", ".tiff"):
        from PIL import Image

        try:
            with Image.open(path) as im:
                image = np.asarray(im.convert("F"), dtype=np.float32)
        except Exception as exc:  # noqa: BLE001
            raise CLIError(f"cannot read {path}: {exc}") from exc
    else:
        raise CLIError(f"target must be a .npy or image file (.png, .tif, .jpg), got {path.name!r}")
    if image.ndim != 2:
        raise CLIError(f"target image must be 2-D (H, W), {path} has shape {image.shape}")
    if not np.isfinite(image).all():
        raise CLIError(f"target image {path} contains NaN or infinity")
    return image.astype(np.float32)


def _add_common(p: argparse.ArgumentParser, detector_default=None) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--ct", help="CT file (NIfTI) or DICOM folder")
    src.add_argument("--phantom", type=int, help="built-in pelvis phantom subject (0-19 train, 20-24 test)")
    p.add_argument("--shape", type=int, default=128, help="volume voxels per side (default 128)")
    p.add_argument("--geometry", choices=("paper", "prost"), default="paper", help="C-arm preset (default paper)")
    p.add_argument("--detector", type=int, default=detector_default, help="detector pixels per side, same field of view")
    p.add_argument("--step", type=float, default=1.0, help="ray sampling step in mm (default 1)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")


def _add_registration(p: argparse.ArgumentParser) -> None:
    from .similarity import SIMILARITIES

    p.add_argument("--similarity", choices=sorted(SIMILARITIES), default="grad_ncc")
    p.add_argument("--optimizer", choices=("sgd", "adam"), default="sgd")
    p.add_argument("--lr-rot", type=float, default=None, help="rotation learning rate (rad); default measured")
    p.add_argument("--lr-trans", type=float, default=None, help="translation learning rate (mm); default measured")
    p.add_argument("--max-iters", type=int, default=300)
    p.add_argument("--tol", type=float, default=1e-4)


def _registration_kwargs(args) -> dict:
    from .register import Schedule

    schedule = Schedule(optimizer=args.optimizer, lr_rot=args.lr_rot, lr_trans=args.lr_trans, max_iters=args.max_iters,
                        tol=args.tol)
    return dict(similarity=args.similarity, schedule=schedule)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="warpdrr", description="Differentiable DRRs and 2D/3D pelvis registration.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("render", help="render a DRR of a CT or phantom at a pose")
    _add_common(p)
    p.add_argument("--pose", type=float, nargs=6, required=True, metavar="X", help=POSE_HELP)
    p.add_argument("--out", required=True, help="output image: .png (8-bit, min-max scaled) or .npy (line integrals)")

    p = sub.add_parser("register", help="find the pose of a CT or phantom in a target image")
    _add_common(p)
    p.add_argument("--target", required=True, help="target image (.npy or .png); its size sets the detector")
    p.add_argument("--init", type=float, nargs=6, default=[0.0] * 6, metavar="X", help="start pose, " + POSE_HELP)
    p.add_argument("--truth", type=float, nargs=6, default=None, metavar="X", help="optional true pose to report errors")
    p.add_argument("--trace", default=None, help="write a rerun recording (.rrd)")
    _add_registration(p)

    p = sub.add_parser("demo", help="register a random Gao-range DRR of a test phantom from the zero start and the learned start")
    p.add_argument("--subject", type=int, default=20, help="test phantom subject (default 20)")
    p.add_argument("--seed", type=int, default=None, help="seed of the random target pose (default: random)")
    p.add_argument("--shape", type=int, default=128)
    p.add_argument("--detector", type=int, default=128)
    p.add_argument("--step", type=float, default=1.0)
    p.add_argument("--geometry", choices=("paper", "prost"), default="paper")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--trace", default="demo.rrd", help="rerun recording to write (default demo.rrd); 'none' to skip")
    _add_registration(p)
    return parser


def _check_common(args) -> None:
    if args.shape < 8:
        raise CLIError(f"--shape must be at least 8 voxels, got {args.shape}")
    if getattr(args, "detector", None) is not None and args.detector < 3:
        raise CLIError(f"--detector must be at least 3 pixels, got {args.detector}")
    if not args.step > 0:
        raise CLIError(f"--step must be a positive number of mm, got {args.step}")
    if getattr(args, "max_iters", 1) < 1:
        raise CLIError(f"--max-iters must be at least 1, got {args.max_iters}")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise CLIError(f"--device {args.device}: no CUDA GPU is available; use --device cpu")


def cmd_render(args) -> None:
    from .render import render

    out = Path(args.out)
    if out.suffix not in (".png", ".npy"):
        raise CLIError(f"--out must end in .png or .npy, got {out.name!r}")
    if not out.parent.exists():
        raise CLIError(f"output folder does not exist: {out.parent}")
    volume = _volume(args)
    geometry = _geometry(args)
    with torch.no_grad():
        image = render(volume, _pose(args.pose, "--pose").to(args.device), geometry)[0].cpu().numpy()
    _save_image(image, out)
    print(f"wrote {out} ({geometry.height} x {geometry.width}, pose {args.pose})")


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
            :func:`format_table`. More starts (a learned initialiser's, say) are just more entries.
    """
    from .register import register

    if not starts:
        raise ValueError("register_starts needs at least one (name, pose) start")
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


def cmd_register(args) -> None:
    image = _load_image(Path(args.target))
    geometry = _geometry(args, *image.shape) if args.detector is None else _geometry(args)
    if image.shape != (geometry.height, geometry.width):
        raise CLIError(
            f"target is {image.shape[0]} x {image.shape[1]} pixels but --detector {args.detector} asks for "
            f"{geometry.height} x {geometry.width}; drop --detector to use the target's size"
        )
    if args.trace is not None and not args.trace.endswith(".rrd"):
        raise CLIError(f"--trace must end in .rrd, got {args.trace!r}")
    volume = _volume(args)
    target = torch.from_numpy(image)
    truth = None if args.truth is None else _pose(args.truth, "--truth")
    result, rows = register_starts(
        volume, target, geometry, [("init", _pose(args.init, "--init"))], truth=truth, trace=args.trace,
        **_registration_kwargs(args),
    )
    r = rows[0][1]
    print(f"final pose (rx ry rz deg, tx ty tz mm): {_fmt_pose(r['pose'])}")
    print(f"iterations: {r['iterations']} ({result.status[0]}), final loss: {r['final_loss']:.6f}, "
          f"time: {result.wall_time:.1f} s")
    if truth is not None:
        print(format_table(rows))
    if result.trace_path:
        print(f"trace: {result.trace_path} (open with: rerun {result.trace_path})")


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


def cmd_demo(args) -> None:
    from .geometry import sample_poses
    from .phantom import TEST_SUBJECTS, pelvis_phantom
    from .render import render

    if args.subject not in TEST_SUBJECTS:
        raise CLIError(f"--subject must be a test phantom ({TEST_SUBJECTS.start}-{TEST_SUBJECTS.stop - 1}), got {args.subject}")
    trace = None if args.trace.lower() == "none" else args.trace
    if trace is not None and not trace.endswith(".rrd"):
        raise CLIError(f"--trace must end in .rrd, got {trace!r}")
    seed = args.seed if args.seed is not None else int(torch.randint(0, 2**31 - 1, (1,)).item())
    truth = sample_poses(1, "gao", generator=torch.Generator().manual_seed(seed))
    volume = pelvis_phantom(args.subject, shape=args.shape).to(args.device)
    geometry = _geometry(args)
    with torch.no_grad():
        target = render(volume, truth.to(args.device), geometry)
    print(f"phantom {args.subject} ({args.shape}^3), detector {geometry.height}x{geometry.width}, seed {seed}")
    print(f"true pose (rx ry rz deg, tx ty tz mm): {_fmt_pose(truth[0].tolist())}")
    starts, notes = demo_starts(volume, target, geometry)
    for note in notes:
        print(note)
    result, rows = register_starts(volume, target, geometry, starts, truth=truth, trace=trace, **_registration_kwargs(args))
    for name, r in rows:
        print(f"{name} start -> pose {_fmt_pose(r['pose'])}")
    print(format_table(rows))
    print(f"registration time: {result.wall_time:.1f} s on {args.device}")
    if result.trace_path:
        print(f"wrote {result.trace_path}; open it with: rerun {result.trace_path}")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        _check_common(args)
        {"render": cmd_render, "register": cmd_register, "demo": cmd_demo}[args.command](args)
    except CLIError as exc:
        print(f"warpdrr {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except (ValueError, TypeError, FileNotFoundError, OSError) as exc:
        # Library errors already name the problem; keep them to one line.
        print(f"warpdrr {args.command}: error: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
