"""DICOM DXs simulated from the real CT register through ``warpdrr register``
from an initializer start to within 2 deg / 3 mm.

    python -m bench.dicom_cli --device cuda --fit-seconds 240 --cases 8 --out bench/results/dicom_cli.md
    python -m bench.dicom_cli --device cpu --shape 64 --detector 64 --fit-seconds 60 --cases 2 --out /tmp/dicom_cli.md

What it does, as a user would: loads the CT (/work/shared/data/pelvis-ct/ by default), trains a
patient-specific initializer for it (``init_net.fit``, ``--fit-seconds``; ``--initializer cohort``
uses the shipped one instead), then for each case draws a Gao-range pose, simulates a raw
("for processing", PixelIntensityRelationship LIN) DX of the CT at that pose with
``warpdrr.simulate_xray`` (tube spectrum, soft tissue, quantum noise, blur), writes it with pydicom
(geometry in DistanceSourceToDetector / DistanceSourceToPatient / ImagerPixelSpacing), and runs
``warpdrr register --ct CT --xray DX --initializer CKPT --method M --json`` in-process for each of
``--methods`` (default: the package's default method), on the same DXs from the same start. A case
succeeds when the JSON's pose is within 2 deg rotation RMSE and 3 mm translation RMSE of the truth.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench import report

TITLE = "Simulated DICOM DX of the real CT through warpdrr register"
HOW = ("Each case: a Gao-range pose, warpdrr.simulate_xray of the real CT (80 kVp spectrum, soft tissue, "
       "quantum noise, blur), written as a raw DX with pydicom, registered by `warpdrr register` from the "
       "initializer's start; success = rotation RMSE < 2 deg and translation RMSE < 3 mm.")
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pelvis-ct"


def write_dx(path: Path, line_integrals: np.ndarray, geometry, i0: float = 40000.0) -> Path:
    """A raw DX (PixelIntensityRelationship LIN) of ``line_integrals`` at the C-arm ``geometry``."""
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.1.1.1"  # Digital X-Ray, For Processing
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID, ds.SOPInstanceUID = meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID
    ds.Modality = "DX"
    ds.Rows, ds.Columns = line_integrals.shape
    ds.ImagerPixelSpacing = [geometry.pixel_size_y, geometry.pixel_size]
    ds.DistanceSourceToDetector, ds.DistanceSourceToPatient = geometry.sdd, geometry.sid
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    ds.PixelIntensityRelationship, ds.PixelIntensityRelationshipSign = "LIN", 1
    ds.PixelData = np.clip(np.round(i0 * np.exp(-line_integrals)), 0, 65535).astype(np.uint16).tobytes()
    ds.save_as(str(path), enforce_file_format=True)
    return path


def main(argv=None) -> int:
    import warpdrr
    from warpdrr.cli import main as warpdrr_main
    from warpdrr.register import DEFAULT_METHOD, METHODS

    p = argparse.ArgumentParser(prog="python -m bench.dicom_cli", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ct", default=str(DATA / "example_ct.nii.gz"))
    p.add_argument("--shape", type=int, default=128, help="CT voxels per side (default 128)")
    p.add_argument("--detector", type=int, default=128, help="DX pixels per side over the paper's field (128)")
    p.add_argument("--initializer", default=None, help="cohort or a checkpoint; default: train one (--fit-seconds)")
    p.add_argument("--fit-seconds", type=float, default=240.0, help="init_net.fit's time budget (default 240)")
    p.add_argument("--cases", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", nargs="+", default=[DEFAULT_METHOD], choices=sorted(METHODS),
                   help=f"warpdrr register --method, each on the same cases (default {DEFAULT_METHOD})")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", required=True, help="results markdown (bench.report)")
    args = p.parse_args(argv)
    out = report.check_output(args.out, TITLE)
    start = time.perf_counter()
    volume = warpdrr.load_ct(args.ct, shape=args.shape)
    geometry = warpdrr.Geometry.paper(step=2.0).with_detector(args.detector)
    work = Path(tempfile.mkdtemp(prefix="dicom_cli-"))
    if args.initializer is None:
        from init_net.patient import fit

        net = fit(volume, time_budget=args.fit_seconds, geometry=geometry.to_dict(), out_dir=str(work / "init"),
                  device=args.device, progress=False)
        initializer = str(net.saved_path)
    else:
        initializer = args.initializer
    truths = warpdrr.geometry.sample_poses(args.cases, "gao", generator=torch.Generator().manual_seed(args.seed))
    dxs = []
    for i, truth in enumerate(truths):
        with torch.no_grad():
            image = warpdrr.simulate_xray(volume.to(args.device), truth[None].to(args.device), geometry,
                                          photons=1e4, blur_mm=1.0, seed=args.seed + i)[0].double().cpu().numpy()
        dxs.append(write_dx(work / f"case{i}.dcm", image, geometry))
    rows, successes = [], {method: 0 for method in args.methods}
    for method in args.methods:  # the same DXs and the same initializer for every method
        for i, (truth, dx) in enumerate(zip(truths, dxs)):
            result = work / f"case{i}-{method}.json"
            code = warpdrr_main(["register", "--ct", args.ct, "--shape", str(args.shape), "--step", "2", "--xray",
                                 str(dx), "--initializer", initializer, "--method", method, "--device", args.device,
                                 "--json", str(result)])
            r = json.loads(result.read_text()) if result.exists() else None
            if r is None:
                rows.append([method, i, code, "-", "-", "-", "-"])
                continue
            e = warpdrr.metrics.pose_errors(torch.tensor([r["pose"]]), truth[None])
            s = warpdrr.metrics.pose_errors(torch.tensor([r["init_pose"]]), truth[None])
            rot, trans = float(e["rot_rmse"][0]), float(e["trans_rmse"][0])
            ok = rot < 2.0 and trans < 3.0
            successes[method] += ok
            rows.append([method, i, code, f"{float(s['rot_rmse'][0]):.2f} / {float(s['trans_rmse'][0]):.2f}",
                         f"{rot:.2f} / {trans:.2f}", r["status"], "yes" if ok else "no"])
    elapsed = time.perf_counter() - start
    lines = report.run_header(args.device, report.command("bench.dicom_cli", argv or sys.argv[1:]), seconds=elapsed)
    started = 'init_net.fit, %g s' % args.fit_seconds if args.initializer is None else args.initializer
    lines += [""] + [f"- `--method {method}`: {count} of {args.cases} cases within 2 deg / 3 mm (initializer: {started})."
                     for method, count in successes.items()] + [""]
    lines += report.table(["method", "case", "exit", "start rot / trans RMSE", "final rot / trans RMSE", "status",
                           "success"], rows)
    heading = f"{args.device}, CT {args.shape}^3, DX {args.detector} px"
    report.write_section(out, TITLE, HOW, heading, report.configuration("dicom_cli", args, ignore=("out",)), lines)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
