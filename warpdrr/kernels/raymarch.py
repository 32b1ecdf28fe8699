"""Warp kernels of the DRR ray march: forward image, pose backward, volume backward.

One source for CPU and CUDA. Nothing here knows about torch. Each thread reads its pose (B, 6: rx, ry,
rz deg, tx, ty, tz mm) and turns it into a rotation R and translation t (camera <- volume, mm) with
``pose.pose_rt``: a few sines and cosines per thread cost less than a separate launch per call. The
torch bridge in ``warpdrr/bridge.py`` launches and chains gradients.

Ray model (shared with the torch reference ``render_reference``): the ray of pixel (i, j) leaves the
source s = (0, 0, -sid) towards the pixel centre; samples sit at distances (k + 0.5) * step from the
source for every integer k whose sample lies inside the volume's support (the voxel box grown by one
voxel, where trilinear interpolation with zero padding reaches zero), and the pixel is
sum_k mu(q_k) * step. All volume-side work happens in continuous voxel-index space
u = R^T (p - t) / spacing + centre, with u = (x, y, z) = (axis 2, axis 1, axis 0).

The forward and pose-adjoint kernels read a copy of the volume with ``VOLUME_PAD`` zero voxels on
every side, so a trilinear lookup loads its 8 corners without bounds checks. The support interval
keeps u in (-1, grid) up to float rounding; the pad of 2 (not 1) plus a clamp of the low corner makes
any u read exactly what zero padding gives (a sample a hair outside the support reads zeros, as a
bounds-checked lookup would), so images are bit for bit those of a bounds-checked lookup. The volume
adjoint scatters into the unpadded gradient and keeps its bounds checks (they also save atomics).

Gradients are hand-written adjoints rather than Warp tape replays: a tape through a dynamic ray loop
is several times slower and needs float atomics for the pose. The pose adjoint reduces each pixel's
12 numbers (dI/dR, dI/dt) per pose with block-wide tile sums (deterministic); only the volume adjoint
scatters with atomics. The forward kernel can read the volume through a wp.Texture3D instead
(hardware trilinear filtering on CUDA: several times faster, but the hardware keeps only 8 fractional
bits of the interpolation weights, so images differ from the exact interpolant by ~1e-3 relative;
on CPU Warp filters in software, exactly).

Empty-space skipping (a grid of cells of C voxels, ``warpdrr.bridge.empty_space``) marches the ray cell by
cell: one probe where the ray enters a cell, then either a dense loop over the samples inside it
with no further probes (occupied), or a leap past every empty cell the map vouches for: an empty
cell at Chebyshev distance d from the nearest occupied one is the centre of a cube of 2d - 1 empty
cells, and the ray jumps to that cube's exit (d = 1: the cell's own exit). It is exact for the
image and the pose gradient, because a sample in an empty cell has all 8 trilinear neighbours zero
(value and gradient exactly 0), and the non-zero samples are evaluated and summed in the dense
march's order (on CPU the two give bit-identical images and pose gradients; tests/test_render.py).

Segments: one thread per ray leaves most of the GPU idle when a launch has few rays (a batch-1
render of 128 x 128 rays fills 64 blocks of 256 threads, on 132 SMs) and takes as long as its longest
rays. So a ray can also be marched in segments of ``SEGMENT`` samples counted from its first sample,
a thread per (ray, segment):

* the forward: a thread per segment writes its segment's sum (the first into the image, the others
  into a buffer) and ``sum_segments`` adds them in order (``drr_forward_segments``). The split costs
  a second launch and a buffer, so only CUDA-graph replays (``warpdrr.GraphedRenderer``), where
  those cost the host nothing, use it. Its pixels add the same samples as ``drr_forward`` in
  another order: equal to float rounding (about 1e-7 relative), not bit for bit. (Summing segment
  by segment in ``drr_forward`` too would make them bit-identical, but costs that kernel 10-13 % at
  batches 16 and 256.)
* the pose adjoint: a block per (pixel block, segment) adds its samples' terms to the partials the
  pose-gradient kernel sums anyway (no second launch), so every small CUDA launch uses it. The terms
  are added in another order than by one thread per ray: the pose gradient depends on the split in
  its last bits (float32 rounding: up to about 1e-5 relative), and is deterministic for a given launch.

Sampler (exact / texture) and skipping are compile-time choices: ``forward_kernel`` and
``pose_adjoint_kernel`` return kernels specialised with ``wp.static``, so no per-sample branch on
them remains in the generated code.
"""

import functools
from typing import Any

import warp as wp

from .pose import pose_rt, vec12

