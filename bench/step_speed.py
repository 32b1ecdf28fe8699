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
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import shlex
import statistics
import sys
import time
from pathlib import Path

import torch

import warpdrr as wd
from bench.environment import machine_description, versions
from warpdrr.similarity import grad_ncc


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


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 200], help="square detector sizes, pixels")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16], help="poses per call")
    parser.add_argument("--rounds", type=int, default=7, help="alternated rounds per variant")
    parser.add_argument("--calls", type=int, default=200, help="timed calls per round")
    parser.add_argument("--out", default=None, help="markdown report to write")
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        sys.exit("bench.step_speed times CUDA graphs: it needs a CUDA GPU")
    if args.rounds < 1 or args.calls < 1:
        sys.exit("--rounds and --calls must be positive")
    device = torch.device("cuda")
    volume = wd.pelvis_phantom(20).to(device)
    paper = wd.Geometry.paper()
    lines = []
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
                lines.append(
                    f"| {size} x {size} | {batch} | {loss_name} | {ms['render()']:.3f} | {ms['GraphedRenderer']:.3f} | "
                    f"{ms['graph_loss']:.3f} | {ms['render()'] / ms['graph_loss']:.2f}x | "
                    f"{ms['GraphedRenderer'] / ms['graph_loss']:.2f}x |"
                )
                print(lines[-1], flush=True)
    report = "\n".join([
        f"## One optimisation step, three ways: {datetime.date.today().isoformat()}",
        "",
        f"- Machine: {machine_description(device)}",
        f"- Versions: {versions()}",
        f"- Command: `python -m bench.step_speed {shlex.join(sys.argv[1:] if argv is None else argv)}`",
        f"- Scene: warpdrr.pelvis_phantom(20); poses `sample_poses(B, 'gao')` (seed 0), target rendered at "
        f"seed 1's; step 1.0018 mm; {args.rounds} alternated rounds of {args.calls} calls, medians.",
        "- graph_loss against render() and autograd (grad_ncc):",
        *checks,
        "",
        "| detector | B | loss | render() + autograd, ms | GraphedRenderer + autograd, ms | graph_loss, ms "
        "| graph_loss vs render() | graph_loss vs GraphedRenderer |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        *lines,
        "",
    ])
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(report)
        print(f"wrote {args.out}")
    else:
        print(report)


if __name__ == "__main__":
    main()
