"""Warp kernels of the DRR ray march: forward image, pose backward, volume backward.

One source for CPU and CUDA. Nothing here knows about torch or poses as Euler angles: a pose arrives
as a rotation R and translation t (camera <- volume, mm); the torch bridge in ``warpdrr/render.py``
converts, launches and chains gradients.

Ray model (shared with the torch reference ``render_reference``): the ray of pixel (i, j) leaves the
source s = (0, 0, -sid) towards the pixel centre; samples sit at distances (k + 0.5) * step from the
source for every integer k whose sample lies inside the volume's support (the voxel box grown by one
voxel, where trilinear interpolation with zero padding reaches zero), and the pixel is
sum_k mu(q_k) * step. All volume-side work happens in continuous voxel-index space
u = R^T (p - t) / spacing + centre, with u = (x, y, z) = (axis 2, axis 1, axis 0).

Gradients are hand-written adjoints rather than Warp tape replays: a tape through a dynamic ray loop
is several times slower and needs float atomics for the pose. The pose adjoint reduces each pixel's
12 numbers (dI/dR, dI/dt) per pose with block-wide tile sums (deterministic); only the volume adjoint
scatters with atomics. The forward kernel can read the volume through a wp.Texture3D instead
(hardware trilinear filtering on CUDA: several times faster, but the hardware keeps only 8 fractional
bits of the interpolation weights, so images differ from the exact interpolant by ~1e-3 relative;
on CPU Warp filters in software, exactly). Empty-space skipping (an occupancy grid of cells of C voxels) is exact for the
image and the pose gradient, because a sample in an empty cell has all 8 trilinear neighbours zero.
"""

import warp as wp

# Warp's start-up banner and per-module load messages are noise in a library; warnings still show.
wp.config.log_level = wp.LOG_WARNING
# The adjoints below are hand-written, so Warp need not generate (and compile) its own.
wp.set_module_options({"enable_backward": False})

# Per-pose adjoint: 9 entries of dL/dR (row-major) then 3 of dL/dt.
POSE_ADJOINT_SIZE = 12
vec12 = wp.types.vector(length=POSE_ADJOINT_SIZE, dtype=wp.float32)


@wp.func
def voxel(values: wp.array3d(dtype=wp.float32), ix: int, iy: int, iz: int):
    """Voxel value with zero padding outside the grid (indices in x = axis 2, y = axis 1, z = axis 0)."""
    inside = ix >= 0 and iy >= 0 and iz >= 0 and ix < values.shape[2] and iy < values.shape[1] and iz < values.shape[0]
    result = float(0.0)
    if inside:
        result = values[iz, iy, ix]
    return result


@wp.func
def trilinear(values: wp.array3d(dtype=wp.float32), u: wp.vec3):
    x0 = wp.floor(u[0])
    y0 = wp.floor(u[1])
    z0 = wp.floor(u[2])
    fx = u[0] - x0
    fy = u[1] - y0
    fz = u[2] - z0
    ix = int(x0)
    iy = int(y0)
    iz = int(z0)
    c00 = voxel(values, ix, iy, iz) * (1.0 - fx) + voxel(values, ix + 1, iy, iz) * fx
    c10 = voxel(values, ix, iy + 1, iz) * (1.0 - fx) + voxel(values, ix + 1, iy + 1, iz) * fx
    c01 = voxel(values, ix, iy, iz + 1) * (1.0 - fx) + voxel(values, ix + 1, iy, iz + 1) * fx
    c11 = voxel(values, ix, iy + 1, iz + 1) * (1.0 - fx) + voxel(values, ix + 1, iy + 1, iz + 1) * fx
    c0 = c00 * (1.0 - fy) + c10 * fy
    c1 = c01 * (1.0 - fy) + c11 * fy
    return c0 * (1.0 - fz) + c1 * fz


