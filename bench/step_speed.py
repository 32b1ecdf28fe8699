"""Time of one optimisation step through the three ways warpdrr gives a loss's pose gradient.

A registration iteration renders the moving image, compares it with the target and needs the loss's
gradient with respect to the pose. This times that step, in one process, through

* ``render()`` and autograd,
* ``GraphedRenderer`` (CUDA graphs of the ray march and of the pose adjoint) and autograd,
* ``GraphedRenderer.graph_loss`` (the whole step as one CUDA graph, gradient returned),

for two losses: the benchmark's ``sum(w * I)`` with a synchronise after each call (the
forward+backward of bench/drr_speed.py), and the authors' gradient NCC against a target, whose value
and gradient are copied to the host after each call, as the registration loop does. The variants
alternate over several rounds (the order reversed every other round) and the report gives each
one's median time per call. It first checks that ``graph_loss``'s grad_ncc value and gradient equal
``render()`` and autograd's.

    python -m bench.step_speed --out bench/results/step_speed.md
    python -m bench.step_speed --sizes 128 --batches 1 --rounds 3 --calls 50     # quick look

``--out`` replaces the section of the same configuration in the results file (``bench.report``).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time

import torch

import warpdrr as wd
from bench import report
from warpdrr.similarity import grad_ncc

TITLE = "One optimisation step: render(), GraphedRenderer and graph_loss"
HOW_MEASURED = """\
Made by `python -m bench.step_speed` (its module docstring says what is timed); one section per
configuration, the newest run of it. One registration-like step, the moving image, a loss against the
target and the loss's pose gradient, timed three ways in one process: `render()` and autograd,
`GraphedRenderer` and autograd, and `GraphedRenderer.graph_loss` (the whole step as one CUDA graph).
Two losses: `sum(w * I)` synchronised after each call, and the authors' `grad_ncc` with its value and
gradient copied to the host after each call, as the registration loop does. The variants alternate
over rounds; medians per call. The section's reading is written by hand.
"""


def seconds_per_call(step, calls: int, synchronise_each: bool) -> float:
    for _ in range(10):
        step()
    torch.cuda.synchronize()
    started = time.perf_counter()
    for _ in range(calls):
        step()
        if synchronise_each:
            torch.cuda.synchronize()
    torch.cuda.synchronize()
    return (time.perf_counter() - started) / calls


def variants(volume, geometry, pose, target, weights):
    """name -> loss -> (step, synchronise after each call)."""
    graphed = wd.GraphedRenderer(volume, geometry, pose.shape[0])
    weighted_step = graphed.graph_loss(lambda image: (image * weights).sum())
    ncc_step = graphed.graph_loss(lambda image: grad_ncc(image, target))
    leaf = pose.clone().requires_grad_(True)

    def through_autograd(render_fn):
        def weighted():
            (render_fn(leaf) * weights).sum().backward()
            leaf.grad = None

        def ncc():
            x = pose.clone().requires_grad_(True)
            loss = grad_ncc(render_fn(x), target)
            (grad,) = torch.autograd.grad(loss.sum(), x)
            loss.detach().cpu(), grad.cpu()

        return {"sum(w * I), synchronised": (weighted, True), "grad_ncc, copied to the host": (ncc, False)}

    def one_graph():
        def ncc():
            loss, grad = ncc_step(pose)
            loss.cpu(), grad.cpu()

        return {"sum(w * I), synchronised": (lambda: weighted_step(pose), True), "grad_ncc, copied to the host": (ncc, False)}

    return {
        "render()": through_autograd(lambda p: wd.render(volume, p, geometry)),
        "GraphedRenderer": through_autograd(graphed),
        "graph_loss": one_graph(),
    }, ncc_step


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 200], help="square detector sizes, pixels")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16], help="poses per call")
    parser.add_argument("--rounds", type=int, default=7, help="alternated rounds per variant")
    parser.add_argument("--calls", type=int, default=200, help="timed calls per round")
    parser.add_argument("--out", default=None, help="results file to write the run's section into (default: print)")
    return parser.parse_args(argv)


def configuration(args) -> str:
    """What a results section is filed under: detectors and batches (not the rounds and calls)."""
    return report.configuration("step_speed", args, ignore=("out", "rounds", "calls"))


def main(argv=None) -> None:
    args = parse_args(argv)
    if not torch.cuda.is_available():
        sys.exit("bench.step_speed times CUDA graphs: it needs a CUDA GPU")
    if args.rounds < 1 or args.calls < 1:
        sys.exit("--rounds and --calls must be positive")
    out = None if args.out is None else report.check_output(args.out, TITLE)
    started = time.perf_counter()
    device = torch.device("cuda")
    volume = wd.pelvis_phantom(20).to(device)
    paper = wd.Geometry.paper()
    rows = []
    checks = []
    for size in args.sizes:
        for batch in args.batches:
            geometry = dataclasses.replace(paper.with_detector(size), step=1.0018)
            pose = wd.sample_poses(batch, "gao", torch.Generator().manual_seed(0)).to(device).float()
            target = wd.render(volume, wd.sample_poses(batch, "gao", torch.Generator().manual_seed(1)).to(device), geometry)
            weights = torch.rand((batch, size, size), generator=torch.Generator().manual_seed(2)).to(device)
            steps, ncc_step = variants(volume, geometry, pose, target, weights)

            x = pose.clone().requires_grad_(True)
            expected_loss = grad_ncc(wd.render(volume, x, geometry), target)
            (expected_grad,) = torch.autograd.grad(expected_loss.sum(), x)
            loss, grad = ncc_step(pose)
            expected_loss = expected_loss.detach()
            loss_diff = float(((loss - expected_loss) / expected_loss).abs().max())
            grad_diff = float(((grad - expected_grad).norm(dim=1) / expected_grad.norm(dim=1)).max())
            checks.append(f"- {size} x {size}, B = {batch}: grad_ncc value within {loss_diff:.1e}, "
                          f"pose gradient within {grad_diff:.1e} (relative, largest over the batch)")

            times: dict = {}
            for r in range(args.rounds):
                names = list(steps) if r % 2 == 0 else list(reversed(steps))
                for name in names:
                    for loss_name, (step, synchronise_each) in steps[name].items():
                        times.setdefault((name, loss_name), []).append(seconds_per_call(step, args.calls, synchronise_each))
            for loss_name in steps["render()"]:
                ms = {name: 1e3 * statistics.median(times[(name, loss_name)]) for name in steps}
                rows.append([
                    f"{size} x {size}", batch, loss_name, f"{ms['render()']:.3f}", f"{ms['GraphedRenderer']:.3f}",
                    f"{ms['graph_loss']:.3f}", f"{ms['render()'] / ms['graph_loss']:.2f}x",
                    f"{ms['GraphedRenderer'] / ms['graph_loss']:.2f}x",
                ])
                print(" | ".join(map(str, rows[-1])), flush=True)
    lines = report.run_header(device, report.command("bench.step_speed", argv), seconds=time.perf_counter() - started)
    lines += [
        f"- Scene: warpdrr.pelvis_phantom(20); poses `sample_poses(B, 'gao')` (seed 0), target rendered at "
        f"seed 1's; step 1.0018 mm; {args.rounds} alternated rounds of {args.calls} calls, medians.",
        "- graph_loss against render() and autograd (grad_ncc):",
        *checks,
        "",
        *report.table(["detector", "B", "loss", "render() + autograd, ms", "GraphedRenderer + autograd, ms",
                       "graph_loss, ms", "graph_loss vs render()", "graph_loss vs GraphedRenderer"], rows),
    ]
    heading = (f"GPU, {' and '.join(f'{s} x {s}' for s in args.sizes)}, "
               f"batches {', '.join(map(str, args.batches))}")
    print("\n".join([f"## {heading}", "", *lines]))
    if out is not None:
        report.write_section(out, TITLE, HOW_MEASURED, heading, configuration(args), lines)
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
