"""Registration throughput: DRR forward+backward per second inside a ``warpdrr.register`` call, beside
the standalone ``GraphedLoss`` rate, on the same GPU in one run.

A registration iteration of the Intensity method renders the batch's DRRs, compares them with the
targets (the authors' gradient NCC), and back-propagates to the poses; ``register`` then updates
each case's pose and tests its stopping rule. This times, at one detector size and batch size:

* ``graph_loss``: ``GraphedRenderer(...).graph_loss(grad_ncc against the targets)`` called at the same
  poses again and again: one CUDA graph replay of ray march, loss, backward and pose adjoint per call,
  value and gradient returned to the caller (what the renderer itself does per iteration);
* ``register``, every case running: ``register(method="intensity", similarity="grad_ncc",
  loop="device")`` (on CUDA what ``loop="auto"`` takes; on the CPU the same step run eagerly, so a
  CPU smoke run exercises it) with a tolerance no case meets, so every case does ``--iters``
  iterations (the device loop's whole-batch rate, graph capture included);
* ``register``, paper's stopping rule: the default schedule (stop when the std of the last 10 losses
  is below 1e-4, at most 300 iterations) from the zero start, where cases stop at different times
  (stopped cases are rendered at a pose that shows nothing, and once at most half of a step's cases
  run, the loop captures a step over the running ones);
* ``register``, host loop: as the second, with ``loop="host"`` (render() and autograd for the running
  cases at each iteration), at fewer iterations.

Rates are DRR forward+backward renders per second: the batch times the replays for graph_loss, the
iterations summed over cases divided by ``RegistrationResult.wall_time`` for ``register``. Each
measure runs ``--rounds`` times, alternating, and the report gives the median.

    python -m bench.register_speed --out bench/results/register_speed.md          # 128 x 128, batch 512
    python -m bench.register_speed --batch 64 --iters 50 --rounds 1                 # quick look
    python -m bench.register_speed --device cpu --size 16 --shape 16 --batch 2 --iters 3 --host-iters 3 \
        --calls 2 --rounds 1                                                        # CPU smoke run
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

import warpdrr as wd
from bench import report
from warpdrr.bridge import synchronize
from warpdrr.register import Schedule
from warpdrr.similarity import grad_ncc

GOAL = 0.8  # of the graph_loss rate
TARGET = 30_000  # DRR forward+backward per second inside register on one H100 at 128 x 128, batch 512

TITLE = "Registration throughput inside warpdrr.register"
HOW_MEASURED = """\
Made by `python -m bench.register_speed` (its module docstring says what each measure times); one
section per configuration, the newest run of it. Rates are DRR forward+backward renders per second,
medians of alternated rounds; "of graph_loss" is the share of the standalone `graph_loss` rate on
the same GPU in the same run.
"""


def device_name(device: torch.device) -> str:
    """The GPU's name (the target is for an H100; other GPUs are named as they are), or "the CPU"."""
    return f"this {torch.cuda.get_device_name(device)}" if device.type == "cuda" else "the CPU"


def graph_loss_rate(volume, geometry, pose, target, calls: int) -> float:
    """Renders per second of ``graph_loss`` (grad_ncc) at ``pose``, synchronised at the end."""
    step = wd.GraphedRenderer(volume, geometry, pose.shape[0]).graph_loss(lambda image: grad_ncc(image, target))
    for _ in range(min(calls, 10)):
        step(pose)
    synchronize(pose.device)
    started = time.perf_counter()
    for _ in range(calls):
        step(pose)
    synchronize(pose.device)
    return pose.shape[0] * calls / (time.perf_counter() - started)


