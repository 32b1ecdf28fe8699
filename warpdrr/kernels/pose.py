"""Poses in the kernels: (rx, ry, rz deg, tx, ty, tz mm) -> (R, t), which every ray-march thread
evaluates for its own pose (``pose_rt``), the chain rule back from the ray march's per-block
dL/dR, dL/dt to dL/dpose (kernel ``pose_gradient``), and the NaN / infinity test of a batch of poses
(kernel ``clear_if_not_finite``).

Together they do what ``warpdrr.geometry.pose_to_rt`` and torch autograd would do in some thirty
small torch operations per call, each a separate launch on a GPU, plus the autograd graph; at batch 1
a render call is bound by such per-call work. ``pose_to_rt`` stays the
reference (and the path of the twice-differentiable torch renderer); tests/test_render.py checks
that both agree.

R = Rx(rx) Ry(ry) Rz(rz), as in ``warpdrr.geometry.euler_to_matrix``.
"""

import warp as wp

# Per-pose adjoint of the ray march: 9 entries of dL/dR (row-major) then 3 of dL/dt.
POSE_ADJOINT_SIZE = 12
vec12 = wp.types.vector(length=POSE_ADJOINT_SIZE, dtype=wp.float32)

# Hand-written chain rule below: Warp need not generate (and compile) adjoints for this module.
wp.set_module_options({"enable_backward": False})
_DEG = wp.constant(0.017453292519943295)  # pi / 180


@wp.func
def _rx(c: float, s: float):
    return wp.mat33(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)


@wp.func
def _ry(c: float, s: float):
    return wp.mat33(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)


@wp.func
def _rz(c: float, s: float):
    return wp.mat33(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)


@wp.func
def _cos_sin(poses: wp.array2d(dtype=wp.float32), b: int):
    """Cosines and sines of pose b's three angles (degrees in the pose)."""
    a = wp.vec3(poses[b, 0], poses[b, 1], poses[b, 2]) * _DEG
    return wp.vec3(wp.cos(a[0]), wp.cos(a[1]), wp.cos(a[2])), wp.vec3(wp.sin(a[0]), wp.sin(a[1]), wp.sin(a[2]))


@wp.func
def _frobenius(a: wp.mat33, b: wp.mat33):
    total = float(0.0)
    for n in range(3):
        for m in range(3):
            total += a[n, m] * b[n, m]
    return total


@wp.func
def pose_rt(poses: wp.array2d(dtype=wp.float32), b: int):
    """(R, t) of pose b: R = Rx Ry Rz of poses[b, :3] (degrees), t = poses[b, 3:] (mm)."""
    c, s = _cos_sin(poses, b)
    return _rx(c[0], s[0]) * _ry(c[1], s[1]) * _rz(c[2], s[2]), wp.vec3(poses[b, 3], poses[b, 4], poses[b, 5])


@wp.kernel
def pose_gradient(
    poses: wp.array2d(dtype=wp.float32),
    partials: wp.array3d(dtype=wp.float32),
    grad_poses: wp.array2d(dtype=wp.float32),
):
    """One block per pose (launched tiled): sum the pose adjoint's per-block partials (dL/dR
    row-major, then dL/dt), thread ``lane`` taking blocks lane, lane + block_dim, ... in order and a
    block-wide tile sum adding the threads' sums, so the result is deterministic; then chain dL/dR
    to the three angles (per degree). A single thread adding hundreds of blocks' partials would take
    about 24 us at 200 x 200, batch 1."""
    b, lane = wp.tid()
    own = vec12()
    block = lane
    while block < partials.shape[1]:
        for n in range(POSE_ADJOINT_SIZE):
            own[n] += partials[b, block, n]
        block += wp.block_dim()
    sums = wp.tile_sum(wp.tile(own), axis=1)
    g = vec12()
    for n in range(POSE_ADJOINT_SIZE):  # every thread, as tile operations need the whole block
        g[n] = wp.tile_extract(sums, n)
    if lane != 0:  # the chain rule is one thread's work
        return
    grad_r = wp.mat33(g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8])
    c, s = _cos_sin(poses, b)
    cx, cy, cz = c[0], c[1], c[2]
    sx, sy, sz = s[0], s[1], s[2]
    rx, ry, rz = _rx(cx, sx), _ry(cy, sy), _rz(cz, sz)
    # d/da of each factor is the factor at a + 90 deg with its constant row and column zeroed.
    drx = wp.mat33(0.0, 0.0, 0.0, 0.0, -sx, -cx, 0.0, cx, -sx)
    dry = wp.mat33(-sy, 0.0, cy, 0.0, 0.0, 0.0, -cy, 0.0, -sy)
    drz = wp.mat33(-sz, -cz, 0.0, cz, -sz, 0.0, 0.0, 0.0, 0.0)
    grad_poses[b, 0] = _frobenius(grad_r, drx * ry * rz) * _DEG
    grad_poses[b, 1] = _frobenius(grad_r, rx * dry * rz) * _DEG
    grad_poses[b, 2] = _frobenius(grad_r, rx * ry * drz) * _DEG
    grad_poses[b, 3] = g[9]
    grad_poses[b, 4] = g[10]
    grad_poses[b, 5] = g[11]


@wp.kernel
def clear_if_not_finite(poses: wp.array2d(dtype=wp.float32), all_finite: wp.array(dtype=wp.int32)):
    """One thread per pose: sets ``all_finite[0]`` (which the caller sets to 1) to 0 if pose b holds a NaN
    or an infinity. Threads only ever store 0, so no atomics are needed.

    On CUDA the renderer points ``all_finite`` at pinned host memory, so the answer needs no copy back.
    """
    b = wp.tid()
    for n in range(6):
        if not wp.isfinite(poses[b, n]):
            all_finite[0] = 0