# Warp's start-up banner and per-module load messages are noise in a library; warnings still show.
wp.config.log_level = wp.LOG_WARNING
# The adjoints below are hand-written, so Warp need not generate (and compile) its own.
wp.set_module_options({"enable_backward": False})

# Every per-pixel kernel gives a warp's 32 lanes a TILE_W x TILE_H block of pixels (see tiled_pixel).
TILE_W = 8
TILE_H = 4
_TILE_W = wp.constant(TILE_W)
_TILE_H = wp.constant(TILE_H)


# Zero voxels on each side of the padded volume the samplers read (see the module docstring).
VOLUME_PAD = 2
_PAD = wp.constant(VOLUME_PAD)
_PAD_F = wp.constant(float(VOLUME_PAD))

# Samples per ray segment: a launch with few rays gives each (ray, segment) its own thread, so that
# its threads fill the GPU (see "Segments" above).
SEGMENT = 64
_SEGMENT = wp.constant(SEGMENT)


@wp.func
def padded_base(x0: float, padded_size: int):
    """Padded index of the low corner for floor(u) = x0.

    Clamped so both corners stay in the array: beyond the clamp both corners are pad voxels, so the
    lookup reads zeros exactly as an out-of-grid lookup with zero padding would.
    """
    return int(wp.clamp(x0, -_PAD_F, float(padded_size - 2) - _PAD_F)) + _PAD


@wp.func
def padded_corner(padded: wp.array3d(dtype=Any), u: wp.vec3):
    """The low corner of u's voxel cube as padded indices (ix, iy, iz), and u's fractions past it
    (fx, fy, fz): what the trilinear value and gradient both start from."""
    x0 = wp.floor(u[0])
    y0 = wp.floor(u[1])
    z0 = wp.floor(u[2])
    ix = padded_base(x0, padded.shape[2])
    iy = padded_base(y0, padded.shape[1])
    iz = padded_base(z0, padded.shape[0])
    return ix, iy, iz, u[0] - x0, u[1] - y0, u[2] - z0


@wp.func
def trilinear(padded: wp.array3d(dtype=Any), u: wp.vec3):
    """Trilinear interpolant with zero padding at u (indices of the unpadded grid), of a float32
    volume or of a wp.vec4 one (four channels, each interpolated exactly as a float32 volume)."""
    ix, iy, iz, fx, fy, fz = padded_corner(padded, u)
    # Same expression order as the reference lerps, so the image is reproducible across versions.
    c00 = padded[iz, iy, ix] * (1.0 - fx) + padded[iz, iy, ix + 1] * fx
    c10 = padded[iz, iy + 1, ix] * (1.0 - fx) + padded[iz, iy + 1, ix + 1] * fx
    c01 = padded[iz + 1, iy, ix] * (1.0 - fx) + padded[iz + 1, iy, ix + 1] * fx
    c11 = padded[iz + 1, iy + 1, ix] * (1.0 - fx) + padded[iz + 1, iy + 1, ix + 1] * fx
    c0 = c00 * (1.0 - fy) + c10 * fy
    c1 = c01 * (1.0 - fy) + c11 * fy
    return c0 * (1.0 - fz) + c1 * fz


@wp.func
def texture_trilinear(padded: wp.array3d(dtype=wp.float32), texture: wp.Texture3D, u: wp.vec3):
    # Texel n is centred at n + 0.5 in unnormalised texture coordinates.
    return wp.texture_sample(texture, u + wp.vec3(0.5, 0.5, 0.5), dtype=float)


@wp.func
def exact_trilinear(padded: wp.array3d(dtype=Any), texture: wp.Texture3D, u: wp.vec3):
    return trilinear(padded, u)


@wp.func
def zero_sample(padded: wp.array3d(dtype=wp.float32)):
    """A zero of the samples' type: float for a float32 volume..."""
    return float(0.0)


@wp.func
def zero_sample(padded: wp.array3d(dtype=wp.vec4)):  # noqa: F811 (a Warp overload)
    """... and wp.vec4 for a four-channel one."""
    return wp.vec4()