@wp.func
def trilinear_gradient(values: wp.array3d(dtype=wp.float32), u: wp.vec3):
    """d mu / d u (per voxel-index unit) of the trilinear interpolant at u."""
    x0 = wp.floor(u[0])
    y0 = wp.floor(u[1])
    z0 = wp.floor(u[2])
    fx = u[0] - x0
    fy = u[1] - y0
    fz = u[2] - z0
    ix = int(x0)
    iy = int(y0)
    iz = int(z0)
    v000 = voxel(values, ix, iy, iz)
    v100 = voxel(values, ix + 1, iy, iz)
    v010 = voxel(values, ix, iy + 1, iz)
    v110 = voxel(values, ix + 1, iy + 1, iz)
    v001 = voxel(values, ix, iy, iz + 1)
    v101 = voxel(values, ix + 1, iy, iz + 1)
    v011 = voxel(values, ix, iy + 1, iz + 1)
    v111 = voxel(values, ix + 1, iy + 1, iz + 1)
    gx = (1.0 - fy) * (1.0 - fz) * (v100 - v000) + fy * (1.0 - fz) * (v110 - v010)
    gx += (1.0 - fy) * fz * (v101 - v001) + fy * fz * (v111 - v011)
    gy = (1.0 - fx) * (1.0 - fz) * (v010 - v000) + fx * (1.0 - fz) * (v110 - v100)
    gy += (1.0 - fx) * fz * (v011 - v001) + fx * fz * (v111 - v101)
    gz = (1.0 - fx) * (1.0 - fy) * (v001 - v000) + fx * (1.0 - fy) * (v101 - v100)
    gz += (1.0 - fx) * fy * (v011 - v010) + fx * fy * (v111 - v110)
    return wp.vec3(gx, gy, gz)


@wp.func
def scatter_trilinear(grad_values: wp.array3d(dtype=wp.float32), u: wp.vec3, weight: float):
    """Adjoint of trilinear(): add weight times each corner's interpolation weight into grad_values."""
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
def ray_direction(i: int, j: int, height: int, width: int, sid: float, sdd: float, pixel_size: float):
    """Unit direction (camera frame) from the source to the centre of pixel (row i, column j)."""
    x = (float(j) - 0.5 * float(width - 1)) * pixel_size
    y = (float(i) - 0.5 * float(height - 1)) * pixel_size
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
def cell_exit(u0: wp.vec3, du: wp.vec3, u: wp.vec3, cell: float):
    """Distance from the source at which the ray leaves the occupancy cell that holds point u."""
    s_exit = float(1.0e30)
    for a in range(3):
        c = wp.floor((u[a] + 1.0) / cell)
        if du[a] > 1.0e-12:
            s_exit = wp.min(s_exit, ((c + 1.0) * cell - 1.0 - u0[a]) / du[a])
        elif du[a] < -1.0e-12:
            s_exit = wp.min(s_exit, (c * cell - 1.0 - u0[a]) / du[a])
    return s_exit


@wp.func
def cell_is_empty(occupancy: wp.array3d(dtype=wp.uint8), u: wp.vec3, cell: float):
    cx = wp.clamp(int(wp.floor((u[0] + 1.0) / cell)), 0, occupancy.shape[2] - 1)
    cy = wp.clamp(int(wp.floor((u[1] + 1.0) / cell)), 0, occupancy.shape[1] - 1)
    cz = wp.clamp(int(wp.floor((u[2] + 1.0) / cell)), 0, occupancy.shape[0] - 1)
    return occupancy[cz, cy, cx] == wp.uint8(0)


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


@wp.kernel
def drr_forward(
    values: wp.array3d(dtype=wp.float32),
    texture: wp.Texture3D,
    use_texture: int,
    occupancy: wp.array3d(dtype=wp.uint8),
    cell: float,
    skip_empty: int,
    spacing: wp.vec3,
    rotations: wp.array(dtype=wp.mat33),
    translations: wp.array(dtype=wp.vec3),
    sid: float,
    sdd: float,
    pixel_size: float,
    step: float,
    image: wp.array3d(dtype=wp.float32),
):
    b, i, j = wp.tid()
    height = image.shape[1]
    width = image.shape[2]
    grid = wp.vec3(float(values.shape[2]), float(values.shape[1]), float(values.shape[0]))
    centre = 0.5 * (grid - wp.vec3(1.0, 1.0, 1.0))
    direction = ray_direction(i, j, height, width, sid, sdd, pixel_size)
    u0, du = ray_in_index_space(rotations[b], translations[b], direction, sid, spacing, centre)
    span = support_interval(u0, du, grid)
    k = int(wp.ceil(span[0] / step - 0.5))
    k_last = int(wp.floor(span[1] / step - 0.5))
    total = float(0.0)
    while k <= k_last:
        s = (float(k) + 0.5) * step
        u = u0 + s * du
        if skip_empty != 0 and cell_is_empty(occupancy, u, cell):
            k = wp.max(k + 1, int(wp.ceil(cell_exit(u0, du, u, cell) / step - 0.5)))
        else:
            if use_texture != 0:
                # Texel n is centred at n + 0.5 in unnormalised texture coordinates.
                total += wp.texture_sample(texture, u + wp.vec3(0.5, 0.5, 0.5), dtype=float)
            else:
                total += trilinear(values, u)
            k += 1
    image[b, i, j] = total * step


