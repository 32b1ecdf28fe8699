"""Initializer-only pose errors on the test subjects, beside the paper's "Initializer" rows (Table 1),
and the initializer's inference time against one registration iteration.

For every checkpoint (the shipped ones in ``init_net/checkpoints/`` plus any ``--checkpoint``), the
test cases are ``--cases`` DRRs of each TEST subject (``warpdrr.TEST_SUBJECTS``, 20-24; 440 each = the
paper's 2,200) at poses drawn uniformly in the checkpoint's pose range (seeded per range, so every
variant sees the same cases), rendered at the checkpoint's geometry from
``warpdrr.pelvis_phantom(subject, shape)``. theta0 = ``Initializer.predict`` (stored weights as
shipped). Errors: :func:`warpdrr.metrics.pose_errors` + :func:`warpdrr.metrics.summarize`
(per-axis Euler errors; RMSE = mean over cases of the per-case RMSE over the three axes, as the
paper's tables). The zero pose ("Original": no initializer) is scored on the same cases.

Timing, batch 1, on ``--device``, median of ``--repeats`` after warm-up (CUDA synchronised):

* initializer: ``predict(target)`` (normalisation + ResNet-18 forward, float32, eval);
* one registration iteration: ``render(volume, pose)`` forward + backward to the pose through
  ``warpdrr.similarity.grad_ncc`` (the Intensity estimator's per-iteration work, optimizer step aside).

    python -m bench.initializer --device cuda                           # writes bench/results/initializer.md
    python -m bench.initializer --device cpu --cases 4 --repeats 3 --checkpoint PATH --out /tmp/x.md

The run's section replaces the section of the same configuration in ``--out`` (``bench.report``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

import init_net
from bench import report
from bench.table1 import PAPER
from init_net import Initializer
from warpdrr import TEST_SUBJECTS, Geometry, pelvis_phantom, render, sample_poses
from warpdrr.bridge import synchronize
from warpdrr.metrics import pose_errors, summarize
from warpdrr.similarity import grad_ncc

TITLE = "Initializer-only errors on the test subjects"
HOW_MEASURED = """\
Made by `python -m bench.initializer` (its module docstring says what is measured); one section per
configuration, the newest run of it. Test cases: DRRs of the test phantoms `warpdrr.pelvis_phantom`
20-24 (procedural phantoms, not the paper's NMDID CTs) at poses uniform in each checkpoint's range,
rendered at its geometry; theta0 = `Initializer.predict`. Each error cell: ours (the paper's Table 1).
Degrees and mm; RMSE is the mean over cases of the per-case RMSE of the three axes (per-axis Euler
errors, `warpdrr.metrics`). "Original" is the zero pose (no initializer) on the same cases. Timing:
batch 1, medians after warm-up, CUDA synchronised.
"""

COLUMNS = [("rot_rmse", "Rot. RMSE"), ("trans_rmse", "Trans. RMSE"), ("rot_mae", "Rot. MAE"),
           ("xy_mae", "xy-Trans. MAE"), ("z_mae", "z-Trans. MAE")]
LABELS = {"original": "Initializer (Original)", "1": "Initializer (Proposed,1)",
          "2pe": "Initializer (Proposed,2,PE)", "2peac": "Initializer (Proposed,2,PE,AC)"}
# The paper's Table 1 names these starts so (bench.table1's transcription).
PAPER_START = {"original": "original", "1": "proposed1", "2pe": "proposed2pe", "2peac": "proposed2peac"}
_RANGE_SEED = {"gao": 2024, "extended": 2025}


def _median_ms(fn, device, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    synchronize(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def make_cases(pose_range: str, geometry: Geometry, shape: int, cases: int, device, volumes: dict):
    """(targets (N, H, W), truth (N, 6), subject of each row) over TEST_SUBJECTS, seeded per range."""
    gen = torch.Generator().manual_seed(_RANGE_SEED[pose_range])
    targets, truth, subjects = [], [], []
    for s in TEST_SUBJECTS:
        if (s, shape) not in volumes:
            volumes[(s, shape)] = pelvis_phantom(s, shape=shape).to(device)
        poses = sample_poses(cases, pose_range, gen).to(device)
        with torch.no_grad():
            for start in range(0, cases, 256):
                targets.append(render(volumes[(s, shape)], poses[start : start + 256], geometry))
        truth.append(poses)
        subjects += [s] * cases
    return torch.cat(targets), torch.cat(truth), subjects


def evaluate(model: Initializer, cases: int, device, volumes: dict, shape: int | None) -> dict:
    geometry = model.geometry
    shape = shape or int(model.metadata.get("phantom_shape") or 128)
    targets, truth, subjects = make_cases(model.pose_range, geometry, shape, cases, device, volumes)
    preds = []
    for i, s in enumerate(TEST_SUBJECTS):
        sl = slice(i * cases, (i + 1) * cases)
        preds.append(model.predict(targets[sl], volume=volumes[(s, shape)]))
    pred = torch.cat(preds)
    ours = summarize(pose_errors(pred, truth))
    zero = summarize(pose_errors(torch.zeros_like(truth), truth))
    return {"ours": ours, "zero": zero, "shape": shape, "targets": targets[:1], "volume": volumes[(TEST_SUBJECTS[0], shape)]}


def timings(model: Initializer, target: torch.Tensor, volume, device, repeats: int) -> tuple[float, float]:
    pose = torch.zeros((1, 6), device=device)
    # The "2" variants' moving image is the same zero-pose DRR for every target of a CT: rendered once.
    moving = render(volume, pose, model.geometry) if model.n_images == 2 else None
    init_ms = _median_ms(lambda: model.predict(target, moving=moving), device, repeats)

    def iteration():
        p = pose.clone().requires_grad_(True)
        loss = grad_ncc(render(volume, p, model.geometry), target).sum()
        loss.backward()

    iter_ms = _median_ms(iteration, device, repeats)
    return init_ms, iter_ms


def paper_row(pose_range: str, variant: str) -> dict:
    """The paper's initializer row for ``variant`` ("original", "1", ...): column key -> value."""
    _, *values = PAPER[pose_range]["initializer"][PAPER_START[variant]]
    return dict(zip([key for key, _ in COLUMNS], values))


def _row(label: str, values: dict, paper: dict) -> list[str]:
    return [label] + [f"{values[key]:.2f} ({paper[key]:.2f})" for key, _ in COLUMNS]


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", action="append", default=[], help="extra checkpoint file (repeatable)")
    ap.add_argument("--no-shipped", action="store_true", help="skip init_net/checkpoints/*.safetensors")
    ap.add_argument("--cases", type=int, default=440, help="test cases per test subject (440 x 5 = 2,200)")
    ap.add_argument("--shape", type=int, default=None, help="phantom size (default: the checkpoint's)")
    ap.add_argument("--repeats", type=int, default=50, help="timing repeats")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "initializer.md"),
                    help="results file to write the run's section into")
    return ap.parse_args(argv)