@wp.func
def trilinear_gradient(padded: wp.array3d(dtype=wp.float32), u: wp.vec3):
    """d mu / d u (per voxel-index unit) of the trilinear interpolant at u.

    Factored through the four x-lerps a_yz (the interpolant is sum_yz w_y w_z a_yz), which shares
    work between the three components: about half the arithmetic of the expanded form.
    """
    ix, iy, iz, fx, fy, fz = padded_corner(padded, u)
    v000 = padded[iz, iy, ix]
    v100 = padded[iz, iy, ix + 1]
    v010 = padded[iz, iy + 1, ix]
    v110 = padded[iz, iy + 1, ix + 1]
    v001 = padded[iz + 1, iy, ix]
    v101 = padded[iz + 1, iy, ix + 1]
    v011 = padded[iz + 1, iy + 1, ix]
    v111 = padded[iz + 1, iy + 1, ix + 1]
    gx = (1.0 - fz) * ((1.0 - fy) * (v100 - v000) + fy * (v110 - v010))
    gx += fz * ((1.0 - fy) * (v101 - v001) + fy * (v111 - v011))
    a00 = v000 + fx * (v100 - v000)
    a10 = v010 + fx * (v110 - v010)
    a01 = v001 + fx * (v101 - v001)
    a11 = v011 + fx * (v111 - v011)
    gy = (1.0 - fz) * (a10 - a00) + fz * (a11 - a01)
    gz = (1.0 - fy) * (a01 - a00) + fy * (a11 - a10)
    return wp.vec3(gx, gy, gz)


@wp.func
def scatter_trilinear(grad_values: wp.array3d(dtype=wp.float32), u: wp.vec3, weight: float):
    """Adjoint of trilinear(): add weight times each corner's interpolation weight into grad_values
    (unpadded: the bounds check also saves the atomics a padded gradient would waste on pad voxels)."""
    x0 = wp.floor(u[0])
    y0 = wp.floor(u[1])
    z0 = wp.floor(u[2])
    fx = u[0] - x0
    fy = u[1] - y0
    fz = u[2] - z0
    ix = int(x0)
    iy = int(y0)
    iz = int(z0)
    for dz in range(2):
        wz = wp.where(dz == 0, 1.0 - fz, fz)
        for dy in range(2):
            wy = wp.where(dy == 0, 1.0 - fy, fy)
            for dx in range(2):
                wx = wp.where(dx == 0, 1.0 - fx, fx)
                jx = ix + dx
                jy = iy + dy
                jz = iz + dz
                if jx >= 0 and jy >= 0 and jz >= 0 and jx < grad_values.shape[2] and jy < grad_values.shape[1] and jz < grad_values.shape[0]:
                    wp.atomic_add(grad_values, jz, jy, jx, weight * wx * wy * wz)


@wp.func
def ray_direction(i: int, j: int, height: int, width: int, sdd: float, detector: wp.vec4):
    """Unit direction (camera frame) from the source to the centre of pixel (row i, column j).

    ``detector`` = (column pitch, row pitch, x0, y0) in mm (``warpdrr.Geometry``'s pixel_size,
    pixel_size_y, x0, y0): one argument for the four, so a launch sets one parameter for them."""
    x = (float(j) - 0.5 * float(width - 1)) * detector[0] + detector[2]
    y = (float(i) - 0.5 * float(height - 1)) * detector[1] + detector[3]
    return wp.normalize(wp.vec3(x, y, sdd))


@wp.func
def support_interval(u0: wp.vec3, du: wp.vec3, grid: wp.vec3):
    """Distances [s_near, s_far] along the ray where u = u0 + s du lies in (-1, grid) on every axis.

    Returns s_near > s_far when the ray misses the support.
    """
    s_near = float(-1.0e30)
    s_far = float(1.0e30)
    for a in range(3):
        if wp.abs(du[a]) > 1.0e-12:
            s0 = (-1.0 - u0[a]) / du[a]
            s1 = (grid[a] - u0[a]) / du[a]
            s_near = wp.max(s_near, wp.min(s0, s1))
            s_far = wp.min(s_far, wp.max(s0, s1))
        elif u0[a] <= -1.0 or u0[a] >= grid[a]:
            s_near = float(1.0e30)
            s_far = float(-1.0e30)
    return wp.vec2(s_near, s_far)


@wp.func
def sample_range(span: wp.vec2, step: float):
    """Sample indices [k_first, k_end) whose distances (k + 0.5) * step lie in span; empty on a miss
    (whose +-1e30 span would overflow the int conversion)."""
    k_first = int(0)
    k_end = int(0)
    if span[0] <= span[1]:
        k_first = int(wp.ceil(span[0] / step - 0.5))
        k_end = int(wp.floor(span[1] / step - 0.5)) + 1
    return k_first, k_end


@wp.func
def sample_point(u0: wp.vec3, du: wp.vec3, k: int, step: float):
    """Index-space position of sample k. Every march computes it this one way, so skipping and
    dense marching evaluate bit-identical points."""
    s = (float(k) + 0.5) * step
    return u0 + s * du


