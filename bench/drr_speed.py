"""DRR throughput benchmark: warpdrr against DiffDRR 0.6.1 and nanodrr 0.1.7 on one device, one run.

What it measures, per renderer, detector size (square, pixels) and batch of poses:

* forward: DRRs per second of ``image = renderer(pose)`` under ``torch.no_grad``;
* forward+backward: DRRs per second of ``image = renderer(pose); (image * g).sum().backward()`` with the
  pose (B, 6) requiring grad, i.e. the gradient registration needs (a fixed random ``g`` so that no
  pixel's adjoint is trivially zero);
* peak memory: on CUDA ``torch.cuda.max_memory_allocated`` during the config minus what was allocated
  before it (the scene: volume, rays), reset per config. The renderers allocate their working memory
  through torch (warpdrr's outputs and scratch are torch tensors that Warp wraps with ``wp.from_torch``),
  so the counter sees it; the one exception is the ``warpdrr-texture`` rows' wp.Texture3D, a cached
  volume-sized copy (8 MB at 128^3 float32) that Warp allocates itself, part of the scene like the
  volume. On CPU: "n/a" (RSS cannot be reset per config).
* what a call needs (CUDA, its own table): that peak, plus for the rows that keep CUDA graphs the
  buffers they hold and their graphs' temporaries (:func:`call_needs_mb`), all in allocated bytes, so
  that every row is counted alike; warpdrr's rows are divided by the lower of nanodrr's rows.

The scene is the same for every renderer: the 128^3 float32 bone-only pelvis ``warpdrr.pelvis_phantom(20)``
(2 mm voxels; about 12 % of its 8^3-voxel cells hold bone, as in a bone-masked pelvis CT), the paper's C-arm
(sdd 1020 mm, sid 800 mm, 128 x 128 pixels of 2.176 mm; 200 x 200 covers the same field of view),
the same random poses (``sample_poses(B, "gao")``, seeded), and matched samples per ray: nanodrr takes
``--samples`` samples on each ray's chord through the volume's support, DiffDRR's trilinear renderer gets
the same count on the same per-ray chord (its ``alphamin``/``alphamax`` arguments), and warpdrr's fixed
step (``Geometry.step``) is chosen so that the mean number of samples per ray over the rays that meet the
support equals ``--samples`` (printed as "achieved"). DiffDRR's Siddon renderer visits every voxel
boundary plane (3 (n + 1) - 1 lookups per ray), which is not configurable. The peers get the pose
through ``warpdrr.pose_to_rt`` (torch, differentiable) turned into their own camera matrices; warpdrr's
kernels convert it themselves, per thread (``warpdrr/kernels/pose.py``), part of what they cost.
Before timing, each renderer's identity-pose and random-pose images are compared with warpdrr's
(relative L2 difference) so the comparison is between renderers computing the same image.

The ``-graphed`` warpdrr rows render through ``warpdrr.GraphedRenderer`` (one per batch size, its CUDA
graphs captured by the first call, a warm-up); the buffers it holds between calls are made then and so
are outside the peaks, and the report's renderer notes give their size: what the warm-ups leave
allocated plus the growth of the CUDA graph memory pools, measured the same way for
``nanodrr-bf16-compile``, whose torch.compile graphs are recorded in its warm-ups too. The ``warpdrr-graphed-loss``
row has forward+backward only: the whole step, ``sum(g * I)`` and its pose gradient, is one replay of
``GraphedRenderer.graph_loss`` (render, loss, the loss's backward and the pose adjoint in one CUDA
graph), which returns the gradient instead of accumulating it through autograd's ``.backward()``.

Timing: warm-up calls first (Warp and Triton compile kernels on first launch, torch.compile traces;
``--warmup`` calls, one if a call is slower than ``--min-time``), then repeated calls until ``--min-time``
seconds and ``--repeats`` calls are reached (whichever is later, at most ``--max-repeats``, and no more
calls once ``--max-config-time`` is spent); the median per-call time is reported. CUDA is timed with CUDA events
after ``torch.cuda.synchronize``. By default each timed call ends with a synchronisation, so a call's host
work and GPU work add up (a call's latency); ``--back-to-back N`` times groups of N calls queued one after
another with one synchronisation per group and reports the group's time / N, so the host may run ahead of
the GPU as in a pipeline (throughput). A config that fails (out of memory, an error in a peer) is reported
with its error instead of stopping the run; ``--time-budget`` skips the remaining configs once spent.

Peers run unmodified, through their public classes and two private helpers (``HOW_MEASURED`` names
them). On a machine without torchio (the GPU machine), put a folder made by ``--make-peers DIR`` on
PYTHONPATH: it holds nanodrr, DiffDRR and their pure-Python dependencies copied from this install,
plus a stand-in ``torchio`` module. Both peers import torchio only for file loaders and annotations:
nanodrr's ``Subject`` is built here from tensors, and DiffDRR's ``DRR`` reads exactly four
attributes of its subject (``reorient``, ``volume.affine``, ``density.data``, ``mask``), which
:func:`diffdrr_subject` provides.

    python -m bench.drr_speed --device cpu --sizes 128 --batches 1 4 --out bench/results/drr_speed.md
    python -m bench.drr_speed --device cuda --sizes 128 200 --batches 1 16 256 --out bench/results/drr_speed.md

``--out`` replaces the section of the same configuration (:func:`configuration`) in the results file
and keeps the others (``bench.report``).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import functools
import gc
import json
import os
import shutil
import statistics
import time
import types
from dataclasses import dataclass, field
from pathlib import Path

import torch

from bench import report
from bench.environment import machine_description, versions
from warpdrr import (Geometry, GraphedRenderer, Volume, bridge, pelvis_phantom, pose_to_rt, ray_directions, render,
                     sample_poses)
from warpdrr.outputs import atomic_write_text, check_output

ALL_RENDERERS = (
    "warpdrr",
    "warpdrr-noskip",
    "warpdrr-texture",
    "warpdrr-texture-noskip",
    "warpdrr-graphed",
    "warpdrr-texture-graphed",
    "warpdrr-graphed-loss",
    "nanodrr",
    "nanodrr-bf16-compile",
    "diffdrr-siddon",
    "diffdrr-trilinear",
)
DEFAULT_RENDERERS = ("warpdrr", "warpdrr-noskip", "nanodrr", "diffdrr-siddon", "diffdrr-trilinear")

TITLE = "DRR throughput: warpdrr against nanodrr and DiffDRR"
HOW_MEASURED = """\
Made by `python -m bench.drr_speed` (its module docstring says what is measured and how); one section
per configuration, the newest run of it, each with its machine, versions, date and command. A
section is the script's output, and a "Read by hand" part where one was added.

- What: DRRs per second, forward (`torch.no_grad`) and forward+backward (the pose gradient of
  `sum(w * I)`, `w` a fixed random image), the median per call after warm-up; on CUDA the peak of
  allocated memory above what the scene holds, and what a call needs (graph rows: the buffers and
  graphs they keep between calls included).
- Scene: `warpdrr.pelvis_phantom(20)` (128^3, 2 mm voxels, bone only), the paper's C-arm (sdd 1020 mm,
  sid 800 mm, 128 x 128 pixels of 2.176 mm; 200 x 200 covers the same field of view), poses
  `sample_poses(B, "gao")`, and the same number of samples per ray for every renderer: nanodrr and
  DiffDRR's trilinear renderer take `--samples` samples on each ray's chord through the volume,
  warpdrr's step is chosen to give that many on average. DiffDRR's Siddon renderer visits every voxel
  plane.
