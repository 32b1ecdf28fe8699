"""Kernel code-generation variants, timed against the shipped kernels in one process (CUDA only).

A developer benchmark behind the choices in ``warpdrr/kernels/raymarch.py`` (``FORWARD_OPTIONS``,
``POSE_ADJOINT_OPTIONS``): each variant is the same kernel source compiled with other Warp kernel
options (a register cap, the grid-stride loop). Unlike the other scripts in ``bench/`` it reaches
into ``warpdrr.kernels.raymarch``: it builds variants with the module's kernel builders and swaps
them into the renderer's kernel tables for the duration of a measurement. These options change registers
and loop shape only, so images should not change; the script compares each variant's image and pose
gradient with the shipped kernels' and reports the difference.

Measured, per detector size at one batch (``--batch``): forward DRR/s of each forward variant (both
samplers, empty-space skipping on), and forward+backward DRR/s of each pose-adjoint variant (texture
forward, so the adjoint dominates). Variants are interleaved: ``--rounds`` rounds, each timing every
variant once for ``--min-time`` seconds; the median over rounds is reported, with the spread, so a
drifting clock or a busy neighbour shows. Registers, local (spilled) bytes and resident blocks of 256
threads per SM come from the CUDA driver for each compiled kernel.

    python -m bench.kernel_variants --sizes 128 200 --batch 256 --out bench/results/kernel_variants.md

``--out`` replaces the section of the same configuration in the results file (``bench.report``).
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import glob
import os
import re
import statistics
import time
from pathlib import Path

import torch

import warpdrr
from bench import report
from bench.drr_speed import cuda_call_seconds
from warpdrr.kernels import raymarch

TITLE = "Kernel code-generation variants"
HOW_MEASURED = """\
Made by `python -m bench.kernel_variants` (its module docstring says what is measured); one section per
configuration, the newest run of it. Each variant is the shipped ray-march kernel's source compiled
with other Warp kernel options (a register cap, Warp's grid-stride loop), timed interleaved with the
shipped kernels in one process: forward DRR/s of each forward variant (both samplers), and
forward+backward DRR/s of each pose-adjoint variant (texture forward, so they differ in the adjoint
only). Registers, spilled bytes and resident blocks of 256 threads per SM come from the CUDA driver.
The last column compares each variant's image or pose gradient with the shipped kernel's.
"""

# label -> Warp kernel options merged over the shipped ones (None removes a cap).
FORWARD_VARIANTS = {
    "shipped": {},
    "grid-stride loop": {"grid_stride": True},
    "cap 56 registers": {"cuda_max_registers": 56},
    "cap 48 registers": {"cuda_max_registers": 48},
    "cap 40 registers": {"cuda_max_registers": 40},
}
ADJOINT_VARIANTS = {
    "shipped": {},
    "no register cap": {"cuda_max_registers": None},
    "cap 80 registers": {"cuda_max_registers": 80},
    "cap 48 registers": {"cuda_max_registers": 48},
    "cap 64, no grid-stride loop": {"grid_stride": False},
}


def geometry(size: int) -> warpdrr.Geometry:
    """The paper's C-arm at ``size`` x ``size`` pixels over the same field of view, ~256 samples per ray."""
    return dataclasses.replace(warpdrr.Geometry.paper().with_detector(size), step=1.0018)


def timed(step, min_time: float) -> float:
    """Median seconds per call (CUDA events) over at least 3 calls and ``min_time`` seconds."""
    step()
    torch.cuda.synchronize()
    times = []
    started = time.perf_counter()
    while len(times) < 3 or time.perf_counter() - started < min_time:
        times.append(cuda_call_seconds(step))
    return statistics.median(times)


def kernel_resources(names: list[str]) -> dict[str, tuple[int, int, int]]:
    """Kernel key -> (registers, local bytes, blocks of 256 threads per SM), read with the CUDA driver
    from the cubins in Warp's kernel cache."""
    import warp as wp

    cuda = ctypes.CDLL("libcuda.so.1")
    found: dict[str, tuple[int, int, int]] = {}
    for path in glob.glob(os.path.join(wp.config.kernel_cache_dir, "**", "*.cubin"), recursive=True):
        data = Path(path).read_bytes()
        symbols = set(m.decode() for m in re.findall(rb"([A-Za-z0-9_]+_cuda_kernel_forward)", data))
        wanted = {s: n for s in symbols for n in names if re.fullmatch(re.escape(n) + r"_[0-9a-f]+_cuda_kernel_forward", s)}
        module = ctypes.c_void_p()
        if not wanted or cuda.cuModuleLoad(ctypes.byref(module), path.encode()):
            continue
        for symbol, name in wanted.items():
            function = ctypes.c_void_p()
            if cuda.cuModuleGetFunction(ctypes.byref(function), module, symbol.encode()):
                continue
            registers, local, blocks = ctypes.c_int(), ctypes.c_int(), ctypes.c_int()
            cuda.cuFuncGetAttribute(ctypes.byref(registers), 4, function)  # CU_FUNC_ATTRIBUTE_NUM_REGS
            cuda.cuFuncGetAttribute(ctypes.byref(local), 3, function)  # CU_FUNC_ATTRIBUTE_LOCAL_SIZE_BYTES
            cuda.cuOccupancyMaxActiveBlocksPerMultiprocessor(ctypes.byref(blocks), function, 256, ctypes.c_size_t(0))
            found[name] = (registers.value, local.value, blocks.value)
        cuda.cuModuleUnload(module)
    return found


def relative_difference(a: torch.Tensor, b: torch.Tensor) -> str:
    if torch.equal(a, b):
        return "identical"
    return f"{float((a - b).norm() / b.norm()):.1e}"


def slug(label: str) -> str:
    return "_" + re.sub(r"[^a-z0-9]+", "_", label.lower()).strip("_")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[128, 200], help="square detector sizes, pixels")
    p.add_argument("--batch", type=int, default=256, help="poses per call")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--min-time", type=float, default=0.12, help="seconds per variant per round")
    p.add_argument("--out", type=Path, default=None, help="results file to write the run's section into (default: print)")
    return p.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    if not torch.cuda.is_available():
        raise SystemExit("bench.kernel_variants measures CUDA code generation: it needs a CUDA GPU")
    out = None if args.out is None else report.check_output(args.out, TITLE)
    started = time.perf_counter()
    device = torch.device("cuda")
    volume = warpdrr.pelvis_phantom(20).to(device)

    shipped_forward = dict(raymarch.FORWARD_KERNELS)
    shipped_adjoint = dict(raymarch.POSE_ADJOINT_KERNELS)
    forward = {
        (sampler, label): shipped_forward[(sampler, True)] if not options
        else raymarch.make_forward(sampler, True, suffix=slug(label), **options)
        for sampler in ("exact", "texture")
        for label, options in FORWARD_VARIANTS.items()
    }
    adjoint = {
        label: shipped_adjoint[True] if not options else raymarch.make_pose_adjoint(True, suffix=slug(label), **options)
        for label, options in ADJOINT_VARIANTS.items()
    }

    def use(sampler=None, forward_kernel=None, adjoint_kernel=None):
        raymarch.FORWARD_KERNELS.update(shipped_forward)
        raymarch.POSE_ADJOINT_KERNELS.update(shipped_adjoint)
        if forward_kernel is not None:
            raymarch.FORWARD_KERNELS[(sampler, True)] = forward_kernel
        if adjoint_kernel is not None:
            raymarch.POSE_ADJOINT_KERNELS[True] = adjoint_kernel

    lines = []
    for size in args.sizes:
        geo = geometry(size)
        pose = warpdrr.sample_poses(args.batch, "gao", torch.Generator().manual_seed(0)).to(device)
        leaf = pose.detach().clone().requires_grad_(True)
        weights = torch.rand((args.batch, size, size), generator=torch.Generator().manual_seed(1)).to(device)

        def forward_step(sampler):
            def step():
                with torch.no_grad():
                    return warpdrr.render(volume, pose, geo, sampler=sampler)
            return step

        def backward_step():
            image = warpdrr.render(volume, leaf, geo, sampler="texture")
            (image * weights).sum().backward()
            grad = leaf.grad
            leaf.grad = None
            return image.detach(), grad

        # Registers and loop shape should not change a result: say how far each variant's is off.
        reference = {s: forward_step(s)() for s in ("exact", "texture")}
        reference_grad = backward_step()[1]
        agreement = {}
        for (sampler, label), kernel in forward.items():
            use(sampler, forward_kernel=kernel)
            image = forward_step(sampler)()
            agreement[("forward", sampler, label)] = relative_difference(image, reference[sampler])
        for label, kernel in adjoint.items():
            use(adjoint_kernel=kernel)
            agreement[("forward+backward", "pose adjoint", label)] = relative_difference(backward_step()[1], reference_grad)

        results: dict[tuple, list[float]] = {}
        for _ in range(args.rounds):
            for (sampler, label), kernel in forward.items():
                use(sampler, forward_kernel=kernel)
                results.setdefault(("forward", sampler, label), []).append(timed(forward_step(sampler), args.min_time))
            for label, kernel in adjoint.items():
                use(adjoint_kernel=kernel)
                results.setdefault(("forward+backward", "pose adjoint", label), []).append(
                    timed(backward_step, args.min_time)
                )
        use()
        names = {key: (forward[(key[1], key[2])] if key[0] == "forward" else adjoint[key[2]]).key for key in results}
        resources = kernel_resources(sorted(set(names.values())))
        rows = []
        for key, times in results.items():
            median = statistics.median(times)
            base = statistics.median(results[(key[0], key[1], "shipped")])
            regs, local, blocks = resources.get(names[key], ("?", "?", "?"))
            rows.append([*key, f"{args.batch / median:,.0f}", f"{base / median:.2f}x",
                         f"{min(times) / median:.2f}-{max(times) / median:.2f}", regs, local, blocks, agreement[key]])
        lines += ["", f"### {size} x {size}, batch {args.batch}", "",
                  *report.table(["mode", "kernel", "variant", "DRR/s", "vs shipped", "spread over rounds", "registers",
                                 "local bytes", "blocks/SM", "result vs shipped"], rows)]

    header = report.run_header(device, report.command("bench.kernel_variants", argv),
                               seconds=time.perf_counter() - started)
    header += [
        "- Scene: warpdrr.pelvis_phantom(20), the paper's C-arm at each size over the same field of view, step "
        "1.0018 mm (about 256 samples per ray), poses `sample_poses(B, 'gao')` (seed 0), empty-space skipping on.",
        f"- Shipped options: forward {raymarch.FORWARD_OPTIONS}, pose adjoint {raymarch.POSE_ADJOINT_OPTIONS}. "
        "Forward+backward rows use the texture forward, so they differ in the adjoint only. The last column "
        "compares each variant's image (forward) or pose gradient (forward+backward) with the shipped kernel's: "
        "identical, or the relative L2 difference.",
    ]
    heading = f"GPU, {' and '.join(f'{s} x {s}' for s in args.sizes)}, batch {args.batch}"
    print("\n".join([f"## {heading}", "", *header, *lines]))
    if out is not None:
        report.write_section(out, TITLE, HOW_MEASURED, heading,
                             report.configuration("kernel_variants", args, ignore=("out", "rounds", "min_time")),
                             header + lines)
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