def register_rate(volume, geometry, init, target, schedule: Schedule, loop: str = "device") -> tuple[float, object]:
    """(renders per second, result) of one ``register`` call (the paper's Intensity)."""
    result = wd.register(volume, target, geometry, init, "intensity", similarity="grad_ncc", schedule=schedule,
                         loop=loop)
    return float(result.iterations.sum()) / result.wall_time, result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=128, help="square detector, pixels (Geometry.paper()'s field of view)")
    parser.add_argument("--batch", type=int, default=512, help="cases per register call")
    parser.add_argument("--shape", type=int, default=128, help="voxels per side of the phantom")
    parser.add_argument("--iters", type=int, default=300, help="iterations of the every-case-running measure")
    parser.add_argument("--host-iters", type=int, default=40, help="iterations of the host-loop measure")
    parser.add_argument("--calls", type=int, default=100, help="timed graph_loss calls per round")
    parser.add_argument("--rounds", type=int, default=3, help="alternated rounds per measure")
    parser.add_argument("--out", default=None, help="markdown report to write (default: print it)")
    parser.add_argument("--device", default="cuda", help="'cuda' (what it is for) or 'cpu' (a smoke run: no graphs)")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        sys.exit("bench.register_speed times CUDA graphs: it needs a CUDA GPU (or --device cpu for a smoke run)")
    for name in ("size", "batch", "shape", "iters", "host_iters", "calls", "rounds"):
        if getattr(args, name) < 1:
            sys.exit(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    out = report.check_output(args.out, TITLE) if args.out else None  # before any work
    started = time.perf_counter()
    device = torch.device(args.device)
    volume = wd.pelvis_phantom(20, shape=args.shape).to(device)
    geometry = wd.Geometry.paper().with_detector(args.size)
    truth = wd.sample_poses(args.batch, "gao", torch.Generator().manual_seed(0)).to(device)
    target = wd.render(volume, truth, geometry)
    zero = torch.zeros_like(truth)
    running = Schedule(max_iters=args.iters, tol=1e-30)  # no case meets it: every case runs every iteration

    wd.register(volume, target[:2], geometry, zero[:2], "intensity", similarity="grad_ncc",
                schedule=Schedule(max_iters=12))  # kernels compiled and loaded before any timing
    rates: dict[str, list[float]] = {}
    results = {}
    for r in range(args.rounds):
        measures = {
            "graph_loss": lambda: (graph_loss_rate(volume, geometry, zero, target, args.calls), None),
            "register, every case running": lambda: register_rate(volume, geometry, zero, target, running),
            "register, paper's stopping rule": lambda: register_rate(volume, geometry, zero, target, Schedule()),
            "register, host loop": lambda: register_rate(
                volume, geometry, zero, target, Schedule(max_iters=args.host_iters, tol=1e-30), loop="host"),
        }
        names = list(measures) if r % 2 == 0 else list(reversed(measures))
        for name in names:
            rate, result = measures[name]()
            rates.setdefault(name, []).append(rate)
            if result is not None:
                results[name] = result
            print(f"round {r}: {name}: {rate:,.0f} per second", flush=True)
    reference = statistics.median(rates["graph_loss"])
    rows = []
    for name, values in rates.items():
        rate = statistics.median(values)
        result = results.get(name)
        detail = "-"
        if result is not None:
            iters = result.iterations.double()
            detail = (f"{int(iters.sum()):,} iterations (mean {float(iters.mean()):.1f}, max {int(iters.max())}) "
                      f"in {result.wall_time:.2f} s, loop {result.stage_loops[0]}")
        rows.append(f"| {name} | {rate:,.0f} | {rate / reference:.0%} | {detail} |")
    best = statistics.median(rates["register, every case running"])
    real = statistics.median(rates["register, paper's stopping rule"])
    lines = [
        *report.run_header(device, report.command("bench.register_speed", argv),
                           seconds=time.perf_counter() - started),
        f"- Scene: warpdrr.pelvis_phantom(20, shape={args.shape}); Geometry.paper() at {args.size} x {args.size}; "
        f"targets at `sample_poses({args.batch}, 'gao')` (seed 0), every case from the zero pose; "
        f"medians of {args.rounds} alternated rounds.",
        "",
        "| measure | DRR forward+backward per second | of graph_loss | one call |",
        "| --- | --- | --- | --- |",
        *rows,
        "",
        f"Goal: register at least {GOAL:.0%} of graph_loss ({'met' if best >= GOAL * reference else 'not met'} with "
        f"every case running, {'met' if real >= GOAL * reference else 'not met'} with the stopping rule); target "
        f"{TARGET:,} per second at 128 x 128, batch 512 on one H100 "
        f"({'met' if best >= TARGET else 'not met'} with every case running, "
        f"{'met' if real >= TARGET else 'not met'} with the stopping rule, on {device_name(device)}).",
    ]
    heading = f"{'GPU' if device.type == 'cuda' else 'CPU'}, {args.size} x {args.size}, batch {args.batch}"
    key = report.configuration("register_speed", args, ignore=("out", "rounds", "calls"))
    if out is not None:
        report.write_section(out, TITLE, HOW_MEASURED, heading, key, lines)
        print(f"wrote {out}")
    else:
        print("\n".join([f"## {heading}", "", *lines]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