@wp.func
def cell_segment(
    empty_space: wp.array3d(dtype=wp.uint8),
    u0: wp.vec3,
    du: wp.vec3,
    k: int,
    k_end: int,
    cell: float,
    step: float,
):
    """Probe the empty-space map at the cell that holds sample k; return (occupied, k_next).

    An occupied cell (map value 0) spans samples k .. k_next - 1. An empty cell at Chebyshev distance
    d from the nearest occupied one sits in a cube of 2d - 1 empty cells, and k_next is the first
    sample past that cube's exit: one probe leaps over up to d - 1 more cells. k_next is at least
    k + 1 and at most k_end.
    """
    u = sample_point(u0, du, k, step)
    cx = wp.floor((u[0] + 1.0) / cell)
    cy = wp.floor((u[1] + 1.0) / cell)
    cz = wp.floor((u[2] + 1.0) / cell)
    ix = wp.clamp(int(cx), 0, empty_space.shape[2] - 1)
    iy = wp.clamp(int(cy), 0, empty_space.shape[1] - 1)
    iz = wp.clamp(int(cz), 0, empty_space.shape[0] - 1)
    distance = int(empty_space[iz, iy, ix])
    reach = float(wp.max(distance, 1) - 1)  # cells of the cube on each side of this one
    c = wp.vec3(cx, cy, cz)
    s_exit = float(1.0e30)
    for a in range(3):
        if du[a] > 1.0e-12:
            s_exit = wp.min(s_exit, ((c[a] + 1.0 + reach) * cell - 1.0 - u0[a]) / du[a])
        elif du[a] < -1.0e-12:
            s_exit = wp.min(s_exit, ((c[a] - reach) * cell - 1.0 - u0[a]) / du[a])
    # Bound in float first: a nearly axis-parallel ray has an exit far beyond int range on that axis.
    k_next = wp.max(k + 1, int(wp.min(wp.ceil(s_exit / step - 0.5), float(k_end))))
    return distance == 0, k_next


@wp.func
def ray_in_index_space(rot: wp.mat33, trans: wp.vec3, direction: wp.vec3, sid: float, spacing: wp.vec3, centre: wp.vec3):
    """Ray origin u0 and per-mm direction du in voxel-index space: u(s) = u0 + s * du."""
    source = wp.vec3(0.0, 0.0, -sid)
    rt = wp.transpose(rot)
    q0 = rt * (source - trans)
    qd = rt * direction
    u0 = wp.cw_div(q0, spacing) + centre
    du = wp.cw_div(qd, spacing)
    return u0, du


@wp.func
def ray_samples(
    i: int,
    j: int,
    height: int,
    width: int,
    rot: wp.mat33,
    trans: wp.vec3,
    grid: wp.vec3,
    spacing: wp.vec3,
    sid: float,
    sdd: float,
    detector: wp.vec4,
    step: float,
):
    """The ray of pixel (i, j) in voxel-index space and its samples: (direction, u0, du, k_first,
    k_end), sample k at ``sample_point(u0, du, k, step)`` for k in [k_first, k_end). The one
    definition every march uses, so that all kernels visit the same samples."""
    centre = 0.5 * (grid - wp.vec3(1.0, 1.0, 1.0))
    direction = ray_direction(i, j, height, width, sdd, detector)
    u0, du = ray_in_index_space(rot, trans, direction, sid, spacing, centre)
    span = support_interval(u0, du, grid)
    # X-rays run from the source to the pixel: anatomy behind the source or beyond the detector is
    # not in the beam (s is mm from the source; the pixel is sdd / direction.z away).
    span = wp.vec2(wp.max(span[0], 0.0), wp.min(span[1], sdd / direction[2]))
    # A NaN or infinite pose gives no samples. The renderer rejects such poses, but on CUDA only
    # after its kernels are queued on them, and wp.min / wp.max drop a NaN operand, so the other axes
    # would leave a finite span of samples at NaN positions (reads out of bounds) or an unbounded one.
    if not (wp.isfinite(u0) and wp.isfinite(du)):
        span = wp.vec2(1.0, -1.0)
    k, k_end = sample_range(span, step)
    return direction, u0, du, k, k_end


@wp.func
def unpadded_grid(padded: wp.array3d(dtype=Any)):
    """(x, y, z) voxel counts of the volume inside the padded copy."""
    return wp.vec3(
        float(padded.shape[2] - 2 * _PAD), float(padded.shape[1] - 2 * _PAD), float(padded.shape[0] - 2 * _PAD)
    )