def configuration(a) -> str:
    """What a results section is filed under: the options, the checkpoints by file name (not where
    they were read from), not the timing repeats or the output."""
    filed = argparse.Namespace(**{**vars(a), "checkpoint": [Path(p).name for p in a.checkpoint]})
    return report.configuration("initializer", filed, ignore=("out", "repeats"))


def main(argv=None) -> int:
    a = parse_args(argv)
    out = report.check_output(a.out, TITLE)
    started = time.perf_counter()
    device = torch.device(a.device)
    paths = [] if a.no_shipped else sorted(init_net.CHECKPOINT_DIR.glob("*.safetensors"))
    paths += [Path(p) for p in a.checkpoint]
    if not paths:
        print("no checkpoints: ship some in init_net/checkpoints/ or pass --checkpoint PATH", file=sys.stderr)
        return 2
    volumes: dict = {}
    results = []
    for path in paths:
        model = Initializer.load(path, device=device)
        t0 = time.perf_counter()
        r = evaluate(model, a.cases, device, volumes, a.shape)
        r["init_ms"], r["iter_ms"] = timings(model, r["targets"], r["volume"], device, a.repeats)
        r["seconds"] = time.perf_counter() - t0
        r["path"], r["meta"] = path, model.metadata
        results.append(r)
        print(f"{path.name}: {r['ours']}  init {r['init_ms']:.2f} ms, iteration {r['iter_ms']:.2f} ms", flush=True)

    # The paper's row order (1, 2,PE, 2,PE,AC) rather than file-name order.
    results.sort(key=lambda r: (r["meta"]["pose_range"], list(LABELS).index(r["meta"]["variant"])))
    lines = report.run_header(device, report.command("bench.initializer", argv), seconds=time.perf_counter() - started)
    lines.append(f"- Cases: {a.cases} per test subject x {len(TEST_SUBJECTS)} subjects ({list(TEST_SUBJECTS)}).")
    for pose_range in ("gao", "extended"):
        rows = [r for r in results if r["meta"]["pose_range"] == pose_range]
        if not rows:
            continue
        title = "Gao et al. pose range (+-20 deg, +-30 mm)" if pose_range == "gao" else "Extended pose range (+-45 deg, +-50 mm)"
        table = [_row(LABELS["original"], rows[0]["zero"], paper_row(pose_range, "original"))]
        table += [_row(f"{LABELS[r['meta']['variant']]} `{r['path'].name}`", r["ours"],
                       paper_row(pose_range, r["meta"]["variant"])) for r in rows]
        lines += ["", f"### {title}", "", *report.table(["Method", *(c for _, c in COLUMNS)], table)]
    lines += ["", "### Inference time against one registration iteration (batch 1)", "",
              *report.table(["Checkpoint", "initializer predict (ms)", "one iteration: render fwd+bwd + grad_ncc (ms)",
                             "ratio"],
                            ([f"`{r['path'].name}`", f"{r['init_ms']:.2f}", f"{r['iter_ms']:.2f}",
                              f"{r['init_ms'] / r['iter_ms']:.2f}"] for r in results)),
              "", f"Medians of {a.repeats} calls after 3 warm-up calls"
              + (", CUDA synchronised" if device.type == "cuda" else "") + ". The initializer's time includes "
              "normalising the target (and, for the \"2\" variants, the moving image rendered once beforehand); "
              "the iteration's excludes the optimizer step.", "",
              "### Training records (from each checkpoint's metadata)", ""]
    for r in results:
        m, s = r["meta"], r["meta"]["storage"]
        ptq = s.get("post_training_int8_of_float_weights")
        lines += [
            f"- `{r['path'].name}`: variant {m['variant']}, range {m['pose_range']}, trained by `{m.get('command')}` "
            f"on {m.get('device')}: {m.get('epochs')} epochs of "
            f"{m.get('samples')} DRRs (requested {m.get('epochs_requested')}, time budget hit: "
            f"{m.get('stopped_by_time_budget')}) in {m.get('train_seconds')} s, best validation MSE "
            f"{m.get('val_loss'):.3f} at epoch {m.get('best_epoch')} (subjects {m.get('val_subjects')}); "
            f"ImageNet: {m.get('imagenet') or 'no (random init)'}; train subjects {m.get('train_subjects')}.",
            f"  Storage {s['format']} ({s['bytes'] / 1e6:.2f} MB, {s.get('quantization_aware_epochs', 0)} int8-aware "
            f"epochs): stored vs trained predictions differ by at most {s['max_delta_deg']:.4f} deg / "
            f"{s['max_delta_mm']:.4f} mm over {s['n_images']} validation images (bound 0.1 / 0.1: "
            f"{'met' if s['bound_met'] else 'NOT met'})"
            + (f"; plain int8 rounding of the float-trained weights would have changed them by "
               f"{ptq['max_delta_deg']:.3f} deg / {ptq['max_delta_mm']:.3f} mm." if ptq else "."),
        ]
    heading = f"{'GPU' if device.type == 'cuda' else 'CPU'}, {a.cases} cases per test subject"
    report.write_section(out, TITLE, HOW_MEASURED, heading, configuration(a), lines)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