- Before timing, every renderer's images and pose gradient are compared with warpdrr's dense march.
- Peers run unmodified (their code as installed): nanodrr's `DRR` on its Triton backend (CUDA) or
  torch backend (CPU), also in its fastest mode (bfloat16 volume + `torch.compile`); DiffDRR's `DRR`
  given the four attributes of a subject it reads. Two of their private helpers are called, for what
  their file loaders would do: nanodrr's `Subject._make_voxel_to_grid` (its subject's grid map) and
  DiffDRR's `_get_alpha_minmax` (each ray's chord through the volume, for per-ray sampling). Where torchio is missing (the GPU machine),
  `python -m bench.drr_speed --make-peers .peers` copies the peers and a torchio stand-in into `.peers/`
  for `PYTHONPATH`.
"""

# Packages copied by --make-peers (pure Python; their site-packages folder names).
PEER_VERSIONS = ("nanodrr", "diffdrr", "triton")
PEER_PACKAGES = ("nanodrr", "roma", "platformdirs", "jaxtyping", "wadler_lindig", "diffdrr", "fastcore", "einops")
TORCHIO_STANDIN = '''"""Stand-in for torchio on machines without it (see bench/drr_speed.py).

nanodrr imports LabelMap and ScalarImage for its file loaders, DiffDRR imports Subject for annotations.
The benchmark builds both peers' subjects from tensors, so none of these is ever instantiated.
"""


class _Missing:
    def __init__(self, *args, **kwargs):
        raise ImportError(f"torchio.{type(self).__name__} is a stand-in: install torchio to load files")


class LabelMap(_Missing):
    pass


class ScalarImage(_Missing):
    pass


class Subject(_Missing):
    pass
'''


# ----------------------------------------------------------------------------------------------- scene


def support_chords(volume: Volume, pose: torch.Tensor, geometry: Geometry) -> tuple[torch.Tensor, torch.Tensor]:
    """Distances (mm from the source) where each ray enters and leaves the volume's support, (B, H, W).

    The same slab test as the kernels and ``render_reference`` (support = voxel box grown by one voxel);
    near > far where a ray misses. Float64 so the counts below are exact.
    """
    dtype = torch.float64
    grid = torch.tensor(volume.shape[::-1], dtype=dtype)
    spacing = torch.tensor(volume.spacing[::-1], dtype=dtype)
    centre = (grid - 1) / 2
    rotations, translations = pose_to_rt(pose.detach().cpu().to(dtype))
    directions = ray_directions(geometry, dtype)  # (H, W, 3)
    source = torch.tensor([0.0, 0.0, -geometry.sid], dtype=dtype)
    u0 = torch.einsum("bji,bj->bi", rotations, source - translations) / spacing + centre  # R^T (s - t)
    du = torch.einsum("hwj,bji->bhwi", directions, rotations) / spacing
    safe = torch.where(du.abs() > 1e-12, du, torch.full_like(du, 1e-12))
    s0 = (-1 - u0[:, None, None]) / safe
    s1 = (grid - u0[:, None, None]) / safe
    return torch.minimum(s0, s1).amax(-1), torch.maximum(s0, s1).amin(-1)


def warp_samples_per_ray(volume: Volume, pose: torch.Tensor, geometry: Geometry) -> torch.Tensor:
    """Exact number of samples warpdrr's dense march takes on each ray (B, H, W) (the kernels' lattice)."""
    near, far = support_chords(volume, pose, geometry)
    first = torch.ceil(near / geometry.step - 0.5)
    last = torch.floor(far / geometry.step - 0.5)
    return (last - first + 1).clamp_min(0)


def matched_step(volume: Volume, pose: torch.Tensor, geometry: Geometry, samples: int) -> float:
    """warpdrr step (mm) giving ``samples`` samples per ray on average over rays that meet the support."""
    near, far = support_chords(volume, pose, geometry)
    hit = far > near
    return float((far - near)[hit].mean()) / samples


def skip_statistics(volume: Volume, pose: torch.Tensor, geometry: Geometry, cell: int) -> dict:
    """What empty-space skipping saves on these rays, simulated in torch (float64) with the kernels'
    rules (``kernels.raymarch.cell_segment``): a probe at each cell a ray enters; an occupied cell's
    samples are evaluated, an empty cell's probe leaps to the exit of the cube of empty cells around
    it that ``warpdrr.bridge.empty_space`` vouches for.

    Returns the mean dense samples per hit ray, the mean samples warpdrr evaluates in occupied cells,
    and the mean numbers of probes of empty and of occupied cells, per hit ray.
    """
    dense = warp_samples_per_ray(volume, pose, geometry)
    near, far = support_chords(volume, pose, geometry)
    hit = far > near
    occupancy = bridge.occupied_cells(volume.values, cell).cpu()
    distance = bridge.empty_space(volume.values, cell).cpu().long().reshape(-1)
    rotations, translations = pose_to_rt(pose.detach().cpu().to(torch.float64))
    grid = torch.tensor(volume.shape[::-1], dtype=torch.float64)
    spacing = torch.tensor(volume.spacing[::-1], dtype=torch.float64)
    centre = (grid - 1) / 2
    directions = ray_directions(geometry, torch.float64).reshape(-1, 3)
    source = torch.tensor([0.0, 0.0, -geometry.sid], dtype=torch.float64)
    cells_xyz = torch.tensor(occupancy.shape[::-1])
    step = geometry.step
    evaluated, probes, occupied_probes = [], [], []
    for b in range(pose.shape[0]):
        u0 = rotations[b].T @ (source - translations[b]) / spacing + centre
        du = directions @ rotations[b] / spacing
        k = torch.ceil(near[b].reshape(-1) / step - 0.5)
        k_end = k + dense[b].reshape(-1).to(torch.float64)
        counts = [torch.zeros_like(k) for _ in range(3)]  # evaluated, empty probes, occupied probes
        active = k < k_end
        while bool(active.any()):
            u = u0 + ((k + 0.5) * step)[:, None] * du
            c = torch.floor((u + 1) / cell)
            index = torch.minimum(c.clamp_min(0).long(), cells_xyz - 1)
            d = distance[(index[:, 2] * occupancy.shape[1] + index[:, 1]) * occupancy.shape[2] + index[:, 0]]
            reach = (d.clamp_min(1) - 1).to(torch.float64)[:, None]
            bound = torch.where(du > 0, (c + 1 + reach) * cell - 1, (c - reach) * cell - 1)
            s_exit = torch.where(du.abs() > 1e-12, (bound - u0) / du, torch.inf).min(1).values
            k_next = torch.maximum(k + 1, torch.minimum(torch.ceil(s_exit / step - 0.5), k_end))
            occupied = active & (d == 0)
            counts[0] += torch.where(occupied, k_next - k, 0)
            counts[1] += (active & (d > 0)).double()
            counts[2] += occupied.double()
            k = torch.where(active, k_next, k)
            active = k < k_end
        for total, count in zip((evaluated, probes, occupied_probes), counts):
            total.append(count)
    hit_flat = hit.reshape(pose.shape[0], -1)
    evaluated, probes, occupied_probes = (torch.stack(t)[hit_flat] for t in (evaluated, probes, occupied_probes))
    return {
        "dense_samples_per_ray": float(dense[hit].double().mean()),
        "evaluated_samples_per_ray": float(evaluated.mean()),
        "empty_cell_probes_per_ray": float(probes.mean()),
        "occupied_cell_probes_per_ray": float(occupied_probes.mean()),
        "occupied_cells_fraction": float(occupancy.double().mean()),
        "rays_hitting_support_fraction": float(hit.double().mean()),
    }


def camera_to_volume(pose: torch.Tensor, sid: float, flip_xy: bool = False) -> torch.Tensor:
    """(B, 4, 4) map from a peer's camera frame (source at its origin, beam +z) to warpdrr's volume frame.

    warpdrr: p_cam = R p_vol + t with the source at (0, 0, -sid), so a point c of a source-centred camera
    frame is p_vol = R^T (c - (0, 0, sid) - t). DiffDRR's detector (with reverse_x_axis, its radiological
    default) runs x and y the other way round than ours: flip_xy composes the 180 degree turn about z.
    Differentiable in ``pose`` through warpdrr.pose_to_rt, in the pose's dtype: the peers' backward
    passes are timed through it (``warpdrr.interchange``'s converters are float64 and detached).
    """
    rotations, translations = pose_to_rt(pose)
    rt = rotations.transpose(-1, -2)
    shift = translations + torch.tensor([0.0, 0.0, sid], dtype=pose.dtype, device=pose.device)
    linear = rt
    if flip_xy:
        linear = rt * torch.tensor([-1.0, -1.0, 1.0], dtype=pose.dtype, device=pose.device)  # rt @ diag(-1,-1,1)
    top = torch.cat([linear, -(rt @ shift[..., None])], -1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=pose.dtype, device=pose.device).expand(pose.shape[0], 1, 4)
    return torch.cat([top, bottom], -2)


def voxel_to_volume_affine(volume: Volume) -> torch.Tensor:
    """(4, 4) float64: voxel index (x = axis 2, y = axis 1, z = axis 0) -> warpdrr volume frame (mm)."""
    spacing = torch.tensor(volume.spacing[::-1], dtype=torch.float64)
    centre = (torch.tensor(volume.shape[::-1], dtype=torch.float64) - 1) / 2
    affine = torch.eye(4, dtype=torch.float64)
    affine[:3, :3] = torch.diag(spacing)
    affine[:3, 3] = -centre * spacing
    return affine


def diffdrr_subject(volume: Volume) -> types.SimpleNamespace:
    """The four attributes DiffDRR 0.6.1's ``DRR.__init__`` reads from a torchio Subject.

    DiffDRR indexes its density as density[i, j, k] with (i, j, k) = voxel (x, y, z) and maps indices to
    world mm with ``volume.affine``; ``reorient`` (identity here) is composed with every pose.
    """
    return types.SimpleNamespace(
        reorient=torch.eye(4),
        volume=types.SimpleNamespace(affine=voxel_to_volume_affine(volume).numpy()),
        density=types.SimpleNamespace(data=volume.values.detach().permute(2, 1, 0).contiguous()),
        mask=None,
    )


# ------------------------------------------------------------------------------------------- renderers


class Unavailable(Exception):
    """A renderer cannot run here (peer not importable, wrong device); the reason goes in the report."""


@dataclass
class Renderer:
    name: str
    note: str
    fn: object  # pose (B, 6) -> image (B, H, W)
    # Rows that keep CUDA graphs (and buffers) between calls, made in their warm-ups: what the
    # warm-ups leave held is measured and reported in the row's note (held_memory).
    keeps_graphs: bool = False
    held_mb: dict = field(default_factory=dict)  # (batch, mode) -> MB left held by that warm-up
    # (batch, mode) -> (peak MB allocated during that warm-up, MB it left allocated): see call_needs_mb.
    built_mb: dict = field(default_factory=dict)
    # (pose (B, 6), weights (B, H, W)) -> d sum(w * I) / d pose, for renderers that give the gradient
    # themselves rather than through autograd; they have no forward rows.
    gradient: object = None

    def __call__(self, pose: torch.Tensor) -> torch.Tensor:
        return self.fn(pose)


def make_renderer(name: str, volume: Volume, geometry: Geometry, samples: int, device: torch.device,
                  cell: int = bridge.DEFAULT_CELL) -> Renderer:
    """Build renderer ``name`` for this scene (``cell``: warpdrr's empty-space cell size, voxels), or
    raise :class:`Unavailable` with the reason."""
    if name.startswith("warpdrr"):
        skip = not name.endswith("-noskip")
        options = {"skip_empty": skip}
        if skip and cell != bridge.DEFAULT_CELL:
            options["cell"] = cell
        if "-texture" in name:
            # Forward through a wp.Texture3D (hardware trilinear filter on CUDA); backward stays exact.
            options["sampler"] = "texture"
        described = ", ".join(f"{k}={v!r}" for k, v in options.items())
        if name.endswith("-graphed-loss"):
            return graphed_loss_renderer(name, volume, geometry, device, options, described)
        if not name.endswith("-graphed"):
            return Renderer(
                name,
                f"warpdrr.render(backend='warp', {described}), step {geometry.step:.4f} mm",
                lambda pose: render(volume, pose, geometry, **options),
            )
        held_note = (
            ". The buffers and graphs it holds between calls are made in the warm-up, so they are not in "
            "its peaks below (nor is torch.compile's graph pool in nanodrr-bf16-compile's); its "
            "tensors and its graphs' private memory pool hold"
            if device.type == "cuda" else ""
        )
        renderer = Renderer(
            name,
            f"warpdrr.GraphedRenderer(volume, geometry, B, {described}) (CUDA graphs of the same kernels, built "
            f"per batch size in the warm-up), step {geometry.step:.4f} mm" + held_note,
            None,
            keeps_graphs=True,
        )
        of_batch = graphed_renderers(volume, geometry, options)
        renderer.fn = lambda pose: of_batch(pose.shape[0])(pose)
        return renderer
    if name.startswith("nanodrr"):
        try:
            from nanodrr.data import Subject
            from nanodrr.drr import DRR as NanoDRR
        except Exception as error:  # noqa: BLE001  # any import failure is reported, not raised
            raise Unavailable(
                f"nanodrr not importable ({type(error).__name__}: {error}); without torchio, put a folder "
                "made by --make-peers on PYTHONPATH"
            ) from None
        fast = device.type == "cuda"
        half = name == "nanodrr-bf16-compile"
        if half and not fast:
            raise Unavailable("bf16 + torch.compile mode is for the Triton backend (CUDA only)")
        values = volume.values.detach().to(torch.bfloat16 if half else torch.float32)
        affine = voxel_to_volume_affine(volume)
        subject = Subject(
            values[None, None].contiguous(),
            torch.zeros((1, 1, 1, 1, 1), device=device),  # single class: the label is never read
            affine.float(),
            affine.inverse().float(),
            Subject._make_voxel_to_grid(values[None, None].shape),
            torch.zeros(3),
            max_label=0,
            convert_to_mu=False,
        ).to(device)
        drr = NanoDRR.from_carm_intrinsics(
            geometry.sdd,
            geometry.pixel_size,
            geometry.pixel_size,
            0.0,
            0.0,
            geometry.height,
            geometry.width,
            dtype=torch.float32,
            device=device,
        )
        backend = "triton" if fast else "torch"

        def nano(pose):
            image = drr(subject, camera_to_volume(pose, geometry.sid), n_samples=samples, backend=backend)
            return image[:, 0].float()

        note = f"nanodrr.DRR, backend '{backend}', n_samples={samples}"
        if half:
            import torch._dynamo as dynamo  # a bare "import torch._dynamo" would make torch local here

            # Each image size, batch and grad mode is a new graph of this one function: dynamo's default
            # limit of 8 ended the sweep half-way (FailOnRecompileLimitHit under fullgraph=True).
            dynamo.config.recompile_limit = max(dynamo.config.recompile_limit, 64)
            nano = torch.compile(nano, mode="reduce-overhead", fullgraph=True)
            note += ", bfloat16 volume, torch.compile(mode='reduce-overhead', fullgraph=True) (its README's fastest)"
        if half and fast:
            note += (
                ". Its CUDA graphs are recorded in the warm-up, so they are not in its peaks below; what the "
                "warm-ups leave held (tensors, and the growth of torch's CUDA graph memory pool) is"
            )
        return Renderer(name, note, nano, keeps_graphs=half and fast)
    if name.startswith("diffdrr"):
        try:
            from diffdrr.drr import DRR
            from diffdrr.renderers import _get_alpha_minmax
        except Exception as error:  # noqa: BLE001
            raise Unavailable(
                f"diffdrr not importable ({type(error).__name__}: {error}); without torchio, put a folder "
                "made by --make-peers on PYTHONPATH"
            ) from None
        from diffdrr.pose import RigidTransform

        kind = name.split("-", 1)[1]
        drr = DRR(
            diffdrr_subject(volume),
            sdd=geometry.sdd,
            height=geometry.height,
            width=geometry.width,
            delx=geometry.pixel_size,
            renderer=kind,
        ).to(device)
        if kind == "siddon":
            return Renderer(
                name,
                "diffdrr.DRR(renderer='siddon') (exact voxel intersections, nearest lookup)",
                lambda pose: drr(RigidTransform(camera_to_volume(pose, geometry.sid, flip_xy=True)))[:, 0],
            )

        def trilinear(pose):
            transform = RigidTransform(camera_to_volume(pose, geometry.sid, flip_xy=True))
            # Per-ray chords (DiffDRR's own helper) so every ray gets n_points samples inside the volume,
            # as nanodrr and warpdrr do; its default spreads them over the batch's widest chord instead.
            source, target = drr.detector(transform, None)
            alphamin, alphamax = _get_alpha_minmax(
                drr.affine_inverse(source),
                drr.affine_inverse(target),
                drr.renderer.dims(drr.density),
                drr.renderer.voxel_shift,
                drr.renderer.eps,
            )
            return drr(transform, n_points=samples, alphamin=alphamin, alphamax=alphamax)[:, 0]

        return Renderer(
            name,
            f"diffdrr.DRR(renderer='trilinear'), n_points={samples} on each ray's chord (alphamin/alphamax)",
            trilinear,
        )
    raise ValueError(f"unknown renderer {name!r}: choose from {', '.join(ALL_RENDERERS)}")


@contextlib.contextmanager
def held_memory(renderer: Renderer, batch: int, device: torch.device, part: str):
    """Record as ``renderer.held_mb[(batch, part)]`` the CUDA memory that the block leaves held:
    the tensors it leaves allocated outside CUDA graph memory pools, plus the growth of those pools
    (a graph's pool stays reserved for the graph, though its temporaries are free inside it; this
    covers GraphedRenderer's graphs and torch.compile's CUDA graph pool alike). Garbage is collected
    first, so that what other objects release during the block does not count against it; if
    something still does, the difference is negative and the report says the size was not measured.

    Also records as ``renderer.built_mb[(batch, part)]`` the peak of allocated memory during the block
    and what it leaves allocated, above what was allocated before it (see :func:`call_needs_mb`)."""
    if device.type != "cuda":
        yield
        return
    gc.collect()
    torch.cuda.synchronize(device)
    pools_before = graph_pools(device)
    allocated_before = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    yield
    torch.cuda.synchronize(device)
    pools_after = graph_pools(device)
    reserved_growth = sum(r for r, _ in pools_after.values()) - sum(r for r, _ in pools_before.values())
    allocated_in_pools = sum(a for _, a in pools_after.values()) - sum(a for _, a in pools_before.values())
    allocated_growth = torch.cuda.memory_allocated(device) - allocated_before
    renderer.held_mb[(batch, part)] = (allocated_growth - allocated_in_pools + reserved_growth) / 2**20
    peak = torch.cuda.max_memory_allocated(device) - allocated_before
    renderer.built_mb[(batch, part)] = (peak / 2**20, allocated_growth / 2**20)


def call_needs_mb(renderer: Renderer, batch: int, part: str, peak_mb: float | None) -> float | None:
    """MB of CUDA memory a call of this config needs, counted in allocated bytes as ``peak_mb`` (the
    call's peak above what was allocated before it) is. A row that keeps graphs also needs what its
    warm-ups at this batch left allocated (buffers, graph outputs) and its graphs' temporaries, which
    stay theirs in their pools though freed there: the parts measured before ``part`` add what they
    left, and ``part``'s own warm-up adds the larger of what it left plus ``peak_mb`` and its peak
    while it ran (its eager warm-ups allocate what its graphs' temporaries are). None where not
    measured (no peak, or a warm-up during which memory was released elsewhere)."""
    if peak_mb is None or not renderer.keeps_graphs:
        return peak_mb
    parts = {p: mb for (b, p), mb in renderer.built_mb.items() if b == batch}
    if part not in parts or min(left for _, left in parts.values()) < 0:
        return None
    built_peak, left = parts[part]
    earlier = sum(left for p, (_, left) in parts.items() if p != part)
    return earlier + max(built_peak, left + peak_mb)


def graph_pools(device: torch.device) -> dict:
    """CUDA graph memory pool id -> (bytes reserved, bytes allocated) on ``device``; the
    allocator's default pool (id (0, 0)) is left out."""
    index = device.index if device.index is not None else torch.cuda.current_device()
    pools: dict = {}
    for segment in torch.cuda.memory_snapshot():
        pool = tuple(segment["segment_pool_id"])
        if segment["device"] != index or pool == (0, 0):
            continue
        reserved, allocated = pools.get(pool, (0, 0))
        pools[pool] = (reserved + segment["total_size"], allocated + segment["allocated_size"])
    return pools


def describe_held_memory(held_mb: dict) -> str:
    """'0.3 MB at B=1, ...' from ``Renderer.held_mb``, the parts of each batch added up."""
    described = []
    for batch in sorted({b for b, _ in held_mb}):
        parts = [mb for (b, _), mb in held_mb.items() if b == batch]
        if min(parts) < 0:
            described.append(f"not measured at B={batch} (memory was released elsewhere while it was built)")
        else:
            described.append(f"{sum(parts):.1f} MB at B={batch}")
    return ", ".join(described)


def graphed_renderers(volume, geometry, options):
    """batch -> the row's GraphedRenderer of that batch size, built (graphs captured) by the first call
    of that size, a warm-up, so that held_memory counts it."""
    built: dict = {}

    def of_batch(batch: int) -> GraphedRenderer:
        if batch not in built:
            built[batch] = GraphedRenderer(volume, geometry, batch, **options)
        return built[batch]

    return of_batch


def graphed_loss_renderer(name, volume, geometry, device, options, described) -> Renderer:
    """The ``-graphed-loss`` row: the benchmark's whole forward+backward step, ``sum(w * I)`` and its
    pose gradient, as one replay of ``GraphedRenderer.graph_loss`` (built per batch size, and per
    ``w``, in the warm-up)."""
    steps: dict = {}  # batch -> (weights, GraphedLoss)
    renderer = Renderer(
        name,
        f"warpdrr.GraphedRenderer(volume, geometry, B, {described}).graph_loss(lambda image: (image * w).sum()): "
        "forward+backward only, the ray march, the loss, its backward and the pose adjoint in one CUDA graph "
        "(torch's whole-network capture), the pose gradient returned rather than accumulated by autograd; "
        f"step {geometry.step:.4f} mm"
        + (". Built per batch size in the warm-up; its renderer's tensors and the private memory pools of its graphs and of the loss graph hold"
           if device.type == "cuda" else ""),
        None,
        keeps_graphs=True,
    )

    of_batch = graphed_renderers(volume, geometry, options)

    def gradient(pose, weights):
        batch = pose.shape[0]
        if batch in steps and steps[batch][0] is not weights:
            del steps[batch]  # releases the step of other weights before its replacement is built
        if batch not in steps:
            steps[batch] = (weights, of_batch(batch).graph_loss(lambda image: (image * weights).sum()))
        return steps[batch][1](pose)[1]

    renderer.fn = lambda pose: of_batch(pose.shape[0])(pose)  # for the agreement check's images only
    renderer.gradient = gradient
    return renderer


# ---------------------------------------------------------------------------------------------- timing


def cuda_call_seconds(step, calls: int = 1) -> float:
    """Seconds per ``step()`` of ``calls`` steps queued back to back on the current CUDA stream,
    between two CUDA events."""
    begin, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    begin.record()
    for _ in range(calls):
        step()
    end.record()
    end.synchronize()
    return begin.elapsed_time(end) / 1e3 / calls


@dataclass
class Measurement:
    seconds: float | None = None  # median per call
    calls: int = 0
    peak_mb: float | None = None
    error: str | None = None
    extra: dict = field(default_factory=dict)


def measure(step, device: torch.device, args, warm_up_held=contextlib.nullcontext) -> Measurement:
    """Median seconds per ``step()`` after warm-up, and peak extra CUDA memory (MB) after it.
    ``warm_up_held()`` is the context the warm-up runs in (held_memory for rows that keep graphs)."""
    result = Measurement()
    try:
        with warm_up_held():
            for _ in range(args.warmup):
                begin = time.perf_counter()
                step()
                bridge.synchronize(device)
                if time.perf_counter() - begin > args.min_time:
                    break  # slow configs: one warm-up call has compiled everything there is to compile
        if device.type == "cuda":
            torch.cuda.empty_cache()
            base = torch.cuda.memory_allocated(device)
            torch.cuda.reset_peak_memory_stats(device)
        times = []
        started = time.perf_counter()
        while len(times) < args.max_repeats and (
            len(times) < args.repeats or time.perf_counter() - started < args.min_time
        ):
            if times and time.perf_counter() - started > args.max_config_time:
                break  # a slow peer config: fewer calls rather than minutes on one cell
            group = args.back_to_back
            if device.type == "cuda":
                times.append(cuda_call_seconds(step, group))
            else:
                begin = time.perf_counter()
                for _ in range(group):
                    step()
                times.append((time.perf_counter() - begin) / group)
        result.seconds = statistics.median(times)
        result.extra["fastest_s"] = min(times)
        result.calls = len(times) * args.back_to_back
        if device.type == "cuda":
            result.peak_mb = (torch.cuda.max_memory_allocated(device) - base) / 2**20
    except torch.cuda.OutOfMemoryError:
        result.error = "out of memory"
    except Exception as error:  # noqa: BLE001  # a failing peer config is reported, the run goes on
        result.error = f"{type(error).__name__}: {str(error).splitlines()[0][:120] if str(error) else ''}"
    finally:
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return result


def forward_step(renderer: Renderer, pose: torch.Tensor):
    def step():
        with torch.no_grad():
            renderer(pose)

    return step


def backward_step(renderer: Renderer, pose: torch.Tensor, weights: torch.Tensor):
    leaf = pose.detach().clone().requires_grad_(True)
    if renderer.gradient is not None:
        return lambda: renderer.gradient(leaf, weights)

    def step():
        image = renderer(leaf)
        (image.float() * weights).sum().backward()
        leaf.grad = None

    return step


# --------------------------------------------------------------------------------------------- report


def rate(m: Measurement, batch: int) -> float | None:
    return batch / m.seconds if m.seconds else None


def fmt_rate(m: Measurement | None, batch: int) -> str:
    if m is None:
        return "-"
    if m.error:
        return m.error
    return f"{rate(m, batch):,.1f}" if rate(m, batch) < 100 else f"{rate(m, batch):,.0f}"


def fmt_mb(m: Measurement | None) -> str:
    if m is None or m.error or m.peak_mb is None:
        return "n/a"
    return f"{m.peak_mb:,.0f}"


def heading(args) -> str:
    """The report section's heading: device, detectors and batches of the run."""
    sizes = " and ".join(f"{s} x {s}" for s in args.sizes)
    timing = f", {args.back_to_back} calls back to back" if args.back_to_back > 1 else ""
    return (f"{'GPU' if args.device == 'cuda' else 'CPU'}, {sizes}, batches {', '.join(map(str, args.batches))}"
            f"{timing}: {', '.join(args.renderers)}")


def report_lines(args, results, notes, agreement, scene, stats, unavailable, device) -> list[str]:
    """The run's section below its header: scene, renderers, agreement, the DRR/s, ratio and memory
    tables."""
    lines = [
        "- Timing: "
        + ("each call timed alone, synchronised after it (host and GPU time add up)." if args.back_to_back == 1
           else f"groups of {args.back_to_back} calls queued back to back, one synchronisation per group "
                "(the host may run ahead of the GPU); per-call time = group time / "
                f"{args.back_to_back}."),
        f"- Scene: {scene}; poses `sample_poses(B, 'gao')` (seed {args.seed}); sdd {args.sdd:g} mm, sid "
        f"{args.sid:g} mm, 128 x 128 pixels of 2.176 mm at 128 (other sizes cover the same field of view).",
        f"- Samples per ray: {args.samples} requested; warpdrr's step and the statistics below are taken over "
        "the rays of the identity pose and the first 7 benchmark poses.",
    ]
    for size, st in stats.items():
        lines.append(
            f"  - {size} x {size}: warpdrr step {st['step']:.4f} mm gives {st['dense_samples_per_ray']:.1f} "
            f"samples per ray on average over the {100 * st['rays_hitting_support_fraction']:.0f} % of rays "
            f"that meet the volume; with empty-space skipping (cells of {st['cell']} voxels, "
            f"{100 * st['occupied_cells_fraction']:.0f} % occupied) it evaluates "
            f"{st['evaluated_samples_per_ray']:.1f} of them with {st['empty_cell_probes_per_ray']:.1f} "
            f"empty-cell and {st['occupied_cell_probes_per_ray']:.1f} occupied-cell probes per ray "
            "(one per occupied cell entered; an empty cell's probe leaps over the empty cells around it)."
        )
    lines += ["", "Renderers:", ""]
    for name, note in notes.items():
        lines.append(f"- `{name}`: {note}")
    for name, reason in unavailable.items():
        lines.append(f"- `{name}`: not run: {reason}")
    lines += [
        "",
        f"Agreement with warpdrr's dense march (`render(..., skip_empty=False)`) before timing, at "
        f"{args.sizes[0]} x {args.sizes[0]}: relative L2 image difference ||I - I_warpdrr|| / ||I_warpdrr||; "
        "offset of the image centroid of an off-centre 5^3-voxel marker (a flipped or rescaled frame would move "
        "it by tens of pixels); cosine between the pose gradients (rx, ry, rz, tx, ty, tz) of sum(w * I), w a "
        "fixed random image:",
        "",
    ]
    for name, text in agreement.items():
        lines.append(f"- `{name}`: {text}")
    names = [n for n in args.renderers if n in notes]
    configs = [(size, batch) for size in args.sizes for batch in args.batches]
    columns = [f"{s}x{s} B={b}" for s, b in configs]
    for mode, label in (("fwd", "forward"), ("bwd", "forward+backward (pose gradient)")):
        rows = []
        for name in names:
            cells = []
            for size, batch in configs:
                m = results.get((name, size, batch, mode))
                cell = fmt_rate(m, batch)
                if m is not None and not m.error and device.type == "cuda":
                    cell += f" ({fmt_mb(m)})"
                cells.append(cell)
            rows.append([name, *cells])
        lines += ["", f"### {label}: DRRs per second (peak extra memory, MB)", "",
                  *report.table(["renderer", *columns], rows)]
    peers = [n for n in names if not n.startswith("warpdrr")]
    if "warpdrr" in names and peers:
        nano = [n for n in peers if n.startswith("nanodrr")]
        groups = [(p, [p]) for p in peers] + ([("nanodrr best", nano)] if len(nano) > 1 else [])
        rows = []
        for ours in [n for n in names if n.startswith("warpdrr")]:
            for label, group in groups:
                for mode in ("fwd", "bwd"):
                    cells = []
                    for size, batch in configs:
                        mine = results.get((ours, size, batch, mode))
                        theirs = [results.get((p, size, batch, mode)) for p in group]
                        theirs = [rate(t, batch) for t in theirs if t is not None and not t.error]
                        cells.append("-" if mine is None or mine.error or not theirs
                                     else f"{rate(mine, batch) / max(theirs):.1f}x")
                    tag = "" if ours == "warpdrr" else f" ({ours})"
                    rows.append([f"{label}{tag}", mode, *cells])
        lines += ["", "### Ratios: warpdrr's DRR/s divided by each peer's (same config; rows without a tag are "
                  "`warpdrr`, skip_empty=True)", "", *report.table(["peer", "mode", *columns], rows)]
    if device.type == "cuda":
        lines += memory_section(args, results, names)
    return lines


def memory_section(args, results, names) -> list[str]:
    """The report's table of what a call needs (:func:`call_needs_mb`), and warpdrr's rows against the
    lower of nanodrr's rows."""
    configs = [(size, batch) for size in args.sizes for batch in args.batches]
    columns = ["renderer"] + [f"{s}x{s} B={b}" for s, b in configs]

    def needs(name, size, batch, mode):
        m = results.get((name, size, batch, mode))
        return None if m is None or m.error else m.extra.get("needs_mb")

    def mb(value):
        return "-" if value is None else f"{value:.2f}" if value < 10 else f"{value:.0f}"

    lines = [
        "", "### Memory a call needs, MB (forward / forward+backward)", "",
        "A call's peak of allocated memory above what was allocated before it; for the rows that keep "
        "graphs, plus the buffers they hold and their graphs' temporaries (`call_needs_mb`). Allocated "
        "bytes, as torch counts them, for every row: the allocator's rounding of its segments (2 MB, or "
        "20 MB for tensors of 1-10 MB) is in none of them. What the graph pools reserve, rounding "
        "included, is in the renderer notes.", "",
        *report.table(columns, ([name] + [" / ".join(mb(needs(name, s, b, mode)) for mode in ("fwd", "bwd"))
                                          for s, b in configs] for name in names)),
    ]
    nano = [n for n in names if n.startswith("nanodrr")]
    ours = [n for n in names if n.startswith("warpdrr")]
    if not (nano and ours):
        return lines
    lines += [
        "", "warpdrr's memory divided by the lower of nanodrr's rows' (same config, forward / "
        "forward+backward; at most 1: no more than nanodrr):", "",
    ]

    def against_nanodrr(name, size, batch, mode):
        mine = needs(name, size, batch, mode)
        theirs = [v for v in (needs(n, size, batch, mode) for n in nano) if v is not None and v > 0]
        return "-" if mine is None or not theirs else f"{mine / min(theirs):.2f}"

    rows = [[name] + [" / ".join(against_nanodrr(name, s, b, mode) for mode in ("fwd", "bwd")) for s, b in configs]
            for name in ours]
    return lines + report.table(columns, rows)


# Reference limits of a GH100 chip (H100 SXM and H200 alike): its texture units filter about 500 G
# trilinear samples/s, and its L1 caches deliver 132 SMs x 128 B/clock x 1.98 GHz, about 33 TB/s.
TEXTURE_PEAK_SAMPLES = 500e9
L1_BANDWIDTH = 132 * 128 * 1.98e9


def memory_bandwidth(device_name: str) -> tuple[float, str]:
    """(bytes/s, what it is) of the card's memory: the H200's HBM3e or the H100 SXM's HBM3."""
    if "H200" in device_name:
        return 4.8e12, "HBM3e (H200)"
    if "H100" in device_name:
        return 3.35e12, "HBM3 (H100 SXM)"
    return 3.35e12, f"(an H100's HBM3, assumed: {device_name} is not in bench.drr_speed's table)"


def limits_summary(data: dict, texture_peak: float = TEXTURE_PEAK_SAMPLES, l1_bandwidth: float = L1_BANDWIDTH) -> str:
    """How close warpdrr's measured throughput is to the chip's sampling limits.

    Samples are the ones warpdrr interpolates (with skipping, those in occupied cells; the dense
    equivalent is what a march without skipping would need for the same DRR/s). Forward+backward
    marches every ray twice: the forward (texture or exact) and the pose adjoint (always exact).
    Texture samples are set against the texture units' peak; exact samples each load 8 float32
    corners (32 B), set against the L1 bandwidth: the 8 MB volume stays in the 50 MB L2 and a warp's
    neighbouring rays share cache lines, so memory (HBM) is not the limit, and 32 B per sample is an
    upper bound on the traffic.
    """
    columns = ["renderer", "config", "mode", "DRR/s", "dense-equiv. G samples/s", "evaluated G samples/s (marches)",
               "texture samples, % of peak", "exact samples: TB/s at 32 B", "% of L1 bandwidth"]
    rows = []
    for row in data["results"]:
        if not row["renderer"].startswith("warpdrr") or row.get("error") or not row.get("drr_per_s"):
            continue
        st = data["sample_stats"][str(row["size"])]
        rays = row["size"] ** 2 * st["rays_hitting_support_fraction"]
        marches = 2 if row["mode"] == "bwd" else 1
        dense = st["dense_samples_per_ray"] * rays * row["drr_per_s"] * marches
        skip = not row["renderer"].endswith("-noskip")
        per_march = (st["evaluated_samples_per_ray"] if skip else st["dense_samples_per_ray"]) * rays * row["drr_per_s"]
        texture_samples = per_march if "-texture" in row["renderer"] else 0.0
        exact_samples = per_march * marches - texture_samples
        texture_text = f"{100 * texture_samples / texture_peak:.0f} %" if texture_samples else "-"
        rows.append([
            row["renderer"], f"{row['size']}x{row['size']} B={row['batch']}", row["mode"], f"{row['drr_per_s']:,.0f}",
            f"{dense / 1e9:,.1f}", f"{per_march * marches / 1e9:,.1f} ({marches})", texture_text,
            f"{exact_samples * 32 / 1e12:.2f}", f"{100 * exact_samples * 32 / l1_bandwidth:.0f} %",
        ])
    return "\n".join(report.table(columns, rows))


def limits_section(data: dict, device_name: str) -> list[str]:
    """The "How close to the limit" part of a CUDA run's section."""
    bandwidth, memory = memory_bandwidth(device_name)
    return ["", "### How close to the limit (warpdrr rows)", "", limits_summary(data), "", (
        f"Reference limits: about {TEXTURE_PEAK_SAMPLES / 1e9:.0f} G trilinear texture samples/s (the texture "
        f"units of a GH100 chip, H100 or H200) and about {L1_BANDWIDTH / 1e12:.0f} TB/s of L1 bandwidth (132 SMs "
        "x 128 B per clock at 1.98 GHz). Forward+backward counts two marches per ray, the forward and the "
        "(exact) pose adjoint. The 8 MB volume stays in the 50 MB L2, so the card's "
        f"{bandwidth / 1e12:.2f} TB/s {memory} is not what bounds a march; 32 B per exact sample (8 float32 "
        "corner loads) is an upper bound on its cache traffic, since a warp's neighbouring rays share lines."
    )]


def marker_volume(volume: Volume) -> Volume:
    """Zeros with one bright 5^3-voxel block off-centre on all three axes: its image locates the projection
    of a known point, so a flipped or rescaled peer frame shows up as a centroid offset."""
    values = torch.zeros_like(volume.values)
    d, h, w = volume.shape
    values[d // 2 - 20 : d // 2 - 15, h // 4 : h // 4 + 5, 3 * w // 4 : 3 * w // 4 + 5] = 0.05
    return Volume(values, volume.spacing)


def image_centroid(image: torch.Tensor) -> torch.Tensor:
    """(B, 2) intensity-weighted (row, column) centroid of (B, H, W) images, pixels."""
    rows = torch.arange(image.shape[1], dtype=image.dtype, device=image.device)
    cols = torch.arange(image.shape[2], dtype=image.dtype, device=image.device)
    mass = image.sum((1, 2))
    return torch.stack([(image.sum(2) * rows).sum(1) / mass, (image.sum(1) * cols).sum(1) / mass], -1)


def agreement_check(volume, geometry, names, samples, poses, cell: int = bridge.DEFAULT_CELL) -> dict:
    """Per renderer, a sentence comparing it with warpdrr (dense march) on the same rays:
    relative L2 image difference on the scene, centroid offset (pixels) of the marker's image at the same
    poses, and the cosine between pose gradients of sum(w * I) at one random pose.

    Each renderer is built for the check and dropped after it, not the timed one: a row that keeps
    graphs would otherwise build some of them here (the gradient's batch of 1), and its warm-up at
    that batch, which the held memory is measured around, would find them built or replace them."""
    device = volume.device
    poses = poses.to(device)
    marker = marker_volume(volume)
    out = {}
    with torch.no_grad():
        reference = render(volume, poses, geometry, skip_empty=False).float()
        marker_reference = image_centroid(render(marker, poses, geometry, skip_empty=False).float())
    weights = torch.rand((1,) + reference.shape[1:], generator=torch.Generator().manual_seed(7)).to(device)

    def pose_gradient(renderer: Renderer):
        leaf = poses[1:2].clone().requires_grad_(True)
        if renderer.gradient is not None:
            return renderer.gradient(leaf, weights)[0]
        (renderer(leaf).float() * weights).sum().backward()
        return leaf.grad[0]

    dense = Renderer("dense", "", lambda p: render(volume, p, geometry, skip_empty=False))
    grad_reference = pose_gradient(dense)
    for name in names:
        try:
            checked = make_renderer(name, volume, geometry, samples, device, cell)
            with torch.no_grad():
                # A copy: a CUDA-graph renderer (torch.compile reduce-overhead) reuses its output memory
                # on the next call, which here is the marker image's.
                image = checked(poses).float().clone()
                on_marker = make_renderer(name, marker, geometry, samples, device, cell)
                offset = (image_centroid(on_marker(poses).float()) - marker_reference).norm(dim=-1)
            diff = (image - reference).flatten(1).norm(dim=1) / reference.flatten(1).norm(dim=1)
            grad = pose_gradient(checked)
            cosine = float(torch.nn.functional.cosine_similarity(grad, grad_reference, dim=0))
            # Rotations (deg) and translations (mm) have different units: compare them separately too.
            cos_r = float(torch.nn.functional.cosine_similarity(grad[:3], grad_reference[:3], dim=0))
            cos_t = float(torch.nn.functional.cosine_similarity(grad[3:], grad_reference[3:], dim=0))
            ratio = float(grad.norm() / grad_reference.norm())
            # A detector of a few pixels may not see the marker at all (centroid NaN): say so.
            marker_text = (f"off by {offset.max():.3f} px at most" if bool(torch.isfinite(offset).all())
                           else "not checked (the marker is not imaged on this detector)")
            out[name] = (
                f"image {100 * diff[0]:.2f} % at identity, {100 * diff[1:].mean():.2f} % mean over 4 random poses "
                f"(max {100 * diff.max():.2f} %); marker centroid {marker_text}; "
                f"pose gradient cosine {cosine:.4f} (rotation {cos_r:.4f}, translation {cos_t:.4f}), "
                f"norm ratio {ratio:.3f}"
            )
        except Exception as error:  # noqa: BLE001  # report, keep going
            out[name] = f"failed: {type(error).__name__}: {error}"
        print(f"agreement {name}: {out[name]}", flush=True)
    return out


# ------------------------------------------------------------------------------------------------ main


def make_peers(target: Path) -> None:
    """Copy the peers' pure-Python packages from this install into ``target`` plus a torchio stand-in."""
    import importlib.util

    target.mkdir(parents=True, exist_ok=True)
    for package in PEER_PACKAGES:
        spec = importlib.util.find_spec(package)
        if spec is None or spec.submodule_search_locations is None:
            raise SystemExit(f"--make-peers: package {package!r} is not installed here (pip install --no-deps {package})")
        source = Path(list(spec.submodule_search_locations)[0])
        destination = target / package
        if destination.exists():
            shutil.rmtree(destination)
        # DiffDRR ships a 34 MB example CT under diffdrr/data; the benchmark never loads it.
        ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.nii.gz", "*.nii", "*.h5")
        shutil.copytree(source, destination, ignore=ignore)
        # The package's metadata too: jaxtyping reads its own version from it on import, and the
        # report's version line reads the peers' versions from it.
        for info in source.parent.glob("*.dist-info"):
            if info.name.split("-", 1)[0].lower() == package.lower():  # {name}-{version}.dist-info
                if (target / info.name).exists():
                    shutil.rmtree(target / info.name)
                shutil.copytree(info, target / info.name)
    standin = target / "torchio"
    if standin.exists():
        shutil.rmtree(standin)
    standin.mkdir()
    (standin / "__init__.py").write_text(TORCHIO_STANDIN)
    size = sum(f.stat().st_size for f in target.rglob("*") if f.is_file())
    print(f"wrote {target} ({size / 2**20:.1f} MiB): {', '.join(PEER_PACKAGES)} and a torchio stand-in")


def configuration(args) -> str:
    """What a results section is filed under: the options that change what is measured (device,
    detectors, batches, renderers, modes, samples, scene, back-to-back timing), not the timing knobs
    or where the output goes."""
    # A run at the default cell files under the same key as one that does not name --cell.
    default_cell = ("cell",) if args.cell == bridge.DEFAULT_CELL else ()
    return report.configuration("drr_speed", args, ignore=(
        "out", "json", "make_peers", "warmup", "repeats", "max_repeats", "min_time", "max_config_time",
        "time_budget", "no_check", *default_cell))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--sizes", type=int, nargs="+", default=[128, 200], help="square detector sizes, pixels")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256], help="poses per call")
    p.add_argument("--samples", type=int, default=256, help="samples per ray, matched across renderers")
    p.add_argument("--renderers", default=",".join(DEFAULT_RENDERERS), help=f"comma list from {','.join(ALL_RENDERERS)}")
    p.add_argument("--modes", default="fwd,bwd", help="fwd (forward) and/or bwd (forward+backward)")
    p.add_argument("--warmup", type=int, default=2, help="untimed calls per config")
    p.add_argument("--repeats", type=int, default=3, help="at least this many timed calls per config")
    p.add_argument("--max-repeats", type=int, default=50)
    p.add_argument(
        "--back-to-back", type=int, default=1, metavar="N",
        help="time groups of N calls queued back to back, one sync per group (default 1: a sync after every call)",
    )
    p.add_argument("--min-time", type=float, default=0.3, help="time each config for at least this many seconds")
    p.add_argument("--max-config-time", type=float, default=20.0, help="stop timing one config after this many s")
    p.add_argument("--time-budget", type=float, default=None, help="skip remaining configs after this many seconds")
    p.add_argument("--cell", type=int, default=bridge.DEFAULT_CELL,
                   help=f"warpdrr's empty-space cell size, voxels per side (default {bridge.DEFAULT_CELL})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sdd", type=float, default=1020.0)
    p.add_argument("--sid", type=float, default=800.0)
    p.add_argument("--no-check", action="store_true", help="skip the image agreement check")
    p.add_argument("--out", type=Path, default=None,
                   help="results file to write this run's section into (it replaces the section of the same "
                        "configuration; bench/results/drr_speed.md)")
    p.add_argument("--json", type=Path, default=None, help="also write raw numbers (for limits_summary) to this new file")
    p.add_argument("--make-peers", type=Path, default=None, metavar="DIR", help="only build the peers folder")
    args = p.parse_args(argv)
    args.renderers = [r.strip() for r in args.renderers.split(",") if r.strip()]
    unknown = [r for r in args.renderers if r not in ALL_RENDERERS]
    if unknown:
        p.error(f"unknown renderer(s) {unknown}: choose from {', '.join(ALL_RENDERERS)}")
    args.modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not set(args.modes) <= {"fwd", "bwd"} or not args.modes:
        p.error(f"--modes takes fwd and/or bwd, got {args.modes}")
    for name in ("sizes", "batches"):
        if any(v < 1 for v in getattr(args, name)):
            p.error(f"--{name} must be positive, got {getattr(args, name)}")
    if args.samples < 2:
        p.error("--samples must be at least 2")
    if args.cell < 1:
        p.error(f"--cell must be at least 1 voxel, got {args.cell}")
    if args.back_to_back < 1:
        p.error(f"--back-to-back must be at least 1 call, got {args.back_to_back}")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.make_peers is not None:
        make_peers(args.make_peers)
        return
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda but torch sees no CUDA device")
    out = None if args.out is None else report.check_output(args.out, TITLE)
    if args.json is not None:
        check_output(args.json, suffixes=(".json",), what="--json")
    started = time.perf_counter()
    load_at_start = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    volume_cpu = pelvis_phantom(20)
    scene = f"warpdrr.pelvis_phantom(20), spacing {volume_cpu.spacing} mm"
    volume = volume_cpu.to(device)
    print(f"scene: {scene}", flush=True)

    generator = torch.Generator().manual_seed(args.seed)
    # Rows are drawn in order, so batch B always gets the same first B poses whatever --batches says.
    pose_pool = sample_poses(max(max(args.batches), 8), "gao", generator=generator)
    weights_gen = torch.Generator().manual_seed(args.seed + 1)
    stats_poses = torch.cat([torch.zeros(1, 6), pose_pool[:7]])

    results: dict = {}
    notes: dict = {}
    agreement: dict = {}
    unavailable: dict = {}
    stats: dict = {}
    held_notes: dict = {}  # renderer -> what its graphed renderers hold, per size
    budget_hit = False
    base = Geometry(sdd=args.sdd, sid=args.sid, height=128, width=128, pixel_size=2.176)
    for size in args.sizes:
        geometry = base.with_detector(size, size)
        step = matched_step(volume_cpu, stats_poses, geometry, args.samples)
        geometry = Geometry(**{**geometry.to_dict(), "step": step})
        st = skip_statistics(volume_cpu, stats_poses, geometry, args.cell)
        stats[size] = {"step": step, "cell": args.cell, **st}
        print(f"{size}x{size}: step {step:.4f} mm, {st}", flush=True)
        renderers = {}
        for name in args.renderers:
            try:
                renderers[name] = make_renderer(name, volume, geometry, args.samples, device, args.cell)
                notes[name] = renderers[name].note
            except Unavailable as why:
                unavailable[name] = str(why)
                print(f"skip {name}: {why}", flush=True)
        if not args.no_check and size == args.sizes[0] and renderers:
            check_poses = torch.cat([torch.zeros(1, 6), pose_pool[:4]])
            agreement.update(agreement_check(volume, geometry, list(renderers), args.samples, check_poses, args.cell))
            gc.collect()  # the check's renderers, and their graphs' pools, before the timed rows' warm-ups
            bridge.synchronize(device)
            if device.type == "cuda":
                torch.cuda.empty_cache()
        for batch in args.batches:
            pose = pose_pool[:batch].to(device)
            weights = torch.rand((batch, size, size), generator=weights_gen).to(device)
            for name, renderer in renderers.items():
                for mode in args.modes:
                    if mode == "fwd" and renderer.gradient is not None:
                        continue  # a gradient-only row: its forward is another row's
                    if args.time_budget is not None and time.perf_counter() - started > args.time_budget:
                        results[(name, size, batch, mode)] = Measurement(error="skipped (time budget)")
                        budget_hit = True
                        continue
                    step_fn = forward_step(renderer, pose) if mode == "fwd" else backward_step(renderer, pose, weights)
                    warm_up_held = contextlib.nullcontext
                    if renderer.keeps_graphs:
                        warm_up_held = functools.partial(held_memory, renderer, batch, device, mode)
                    m = measure(step_fn, device, args, warm_up_held)
                    if device.type == "cuda":
                        m.extra["needs_mb"] = call_needs_mb(renderer, batch, mode, m.peak_mb)
                    results[(name, size, batch, mode)] = m
                    print(
                        f"{name:22s} {size}x{size} B={batch:<4d} {mode}: "
                        + (m.error if m.error else f"{rate(m, batch):10.1f} DRR/s ({m.calls} calls"
                           + (f", peak {m.peak_mb:.0f} MB)" if m.peak_mb is not None else ")")),
                        flush=True,
                    )
        for name, renderer in renderers.items():
            if renderer.held_mb:
                held = describe_held_memory(renderer.held_mb)
                held_notes.setdefault(name, []).append(f"{held} ({size} x {size})")
    for name, held in held_notes.items():
        notes[name] += " " + "; ".join(held)
    elapsed = time.perf_counter() - started
    header = report.run_header(device, report.command("bench.drr_speed", argv), extra_versions=PEER_VERSIONS,
                               seconds=elapsed, load_at_start=load_at_start)
    if device.type == "cpu":
        header[0] += " Warp CPU kernels run on one thread; torch (nanodrr, DiffDRR) uses the intra-op threads above."
    lines = header + report_lines(args, results, notes, agreement, scene, stats, unavailable, device)
    if budget_hit:
        lines += ["", f"Some configs were skipped: the --time-budget of {args.time_budget:g} s ran out."]
    data = {
        "device": machine_description(device, load_at_start),
        "versions": versions(*PEER_VERSIONS),
        "date": datetime.date.today().isoformat(),
        "samples": args.samples,
        "sample_stats": {str(k): v for k, v in stats.items()},
        "results": [
            {"renderer": n, "size": s, "batch": b, "mode": mo, "drr_per_s": rate(m, b) if m.seconds else None,
             "peak_mb": m.peak_mb, "error": m.error, "calls": m.calls, **m.extra}
            for (n, s, b, mo), m in results.items()
        ],
    }
    if device.type == "cuda":
        lines += limits_section(data, torch.cuda.get_device_name(device))
    print("\n".join([f"## {heading(args)}", "", *lines]))
    if out is not None:
        report.write_section(out, TITLE, HOW_MEASURED, heading(args), configuration(args), lines)
        print(f"wrote {out}")
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(data, indent=1))


if __name__ == "__main__":
    main()