@wp.kernel
def drr_pose_adjoint(
    values: wp.array3d(dtype=wp.float32),
    occupancy: wp.array3d(dtype=wp.uint8),
    cell: float,
    skip_empty: int,
    spacing: wp.vec3,
    rotations: wp.array(dtype=wp.mat33),
    translations: wp.array(dtype=wp.vec3),
    sid: float,
    sdd: float,
    pixel_size: float,
    step: float,
    grad_image: wp.array3d(dtype=wp.float32),
    partials: wp.array3d(dtype=wp.float32),
):
    """Per-block partial sums of dL/dR (row-major) and dL/dt for pose b; launched tiled over pixels.

    For q_k = R^T (p_k - t): dI/dR[n, m] = step * sum_k (p_k - t)[n] * dmu/dq[m] and
    dI/dt = -step * R * sum_k dmu/dq, with dmu/dq = (dmu/du) / spacing.
    """
    b, block, lane = wp.tid()
    height = grad_image.shape[1]
    width = grad_image.shape[2]
    pixel = block * wp.block_dim() + lane
    contribution = vec12()
    if pixel < height * width:
        i = pixel // width
        j = pixel - i * width
        weight = grad_image[b, i, j] * step
        if weight != 0.0:
            rot = rotations[b]
            trans = translations[b]
            grid = wp.vec3(float(values.shape[2]), float(values.shape[1]), float(values.shape[0]))
            centre = 0.5 * (grid - wp.vec3(1.0, 1.0, 1.0))
            direction = ray_direction(i, j, height, width, sid, sdd, pixel_size)
            u0, du = ray_in_index_space(rot, trans, direction, sid, spacing, centre)
            span = support_interval(u0, du, grid)
            k = int(wp.ceil(span[0] / step - 0.5))
            k_last = int(wp.floor(span[1] / step - 0.5))
            grad_q_sum = wp.vec3()
            outer_sum = wp.mat33()
            arm0 = wp.vec3(0.0, 0.0, -sid) - trans
            while k <= k_last:
                s = (float(k) + 0.5) * step
                u = u0 + s * du
                if skip_empty != 0 and cell_is_empty(occupancy, u, cell):
                    k = wp.max(k + 1, int(wp.ceil(cell_exit(u0, du, u, cell) / step - 0.5)))
                else:
                    grad_q = wp.cw_div(trilinear_gradient(values, u), spacing)
                    grad_q_sum += grad_q
                    outer_sum += wp.outer(arm0 + s * direction, grad_q)
                    k += 1
            grad_t = -(rot * grad_q_sum) * weight
            for n in range(3):
                for m in range(3):
                    contribution[3 * n + m] = outer_sum[n, m] * weight
                contribution[9 + n] = grad_t[n]
    # wp.tile of a vector is a (12, block_dim) tile; summing axis 1 reduces over the block's pixels.
    total = wp.tile_sum(wp.tile(contribution), axis=1)
    wp.tile_store(partials[b, block], total)


@wp.kernel
def drr_volume_adjoint(
    values: wp.array3d(dtype=wp.float32),
    spacing: wp.vec3,
    rotations: wp.array(dtype=wp.mat33),
    translations: wp.array(dtype=wp.vec3),
    sid: float,
    sdd: float,
    pixel_size: float,
    step: float,
    grad_image: wp.array3d(dtype=wp.float32),
    grad_values: wp.array3d(dtype=wp.float32),
):
    """dL/dvalues by scattering every sample's trilinear weights (atomics; no empty-space skipping,
    since a zero voxel's own gradient is not zero)."""
    b, i, j = wp.tid()
    weight = grad_image[b, i, j] * step
    if weight != 0.0:
        height = grad_image.shape[1]
        width = grad_image.shape[2]
        grid = wp.vec3(float(values.shape[2]), float(values.shape[1]), float(values.shape[0]))
        centre = 0.5 * (grid - wp.vec3(1.0, 1.0, 1.0))
        direction = ray_direction(i, j, height, width, sid, sdd, pixel_size)
        u0, du = ray_in_index_space(rotations[b], translations[b], direction, sid, spacing, centre)
        span = support_interval(u0, du, grid)
        k = int(wp.ceil(span[0] / step - 0.5))
        k_last = int(wp.floor(span[1] / step - 0.5))
        while k <= k_last:
            s = (float(k) + 0.5) * step
            scatter_trilinear(grad_values, u0 + s * du, weight)
            k += 1
