"""bench.drr_speed: the "how close to the limit" arithmetic (which samples count against which limit),
the back-to-back timing, what the gradient-only row computes, and how held memory is reported."""

import torch

from bench.drr_speed import (
    L1_BANDWIDTH,
    TEXTURE_PEAK_SAMPLES,
    Renderer,
    call_needs_mb,
    describe_held_memory,
    limits_summary,
)


def _row(renderer, mode, rate=1e7):
    return {"renderer": renderer, "size": 10, "batch": 1, "mode": mode, "drr_per_s": rate, "error": None}


def _cells(line):
    return [c.strip() for c in line.strip("|").split("|")]


def test_limits_count_both_marches_of_a_backward_and_texture_samples_only_for_the_texture_forward():
    stats = {"10": {"dense_samples_per_ray": 200.0, "evaluated_samples_per_ray": 50.0, "rays_hitting_support_fraction": 1.0}}
    data = {
        "sample_stats": stats,
        "results": [
            _row("warpdrr", "fwd"),
            _row("warpdrr", "bwd"),
            _row("warpdrr-texture", "fwd"),
            _row("warpdrr-texture", "bwd"),
            _row("warpdrr-noskip", "fwd"),
            _row("nanodrr", "fwd"),  # peers have no row
        ],
    }
    rows = [_cells(line) for line in limits_summary(data).splitlines()[2:]]
    assert [r[0] for r in rows] == ["warpdrr", "warpdrr", "warpdrr-texture", "warpdrr-texture", "warpdrr-noskip"]
    per_march = 50.0 * 100 * 1e7  # evaluated samples per ray * rays * DRR/s
    exact_fwd, exact_bwd, texture_fwd, texture_bwd, dense_fwd = rows
    assert exact_fwd[5] == f"{per_march / 1e9:,.1f} (1)" and exact_fwd[6] == "-"
    assert exact_fwd[7] == f"{per_march * 32 / 1e12:.2f}"
    assert exact_bwd[5] == f"{2 * per_march / 1e9:,.1f} (2)"
    assert exact_bwd[8] == f"{100 * 2 * per_march * 32 / L1_BANDWIDTH:.0f} %"
    # The texture forward's samples go to the texture units; its backward's adjoint march is exact.
    assert texture_fwd[6] == f"{100 * per_march / TEXTURE_PEAK_SAMPLES:.0f} %" and texture_fwd[7] == "0.00"
    assert texture_bwd[7] == f"{per_march * 32 / 1e12:.2f}"
    # Without skipping every sample of the chord is evaluated.
    assert dense_fwd[5] == f"{200.0 * 100 * 1e7 / 1e9:,.1f} (1)"


def test_back_to_back_timing_reports_time_per_call_of_whole_groups():
    import time

    import pytest
    import torch

    from bench.drr_speed import measure, parse_args

    args = parse_args(["--back-to-back", "4", "--warmup", "1", "--repeats", "3", "--min-time", "0"])
    calls = []

    def step():
        calls.append(None)
        time.sleep(0.005)

    m = measure(step, torch.device("cpu"), args)
    assert m.error is None
    assert m.calls == len(calls) - 1 and m.calls % 4 == 0 and m.calls >= 12  # one warm-up call
    assert 0.004 < m.seconds < 0.015  # one call's time, not a group's (>= 0.02 s)
    with pytest.raises(SystemExit):
        parse_args(["--back-to-back", "0"])


def test_graphed_loss_row_gives_the_pose_gradient_of_the_timed_loss():
    """The gradient-only row must compute what the other rows' forward+backward computes:
    d sum(w * I) / d pose, here against autograd through render()."""
    import warpdrr as wd
    from bench.drr_speed import backward_step, make_renderer

    volume = wd.pelvis_phantom(20, shape=24)  # 10.7 mm voxels: a coarse pelvis, quick on one CPU core
    geometry = wd.Geometry.paper(step=4.0).with_detector(12, 10)
    row = make_renderer("warpdrr-graphed-loss", volume, geometry, 32, torch.device("cpu"))
    pose = wd.sample_poses(2, "gao", generator=torch.Generator().manual_seed(60))
    weights = torch.rand((2, geometry.height, geometry.width), generator=torch.Generator().manual_seed(9))
    leaf = pose.clone().requires_grad_(True)
    (wd.render(volume, leaf, geometry) * weights).sum().backward()
    assert leaf.grad.abs().min() > 0  # every pose parameter moves the image
    torch.testing.assert_close(row.gradient(pose, weights), leaf.grad, rtol=1e-5, atol=1e-7)
    assert torch.equal(row(pose), wd.render(volume, pose, geometry))
    backward_step(row, pose, weights)()  # the timed step runs the same gradient


def test_held_memory_adds_a_batchs_parts_and_refuses_to_report_a_negative_size():
    held = {(1, "fwd"): 0.25, (1, "bwd"): 0.5, (16, "fwd"): 2.0, (16, "bwd"): -2.7}  # (batch, warm-up's mode)
    assert describe_held_memory(held) == (
        "0.8 MB at B=1, not measured at B=16 (memory was released elsewhere while it was built)"
    )


def test_a_call_needs_its_peak_plus_what_a_graph_row_holds_or_built():
    plain = Renderer("peer", "", None)
    assert call_needs_mb(plain, 1, "fwd", 3.0) == 3.0
    graphed = Renderer("graphed", "", None, keeps_graphs=True)
    # (batch, warm-up's mode) -> (peak while built, left allocated)
    graphed.built_mb = {(1, "fwd"): (1.5, 0.5), (16, "fwd"): (2.0, 1.0)}
    assert call_needs_mb(graphed, 1, "fwd", 0.25) == 1.5  # the build's peak: the graphs' temporaries
    assert call_needs_mb(graphed, 16, "fwd", 1.5) == 2.5  # its buffers plus the call's own peak
    graphed.built_mb[(1, "bwd")] = (0.75, 0.25)
    assert call_needs_mb(graphed, 1, "bwd", 1.0) == 0.5 + 1.25  # the forward's buffers are needed too
    assert call_needs_mb(graphed, 256, "fwd", 1.0) is None  # not built under measurement
    graphed.built_mb[(16, "bwd")] = (0.5, -0.1)  # memory released elsewhere while it was built
    assert call_needs_mb(graphed, 16, "bwd", 1.0) is None
    assert call_needs_mb(graphed, 1, "fwd", None) is None