@wp.func
def tiled_pixel(p: int, height: int, width: int):
    """Pixel (row, column) of thread p of a pose: each warp of 32 threads covers an 8 x 4 block of
    pixels, whose rays stay closer together through the volume than 32 rays of one row, so a warp's
    loads and occupied cells coincide more. Measured on an H100 at batch 256: 1.07-1.21x faster
    forward, 1.14x forward+backward (``python -m bench.drr_speed``). Threads past the image's right or
    bottom edge get a column or row out of range, and return."""
    tile = p // (_TILE_W * _TILE_H)
    lane = p - tile * (_TILE_W * _TILE_H)
    tiles_x = (width + _TILE_W - 1) // _TILE_W
    ty = tile // tiles_x
    tx = tile - ty * tiles_x
    row_in_tile = lane // _TILE_W
    return ty * _TILE_H + row_in_tile, tx * _TILE_W + lane - row_in_tile * _TILE_W


@wp.func
def pixel_threads_of(height: int, width: int):
    """``pixel_threads`` in a kernel."""
    return ((width + _TILE_W - 1) // _TILE_W) * ((height + _TILE_H - 1) // _TILE_H) * _TILE_W * _TILE_H


def pixel_threads(height: int, width: int) -> int:
    """Threads per pose of a per-pixel kernel: whole 8 x 4 tiles covering the image."""
    return ((width + TILE_W - 1) // TILE_W) * ((height + TILE_H - 1) // TILE_H) * TILE_W * TILE_H


# CUDA code generation, measured on an H200 at batch 256 with interleaved runs
# (``python -m bench.kernel_variants``): without Warp's default grid-stride loop the forward kernels need
# 53-64 registers instead of 71-78, so 4 blocks of 256 threads fit on an SM instead of 3: 1.06-1.18x
# faster. The pose adjoint needs 128 registers (2 blocks per SM); capped at 64 it spills a little to
# local memory but fits 4 blocks, and is 1.14x faster forward+backward (caps of 80 and 96: 1.09-1.10x, 0.99x).
FORWARD_OPTIONS = {"grid_stride": False}
POSE_ADJOINT_OPTIONS = {"cuda_max_registers": 64}


def _make_segment_sum(sampler: str, skip: bool):
    """The sum of mu over samples [k, k_stop) of a ray, for ``sampler`` and skipping: the one loop
    of every forward kernel (over a whole ray, or over one segment of it; of a float32 volume, or of
    four channels at once for the exact sampler)."""
    value_at = texture_trilinear if sampler == "texture" else exact_trilinear

    @wp.func
    def segment_sum(
        padded: wp.array3d(dtype=Any),
        texture: wp.Texture3D,
        empty_space: wp.array3d(dtype=wp.uint8),
        cell: float,
        u0: wp.vec3,
        du: wp.vec3,
        k: int,
        k_stop: int,
        step: float,
    ):
        total = zero_sample(padded)
        if wp.static(skip):
            while k < k_stop:
                occupied, k_next = cell_segment(empty_space, u0, du, k, k_stop, cell, step)
                if occupied:
                    while k < k_next:
                        total += wp.static(value_at)(padded, texture, sample_point(u0, du, k, step))
                        k += 1
                k = k_next
        else:
            while k < k_stop:
                total += wp.static(value_at)(padded, texture, sample_point(u0, du, k, step))
                k += 1
        return total

    return segment_sum


def make_forward(sampler: str, skip: bool, **options):
    """The one-thread-per-ray forward kernel for ``sampler`` and skipping. ``options`` are Warp kernel
    options over ``FORWARD_OPTIONS`` and ``suffix`` sets a variant's kernel apart by name (how a
    benchmark of launch options builds its variants)."""
    segment_sum = _make_segment_sum(sampler, skip)
    name = f"drr_forward_{sampler}" + ("_skip" if skip else "") + options.pop("suffix", "")

    @wp.kernel(name=name, enable_backward=False, **{**FORWARD_OPTIONS, **options})
    def drr_forward(
        padded: wp.array3d(dtype=wp.float32),
        texture: wp.Texture3D,
        empty_space: wp.array3d(dtype=wp.uint8),
        cell: float,
        spacing: wp.vec3,
        poses: wp.array2d(dtype=wp.float32),
        sid: float,
        sdd: float,
        detector: wp.vec4,
        step: float,
        image: wp.array3d(dtype=wp.float32),
    ):
        """One thread per ray."""
        height = image.shape[1]
        width = image.shape[2]
        b, p = wp.tid()
        i, j = tiled_pixel(p, height, width)
        if i >= height or j >= width:
            return
        rot, trans = pose_rt(poses, b)
        direction, u0, du, k, k_end = ray_samples(
            i, j, height, width, rot, trans, unpadded_grid(padded), spacing, sid, sdd, detector, step
        )
        image[b, i, j] = wp.static(segment_sum)(padded, texture, empty_space, cell, u0, du, k, k_end, step) * step

    return drr_forward


def _make_forward_segments(sampler: str, skip: bool, **options):
    segment_sum = _make_segment_sum(sampler, skip)
    name = f"drr_forward_segments_{sampler}" + ("_skip" if skip else "") + options.pop("suffix", "")

    @wp.kernel(name=name, enable_backward=False, **{**FORWARD_OPTIONS, **options})
    def drr_forward_segments(
        padded: wp.array3d(dtype=wp.float32),
        texture: wp.Texture3D,
        empty_space: wp.array3d(dtype=wp.uint8),
        cell: float,
        spacing: wp.vec3,
        poses: wp.array2d(dtype=wp.float32),
        sid: float,
        sdd: float,
        detector: wp.vec4,
        step: float,
        segment_sums: wp.array3d(dtype=wp.float32),
        image: wp.array3d(dtype=wp.float32),
    ):
        """One thread per (ray, segment) of ``segment_sums.shape[1] + 1`` segments: segment 0's sum for
        the ray of thread p of pose b goes to its pixel of ``image`` and segment s's to
        segment_sums[b, s - 1, p] (0 past the ray's last segment); ``sum_segments`` adds them up. The
        image holds the first segment so that the buffer needs one segment fewer."""
        b, s, p = wp.tid()
        height, width = image.shape[1], image.shape[2]
        i, j = tiled_pixel(p, height, width)
        if i >= height or j >= width:
            return
        rot, trans = pose_rt(poses, b)
        direction, u0, du, k, k_end = ray_samples(
            i, j, height, width, rot, trans, unpadded_grid(padded), spacing, sid, sdd, detector, step
        )
        k_start = k + s * _SEGMENT
        k_stop = wp.min(k_start + _SEGMENT, k_end)
        # The launch has a segment for every sample a ray through the volume's box can have
        # (segments_per_ray), so this never applies; if it did, the last segment keeps the rest of
        # the ray rather than losing it.
        if s == segment_sums.shape[1]:
            k_stop = k_end
        total = float(0.0)
        if k_start < k_stop:
            total = wp.static(segment_sum)(padded, texture, empty_space, cell, u0, du, k_start, k_stop, step)
        if s == 0:
            image[b, i, j] = total
        else:
            segment_sums[b, s - 1, p] = total

    return drr_forward_segments


@wp.kernel
def sum_segments(segment_sums: wp.array3d(dtype=wp.float32), step: float, image: wp.array3d(dtype=wp.float32)):
    """image[b] from ``drr_forward_segments``' sums, added in segment order, the first from the image."""
    b, p = wp.tid()
    i, j = tiled_pixel(p, image.shape[1], image.shape[2])
    if i >= image.shape[1] or j >= image.shape[2]:
        return
    total = image[b, i, j]
    for s in range(segment_sums.shape[1]):
        total += segment_sums[b, s, p]
    image[b, i, j] = total * step


def _make_forward_channels(skip: bool, **options):
    segment_sum = _make_segment_sum("exact", skip)
    name = "drr_forward_channels" + ("_skip" if skip else "") + options.pop("suffix", "")

    @wp.kernel(name=name, enable_backward=False, **{**FORWARD_OPTIONS, **options})
    def drr_forward_channels(
        padded: wp.array3d(dtype=wp.vec4),
        texture: wp.Texture3D,
        empty_space: wp.array3d(dtype=wp.uint8),
        cell: float,
        spacing: wp.vec3,
        poses: wp.array2d(dtype=wp.float32),
        sid: float,
        sdd: float,
        detector: wp.vec4,
        step: float,
        first_channel: int,
        image: wp.array4d(dtype=wp.float32),
    ):
        """One thread per ray, four channels per sample: the line integrals of the (up to) four
        channels of ``padded`` go to image[b, first_channel + m, i, j] for the m < 4 channels the
        image has. ``empty_space`` is the map of the four channels' union (a cell is empty when every
        channel is zero there); ``texture`` is a placeholder the exact sampler never reads. The rays,
        samples, loop and per-channel arithmetic are drr_forward's, so each channel is the image of a
        float32 volume of its values; one march serves four."""
        height = image.shape[2]
        width = image.shape[3]
        b, p = wp.tid()
        i, j = tiled_pixel(p, height, width)
        if i >= height or j >= width:
            return
        rot, trans = pose_rt(poses, b)
        direction, u0, du, k, k_end = ray_samples(
            i, j, height, width, rot, trans, unpadded_grid(padded), spacing, sid, sdd, detector, step
        )
        total = wp.static(segment_sum)(padded, texture, empty_space, cell, u0, du, k, k_end, step) * step
        for m in range(4):
            if first_channel + m < image.shape[1]:
                image[b, first_channel + m, i, j] = total[m]

    return drr_forward_channels


def make_pose_adjoint(skip: bool, **options):
    """The pose-adjoint kernel, with or without skipping; ``options`` and ``suffix`` as for
    :func:`make_forward` (over ``POSE_ADJOINT_OPTIONS``)."""
    name = "drr_pose_adjoint" + ("_skip" if skip else "") + options.pop("suffix", "")

    @wp.kernel(name=name, enable_backward=False, **{**POSE_ADJOINT_OPTIONS, **options})
    def drr_pose_adjoint(
        padded: wp.array3d(dtype=wp.float32),
        empty_space: wp.array3d(dtype=wp.uint8),
        cell: float,
        spacing: wp.vec3,
        poses: wp.array2d(dtype=wp.float32),
        sid: float,
        sdd: float,
        detector: wp.vec4,
        step: float,
        grad_image: wp.array3d(dtype=wp.float32),
        partials: wp.array3d(dtype=wp.float32),
    ):
        """Per-block partial sums of dL/dR (row-major) and dL/dt for pose b; launched tiled over pixels,
        ``partials.shape[1]`` blocks per pose: each ray's samples split into that many / (pixel blocks)
        segments of ``SEGMENT`` samples (the last takes the rest), a thread per (ray, segment).

        For q_k = R^T (p_k - t): dI/dR[n, m] = step * sum_k (p_k - t)[n] * dmu/dq[m] and
        dI/dt = -step * R * sum_k dmu/dq, with dmu/dq = (dmu/du) / spacing. The arm p_k - t is
        affine in k, arm_k = arm_r + (k - r) * step * direction about a reference sample r, so the
        per-sample outer product collapses to two index-space sums G = sum_k g_k and
        H = sum_k (k - r) g_k (g_k = dmu/du): sum_k outer(arm_k, g_k) = outer(arm_r, G) +
        step * outer(direction, H). r is the ray's middle sample so that |k - r| and |arm_r| stay of
        the size of the volume (a reference at the source would add and cancel terms of size sid).
        """
        b, block, lane = wp.tid()
        height = grad_image.shape[1]
        width = grad_image.shape[2]
        # Block `block` covers segment `segment` of the rays of pixel block `block - segment * blocks`.
        blocks = (pixel_threads_of(height, width) + wp.block_dim() - 1) // wp.block_dim()
        segments = partials.shape[1] // blocks
        segment = block // blocks
        pixel = (block - segment * blocks) * wp.block_dim() + lane
        contribution = vec12()
        i, j = tiled_pixel(pixel, height, width)
        if i < height and j < width:
            weight = grad_image[b, i, j] * step
            if weight != 0.0:
                rot, trans = pose_rt(poses, b)
                direction, u0, du, k_first, k_end = ray_samples(
                    i, j, height, width, rot, trans, unpadded_grid(padded), spacing, sid, sdd, detector, step
                )
                k_ref = (k_first + k_end) // 2  # of the whole ray, so that segments' sums add up
                k = k_first + segment * _SEGMENT
                k_stop = k_end
                if segment < segments - 1:  # the last segment takes the rest of the ray
                    k_stop = wp.min(k + _SEGMENT, k_end)
                g_sum = wp.vec3()
                h_sum = wp.vec3()
                if wp.static(skip):
                    while k < k_stop:
                        occupied, k_next = cell_segment(empty_space, u0, du, k, k_stop, cell, step)
                        if occupied:
                            while k < k_next:
                                g = trilinear_gradient(padded, sample_point(u0, du, k, step))
                                g_sum += g
                                h_sum += float(k - k_ref) * g
                                k += 1
                        k = k_next
                else:
                    while k < k_stop:
                        g = trilinear_gradient(padded, sample_point(u0, du, k, step))
                        g_sum += g
                        h_sum += float(k - k_ref) * g
                        k += 1
                grad_q_sum = wp.cw_div(g_sum, spacing)
                arm_ref = wp.vec3(0.0, 0.0, -sid) - trans + ((float(k_ref) + 0.5) * step) * direction
                outer_sum = wp.outer(arm_ref, grad_q_sum) + wp.outer(direction, wp.cw_div(h_sum, spacing) * step)
                grad_t = -(rot * grad_q_sum) * weight
                for n in range(3):
                    for m in range(3):
                        contribution[3 * n + m] = outer_sum[n, m] * weight
                    contribution[9 + n] = grad_t[n]
        # wp.tile of a vector is a (12, block_dim) tile; summing axis 1 reduces over the block's pixels.
        total = wp.tile_sum(wp.tile(contribution), axis=1)
        wp.tile_store(partials[b, block], total)

    return drr_pose_adjoint


@functools.lru_cache(maxsize=64)
def segments_per_ray(shape: tuple, spacing: tuple, step: float) -> int:
    """Segments of ``SEGMENT`` samples that cover every ray's samples in a volume of ``shape`` voxels
    (D, H, W) and ``spacing`` mm: a ray's samples lie on its chord through the support box (n + 1
    voxels along an axis of n, see ``support_interval``), no longer than the box's diagonal; one
    sample more covers the rounding of the chord's ends. (The last segment of a launch takes the
    rest of a ray in any case, so this bounds the work per thread and never loses samples.)"""
    diagonal = sum(((n + 1) * d) ** 2 for n, d in zip(shape, spacing)) ** 0.5
    samples = int(diagonal / step) + 2
    return max(1, -(-samples // SEGMENT))


# Built at import so all specialisations share this module's single compile.
# forward_kernel and pose_adjoint_kernel read these at every launch: a benchmark may swap a variant in.
FORWARD_KERNELS = {
    (sampler, skip): make_forward(sampler, skip) for sampler in ("exact", "texture") for skip in (False, True)
}
_FORWARD_SEGMENTS = {
    (sampler, skip): _make_forward_segments(sampler, skip) for sampler in ("exact", "texture") for skip in (False, True)
}
POSE_ADJOINT_KERNELS = {skip: make_pose_adjoint(skip) for skip in (False, True)}
_FORWARD_CHANNELS = {skip: _make_forward_channels(skip) for skip in (False, True)}
# Channels one march of ``forward_channels_kernel`` carries (its volume's wp.vec4 voxels).
CHANNELS_PER_MARCH = 4
# Threads per block of the pose adjoint, whose per-block sums the pose gradient kernel adds up.
ADJOINT_BLOCK = 256


def forward_kernel(sampler: str, skip_empty: bool):
    """The forward kernel specialised for ``sampler`` ("exact" or "texture") and skipping."""
    return FORWARD_KERNELS[(sampler, bool(skip_empty))]


def forward_segments_kernel(sampler: str, skip_empty: bool):
    """The per-(ray, segment) forward kernel for ``sampler`` and skipping; ``sum_segments`` finishes it."""
    return _FORWARD_SEGMENTS[(sampler, bool(skip_empty))]


def forward_channels_kernel(skip_empty: bool):
    """The four-channel forward kernel (a wp.vec4 volume), with or without empty-space skipping."""
    return _FORWARD_CHANNELS[bool(skip_empty)]


def pose_adjoint_kernel(skip_empty: bool):
    """The pose-adjoint kernel, with or without empty-space skipping."""
    return POSE_ADJOINT_KERNELS[bool(skip_empty)]


@wp.kernel
def drr_volume_adjoint(
    values: wp.array3d(dtype=wp.float32),
    spacing: wp.vec3,
    poses: wp.array2d(dtype=wp.float32),
    sid: float,
    sdd: float,
    detector: wp.vec4,
    step: float,
    grad_image: wp.array3d(dtype=wp.float32),
    grad_values: wp.array3d(dtype=wp.float32),
):
    """dL/dvalues by scattering every sample's trilinear weights (atomics; no empty-space skipping,
    since a zero voxel's own gradient is not zero)."""
    b, p = wp.tid()
    height = grad_image.shape[1]
    width = grad_image.shape[2]
    i, j = tiled_pixel(p, height, width)
    if i >= height or j >= width:
        return
    weight = grad_image[b, i, j] * step
    if weight != 0.0:
        grid = wp.vec3(float(values.shape[2]), float(values.shape[1]), float(values.shape[0]))
        rot, trans = pose_rt(poses, b)
        direction, u0, du, k, k_end = ray_samples(
            i, j, height, width, rot, trans, grid, spacing, sid, sdd, detector, step
        )
        while k < k_end:
            scatter_trilinear(grad_values, sample_point(u0, du, k, step), weight)
            k += 1
