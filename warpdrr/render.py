"""The one public renderer: ``render(volume, pose, geometry)``.

Two backends compute the same function (same rays, same sample lattice, same trilinear interpolant):

* ``"warp"`` (default): the Warp kernels in ``warpdrr/kernels``, bridged to torch autograd by
  ``_WarpDRR``. Fast, first derivatives only (Warp has no double backward).
* ``"torch"``: :func:`render_reference`, plain torch ops, differentiable to any order; the tests use it
  to cross-check the kernels, and learned similarities that need a second derivative of the image
  with respect to the pose use it for that path. Much slower and memory-hungry.

The two agree to float32 rounding (about 1e-5 relative on pelvis DRRs; see tests/test_render.py).
"""

from __future__ import annotations

import functools
import threading
import weakref

import torch
import warp as wp

from . import kernels
from .geometry import Geometry, Volume, check_pose, check_spacing, nonfinite_rows, pose_to_rt

__all__ = ["render", "render_channels", "render_reference", "ray_directions"]

# Occupancy cells of this many voxels per side for empty-space skipping (measured: bench/drr_speed.py).
DEFAULT_CELL = 8

_wp_initialised = False


def _warp_device(device: torch.device) -> str:
    global _wp_initialised
    if not _wp_initialised:
        wp.init()
        _wp_initialised = True
    if device.type == "cpu":
        return "cpu"
    if device.type == "cuda":
        return f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}"
    raise ValueError(f"render supports 'cpu' and 'cuda' devices, got {device}")


class _Launcher:
    """Launches kernels on torch's current stream for ``device`` and wraps torch tensors as Warp
    arrays that share memory (no copies)."""

    def __init__(self, device: torch.device):
        self.wp_device = _warp_device(device)
        # torch's current stream (None on the CPU) and the wp.Stream wrapping it.
        self.torch_stream = torch.cuda.current_stream(device) if device.type == "cuda" else None
        self.stream = _warp_stream(self.torch_stream) if self.torch_stream is not None else None

    @staticmethod
    def array(t: torch.Tensor, dtype=None):
        """A Warp descriptor of ``t`` (its address, shape and strides; a bare descriptor rather than a
        wp.array: a third of the host cost per launch), shared by every tensor with the same ones.
        Sharing lets ``launch`` skip re-setting an argument a recorded launch already holds: the
        volume's, and often a new tensor's that the caching allocator placed where the last one was."""
        key = (t.data_ptr(), t.shape, t.stride(), t.dtype, t.device, dtype)
        descriptor = _descriptors.get(key)
        if descriptor is None:
            if len(_descriptors) >= 256:  # addresses come and go: keep the recent ones
                _descriptors.clear()
            descriptor = wp.from_torch(t, dtype=dtype, requires_grad=False, return_ctype=True)
            # from_torch's descriptor keeps its tensor alive; a shared one must not, or the cache (and
            # each recorded launch's last arguments) would keep every tensor it ever saw allocated. A
            # descriptor is only passed for a live tensor at its address, held by the caller through
            # the launch.
            descriptor._ref = None
            _descriptors[key] = descriptor
        return descriptor

    def launch(self, kernel, dim: tuple, inputs: list, block_dim: int | None = None):
        """Launch ``kernel`` over ``dim`` threads (tiled in blocks of ``block_dim`` when given).

        ``inputs`` are the kernel's arguments as Warp descriptors (arrays from :meth:`array`,
        textures from ``__ctype__()``), Python floats and Warp vectors. The first launch of a
        (kernel, device, dim, block) is recorded (``record_cmd``); later ones replay the record with
        the new arguments: wp.launch re-validates and re-packs every argument each call, which
        measured half the host time of a batch-1 render.
        """
        key = (kernel, self.wp_device, dim, block_dim)
        with _recorded_lock:
            recorded = _recorded_launches.get(key)
            if recorded is None:
                if len(_recorded_launches) >= 64:  # many image sizes or batches: keep the recent ones
                    _recorded_launches.clear()
                # The record keeps the vector objects it is given and later re-initialises them in
                # place with each call's values: it gets copies, or a vector a caller still holds
                # (the forward's, saved for its backward) would take another call's values.
                owned = [type(value)(value) if wp.types.type_is_vector(type(value)) else value for value in inputs]
                if block_dim is None:
                    command = wp.launch(kernel, dim=dim, inputs=owned, device=self.wp_device, record_cmd=True)
                else:
                    command = wp.launch_tiled(
                        kernel, dim=dim, inputs=owned, block_dim=block_dim, device=self.wp_device, record_cmd=True
                    )
            else:
                command, held = recorded
                # An argument that is the very object the record holds (kept alive by it, so its
                # identity cannot be reused) is already set.
                for index, value in enumerate(inputs):
                    if value is not held[index]:
                        command.set_param_at_index_from_ctype(index, value)
            _recorded_launches[key] = (command, inputs)
            # CUDA copies the arguments when the launch is queued and CPU kernels run before this
            # returns, so the next caller may overwrite them once the lock is released.
            command.launch(self.stream)


# (kernel, Warp device, launch dims, block size) -> (wp.Launch, the arguments it holds). The lock keeps
# one thread's arguments from being replaced by another's between setting them and launching
# (autograd runs backward on its own thread).
_recorded_launches: dict = {}
_recorded_lock = threading.Lock()

# (address, shape, strides, torch dtype, device, Warp dtype) -> descriptor (see _Launcher.array).
_descriptors: dict = {}


# (device index, CUDA stream handle) -> wp.Stream wrapping torch's stream. A fresh wp.Stream per call
# (wp.stream_from_torch) registers and unregisters the handle with Warp each time, and a
# wp.ScopedStream around the launches adds a context push, an event record and a stream wait: per-call
# host work that bounds a batch-1 render. The torch stream is kept alive by the entry.
_stream_cache: dict = {}


def _warp_stream(torch_stream: torch.cuda.Stream):
    key = (torch_stream.device.index, torch_stream.cuda_stream)
    stream = _stream_cache.get(key)
    if stream is None:
        if len(_stream_cache) >= 16:  # a program that makes streams on the fly does not keep them all alive
            _stream_cache.clear()
        stream = wp.stream_from_torch(torch_stream)
        _stream_cache[key] = stream
    return stream


# id(padded values) -> (weak reference to them, texture, its descriptor). The padded copy is the Volume's cache entry,
# rebuilt whenever the values change (see Volume._padded_values), so its identity says whether a
# texture is current; a data pointer and version counter would not (a new tensor can reuse a freed
# one's address at version 0 and would be served the old volume's texture).
_texture_cache: dict = {}
_PLACEHOLDER_KEY = "placeholder"


def _texture(values: torch.Tensor | None, padded: torch.Tensor | None, wp_device: str):
    """A zero-bordered, linearly filtered wp.Texture3D of ``values`` and its kernel-argument
    descriptor, cached while ``padded`` (the volume's padded copy of the same values) is alive and
    current. The caller holds the texture until its launches are queued.

    ``values=None`` gives a 1-voxel placeholder for launches that do not sample a texture.
    """
    key = (wp_device, _PLACEHOLDER_KEY) if values is None else (wp_device, id(padded))
    entry = _texture_cache.get(key)
    if entry is not None and (values is None or entry[0]() is padded):
        return entry[1], entry[2]
    data = wp.zeros((1, 1, 1), dtype=wp.float32, device=wp_device) if values is None else wp.from_torch(values)
    texture = wp.Texture3D(
        data,
        filter_mode=wp.TextureFilterMode.LINEAR,
        address_mode=wp.TextureAddressMode.BORDER,
        normalized_coords=False,
        device=wp_device,
    )
    if len(_texture_cache) > 8:
        _texture_cache.clear()
    descriptor = texture.__ctype__()
    _texture_cache[key] = (None if values is None else weakref.ref(padded), texture, descriptor)
    return texture, descriptor


@functools.lru_cache(maxsize=64)
def _vector(values: tuple):
    """The wp.vec3 or wp.vec4 of ``values``, one object per value, so a recorded launch sees it is
    already set."""
    return wp.vec3(*values) if len(values) == 3 else wp.vec4(*values)


def _ray_args(spacing_xyz, poses, geometry):
    """The ray and pose arguments every ray-march kernel takes, in the kernels' order (``poses`` a
    Warp descriptor of the (B, 6) float32 poses): spacing, poses, sid, sdd, the detector's
    (pixel_size, pixel_size_y, x0, y0) as one vec4, step."""
    detector = (geometry.pixel_size, geometry.pixel_size_y, geometry.x0, geometry.y0)
    return [
        _vector(spacing_xyz),
        poses,
        float(geometry.sid),
        float(geometry.sdd),
        _vector(tuple(float(v) for v in detector)),
        float(geometry.step),
    ]


# CUDA launches with at most this many rays per SM split each ray into segments of kernels.SEGMENT
# samples, a thread per (ray, segment): fewer rays leave most of an SM's thread slots idle, and the
# launch takes as long as its longest rays (a batch-1 render of 128 x 128 rays fills 64 blocks of 256
# threads on 132 SMs). Measured: bench/results/drr_speed.md.
SPLIT_RAYS_PER_SM = 340


@functools.lru_cache(maxsize=16)
def _sm_count(device: torch.device) -> int:
    return torch.cuda.get_device_properties(device).multi_processor_count


def _segments(device: torch.device, rays: int, shape: tuple, spacing: tuple, step: float) -> int:
    """Segments per ray of a launch of ``rays`` rays (1: a thread per ray)."""
    if device.type != "cuda" or rays > SPLIT_RAYS_PER_SM * _sm_count(device):
        return 1
    return kernels.segments_per_ray(tuple(shape), tuple(spacing), float(step))


class _RayMarch:
    """The kernel launches of one volume, one float32 pose buffer (B, 6) and one geometry, with every
    tensor wrapped for Warp once, queued on ``launcher``'s stream.

    ``padded`` is the volume's values with ``kernels.VOLUME_PAD`` zero voxels on every side (what the
    samplers read); ``spacing`` is in mm along the volume's axes (0, 1, 2). :class:`_WarpDRR` makes
    one per call; :class:`warpdrr.GraphedRenderer` one over its fixed buffers, which it captures in
    CUDA graphs. Holds the texture (``sampler="texture"``) while its launches may still read it.
    """

    def __init__(self, launcher, values, padded, empty_space, spacing, poses, geometry, cell, skip_empty, sampler):
        a = launcher.array
        self.launcher = launcher
        self.batch = poses.shape[0]
        self.threads = kernels.pixel_threads(geometry.height, geometry.width)
        rays = self.batch * geometry.height * geometry.width
        self.segments = _segments(values.device, rays, values.shape, spacing, geometry.step)
        self.cell = float(cell)
        self.skip_empty = skip_empty
        self.sampler = sampler
        self.poses = a(poses)
        self.padded, self.empty_space = a(padded), a(empty_space)
        self.texture, self.texture_d = _texture(values if sampler == "texture" else None, padded, launcher.wp_device)
        self.ray_args = _ray_args((spacing[2], spacing[1], spacing[0]), self.poses, geometry)

    def image(self, out: torch.Tensor, split: bool = False, segment_sums: torch.Tensor | None = None) -> None:
        """Queue the ray march writing the (B, H, W) float32 line integrals into ``out``.

        ``split``: a small launch (``self.segments`` > 1) runs a thread per (ray, segment) and a second
        kernel adding the segments' sums: less GPU time, but a second launch and a buffer, and pixels
        equal to float rounding rather than bit for bit (kernels.raymarch, "Segments"). For CUDA-graph
        replays. ``segment_sums`` is that buffer (``segment_sums_shape``), made here if not given.
        """
        launcher, a = self.launcher, self.launcher.array
        volume_args = [self.padded, self.texture_d, self.empty_space, self.cell]
        if not (split and self.segments > 1):
            launcher.launch(
                kernels.forward_kernel(self.sampler, self.skip_empty),
                (self.batch, self.threads),
                volume_args + self.ray_args + [a(out)],
            )
            return
        if segment_sums is None:
            segment_sums = torch.empty(self.segment_sums_shape, dtype=torch.float32, device=out.device)
        sums_d, out_d = a(segment_sums), a(out)
        launcher.launch(
            kernels.forward_segments_kernel(self.sampler, self.skip_empty),
            (self.batch, self.segments, self.threads),
            volume_args + self.ray_args + [sums_d, out_d],
        )
        launcher.launch(kernels.sum_segments, (self.batch, self.threads), [sums_d, self.ray_args[-1], out_d])

    @property
    def segment_sums_shape(self) -> tuple:
        """Shape of a split forward's float32 buffer of segment sums: every segment but the first,
        whose sums the image buffer holds until they are added up."""
        return (self.batch, self.segments - 1, self.threads)

    @property
    def _adjoint_block(self) -> int:
        return kernels.ADJOINT_BLOCK if self.launcher.wp_device != "cpu" else 1

    @property
    def adjoint_partials_shape(self) -> tuple:
        """Shape of the pose adjoint's float32 buffer of per-block partial sums."""
        block = self._adjoint_block
        blocks = (self.threads + block - 1) // block * self.segments
        return (self.batch, blocks, kernels.POSE_ADJOINT_SIZE)

    def pose_gradient(
        self,
        grad_image: torch.Tensor,
        partials: torch.Tensor | None = None,
        grad_pose: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Queue dL/dpose (B, 6) float32 for dL/dimage ``grad_image`` (B, H, W float32 contiguous);
        returns ``grad_pose``, the (B, 6) float32 buffer it writes (made here if not given), as is
        ``partials`` (``adjoint_partials_shape``). CUDA-graph captures pass both, so that the graphs
        allocate nothing (see warpdrr.GraphedRenderer).

        Deterministic: each block's partial sums are added in a fixed order (no float atomics). A
        small launch marches its rays in ``self.segments`` segments, a block per (pixel block,
        segment), which only adds partials (no extra launch).
        """
        launcher, a = self.launcher, self.launcher.array
        device = grad_image.device
        if partials is None:
            partials = torch.empty(self.adjoint_partials_shape, dtype=torch.float32, device=device)
        if grad_pose is None:
            grad_pose = torch.empty((self.batch, 6), dtype=torch.float32, device=device)
        partials_d = a(partials)
        block = self._adjoint_block
        launcher.launch(
            kernels.pose_adjoint_kernel(self.skip_empty),
            (self.batch, partials.shape[1]),
            [self.padded, self.empty_space, self.cell] + self.ray_args + [a(grad_image), partials_d],
            block_dim=block,
        )
        launcher.launch(kernels.pose_gradient, (self.batch,), [self.poses, partials_d, a(grad_pose)], block_dim=block)
        return grad_pose

    def volume_gradient(self, values: torch.Tensor, grad_image: torch.Tensor) -> torch.Tensor:
        """Queue dL/dvalues (D, H, W) float32 for ``grad_image``; ``values`` (unpadded, contiguous)
        gives the shape. Float atomics: summation order, and so the last bits, vary between runs."""
        a = self.launcher.array
        grad_values = torch.zeros_like(values)
        self.launcher.launch(
            kernels.drr_volume_adjoint,
            (self.batch, self.threads),
            [a(values)] + self.ray_args + [a(grad_image), a(grad_values)],
        )
        return grad_values


class _WarpDRR(torch.autograd.Function):
    """Image (B, H, W) from values and pose (B, 6). Backward: hand-written Warp adjoints.

    Gradients flow to ``values`` only (``padded`` is its padded copy, see :class:`_RayMarch`). Each
    ray-march thread turns its pose into (R, t) itself, and the adjoint's dL/dR, dL/dt become dL/dpose
    in a Warp kernel (``kernels.pose``), not in torch: a batch-1 call is bound by per-call work, and
    torch would need some thirty launches for it. For the same reason each tensor is wrapped for Warp
    at most once per call, through descriptors shared between calls (``_Launcher.array``).
    """

    @staticmethod
    def forward(ctx, values, padded, pose, empty_space, spacing, geometry, cell, skip_empty, sampler, finite_test):
        values_c = values.detach().contiguous()
        pose32 = pose.detach().to(torch.float32).contiguous()
        shape = (pose32.shape[0], geometry.height, geometry.width)
        image = torch.empty(shape, dtype=torch.float32, device=values.device)
        march = _RayMarch(
            _Launcher(values.device), values_c, padded, empty_space, spacing, pose32, geometry, cell, skip_empty, sampler
        )
        finite_test.queue(march.launcher, march.batch, march.poses)
        march.image(image)
        ctx.save_for_backward(values_c, padded, pose32, empty_space)
        # The march (its launcher and the descriptors of the saved tensors, valid while ctx holds
        # them) is kept for the backward: on CUDA autograd runs it on its device thread, where the
        # same Python took 3x as long as on the calling thread (bench/results/drr_speed.md). The
        # backward is queued on the forward's stream, which is also the stream autograd makes current
        # for it.
        ctx.march = march
        ctx.pose_dtype = pose.dtype
        return image

    @staticmethod
    def backward(ctx, grad_image):
        values_c, padded, pose32, empty_space = ctx.saved_tensors  # also autograd's in-place check
        # Contiguous float32 (an incoming gradient may be expanded or of the pose's dtype); only read.
        grad_image = grad_image.to(torch.float32).contiguous()
        grad_values = grad_pose = None
        if ctx.needs_input_grad[2]:
            grad_pose = ctx.march.pose_gradient(grad_image).to(ctx.pose_dtype)
        if ctx.needs_input_grad[0]:
            grad_values = ctx.march.volume_gradient(values_c, grad_image)
        return grad_values, None, grad_pose, None, None, None, None, None, None, None


def _check_scene(volume: Volume, geometry: Geometry) -> None:
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
    if not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")


def _check_inputs(volume: Volume, pose: torch.Tensor, geometry: Geometry, finite: bool = True) -> None:
    _check_scene(volume, geometry)
    if isinstance(pose, torch.Tensor) and pose.device != volume.device:
        raise ValueError(
            f"pose is on {pose.device} but the volume is on {volume.device}: move one with .to(device)"
        )
    check_pose(pose, finite=finite)


def _check_march_options(sampler: str, cell: int) -> None:
    if sampler not in ("exact", "texture"):
        raise ValueError(f"unknown sampler {sampler!r}: choose 'exact' or 'texture'")
    if not isinstance(cell, int) or cell < 1:
        raise ValueError(f"cell must be a positive number of voxels, got {cell!r}")


def _volume_buffers(volume: Volume, cell: int, skip: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """What the ray march reads of ``volume``: its empty-space map (``Volume.empty_space``; a one-cell
    placeholder, never read, when not skipping) and its zero-padded values, both cached by the Volume
    until its values change."""
    if skip:
        empty_space = volume.empty_space(cell)
    else:
        empty_space = torch.zeros((1, 1, 1), dtype=torch.uint8, device=volume.device)
    return empty_space, volume._padded_values(kernels.VOLUME_PAD)


class _FiniteTest:
    """The NaN / infinity test of a call's poses, run by a kernel (``kernels.clear_if_not_finite``)
    on the float32 poses the ray march reads, so that a float64 pose beyond float32's range is caught
    too.

    On CUDA it is queued ahead of the ray march and its answer read once the march is queued. Testing
    first on the host (``bool(torch.isfinite(pose).all())``) would make the host wait for all earlier
    GPU work before queueing this call's, leaving the GPU idle through the call's host work; in torch
    the test is also five small operations and a copy. The kernel writes its answer straight into
    pinned host memory (CUDA maps pinned memory into the device's address space), so waiting on an
    event recorded after it is all the host does. On the CPU the kernel has run when the launch
    returns.

    One per thread and device: each call reads the answer before it returns, so the next call on the
    same thread may reuse the flag.
    """

    def __init__(self, device: torch.device):
        on_cuda = device.type == "cuda"
        self.flag = torch.ones(1, dtype=torch.int32, pin_memory=on_cuda)
        self.host_view = self.flag.numpy()
        # A descriptor is a bare pointer, shape and strides: on CUDA the kernel writes through the
        # pinned buffer's host address, which is also its device address (unified addressing).
        self.descriptor = _Launcher.array(self.flag)
        self.event = torch.cuda.Event() if on_cuda else None

    def queue(self, launcher: "_Launcher", batch: int, poses) -> None:
        """Queue the test of ``batch`` float32 poses (a Warp descriptor) on the launcher's stream."""
        self.host_view[0] = 1
        launcher.launch(kernels.clear_if_not_finite, batch, [poses, self.descriptor])
        if self.event is not None:
            self.event.record(launcher.torch_stream)

    def raise_unless_finite(self, pose: torch.Tensor) -> None:
        """Raise ValueError naming the rows of ``pose`` that are not finite (in float32)."""
        if self.event is not None:
            self.event.synchronize()
        if self.host_view[0] != 1:
            check_pose(pose)  # raises for a NaN or infinity, naming the rows
            raise ValueError(
                f"pose has values beyond float32's range (|value| > {torch.finfo(torch.float32).max:.3g}; "
                f"batch rows {nonfinite_rows(pose.to(torch.float32))}), which the kernels compute in"
            )


_finite_tests = threading.local()


def _finite_test(device: torch.device) -> _FiniteTest:
    tests = getattr(_finite_tests, "by_device", None)
    if tests is None:
        tests = _finite_tests.by_device = {}
    test = tests.get(device)
    if test is None:
        test = tests[device] = _FiniteTest(device)
    return test


def render(
    volume: Volume,
    pose: torch.Tensor,
    geometry: Geometry,
    *,
    backend: str = "warp",
    skip_empty: bool = True,
    cell: int = DEFAULT_CELL,
    sampler: str = "exact",
) -> torch.Tensor:
    """Render DRRs of ``volume`` at ``pose`` under ``geometry``.

    Args:
        volume: attenuation per mm on a voxel grid (see :class:`warpdrr.Volume` for its frame).
        pose: (B, 6) tensor (rx, ry, rz in degrees; tx, ty, tz in mm) mapping volume coordinates into
            the camera frame, ``p_cam = R p_vol + t``, ``R = Rx(rx) Ry(ry) Rz(rz)``. The device of
            ``pose`` picks the device ("cpu" or "cuda"); the volume must already be there.
        geometry: the C-arm (see :class:`warpdrr.Geometry`).
        backend: ``"warp"`` (fast kernels) or ``"torch"`` (reference, twice differentiable).
        skip_empty: skip cells whose voxels are all zero (exact; warp backend only, and
            only when the volume's values do not require grad).
        cell: empty-space cell size in voxels.
        sampler: ``"exact"`` (trilinear from 8 loads, the function the gradients differentiate) or
            ``"texture"`` (forward reads a wp.Texture3D: hardware filtering on CUDA, faster, images
            within ~1e-3 relative of exact because the hardware keeps 8 fractional weight bits;
            gradients stay those of the exact interpolant). Warp backend only.

    Returns:
        (B, H, W) float32 line integrals sum(mu * step) (dimensionless), row 0 at the detector's
        -y edge. Differentiable with respect to ``pose`` and to ``volume.values`` if it requires grad.
        Poses in a batch are independent: each image depends only on its own pose.

    Raises:
        TypeError / ValueError naming the problem for a wrong type, shape, dtype, device or option,
        and for a NaN or infinite pose (also one beyond float32's range, which the kernels compute
        in). A kernel runs that last test ahead of the ray march; on CUDA its answer is read after
        the kernels are queued (so the host need not wait for earlier GPU work), and the call still
        raises before returning.
    """
    if backend == "torch":
        return render_reference(volume, pose, geometry)  # which checks its inputs itself
    if backend != "warp":
        raise ValueError(f"unknown backend {backend!r}: choose 'warp' or 'torch'")
    _check_inputs(volume, pose, geometry, finite=False)  # the kernels test the values (_FiniteTest)
    _check_march_options(sampler, cell)
    skip = bool(skip_empty) and not volume.values.requires_grad
    empty_space, padded = _volume_buffers(volume, cell, skip)
    finite_test = _finite_test(pose.device)
    image = _WarpDRR.apply(
        volume.values, padded, pose, empty_space, volume.spacing, geometry, cell, skip, sampler, finite_test
    )
    # The kernels may already have run on a bad pose: a non-finite ray has no samples (see
    # kernels.raymarch.ray_samples), and the image is dropped here.
    finite_test.raise_unless_finite(pose)
    return image


def render_channels(
    channels: torch.Tensor,
    spacing,
    pose: torch.Tensor,
    geometry: Geometry,
    *,
    skip_empty: bool = True,
    cell: int = DEFAULT_CELL,
) -> torch.Tensor:
    """Line integrals of several volumes on one grid at once: ``(B, C, H, W)`` from ``(C, D, H, W)``.

    Channel c of the result is, to float rounding, ``render(Volume(channels[c], spacing), pose,
    geometry)``: the same rays, sample lattice and trilinear interpolant. The ray march carries four
    channels per sample (one march per ray for each group of up to four channels), so C channels cost
    about ceil(C / 4) renders rather than C. For material densities (a radiograph simulator) and
    label maps (one channel per structure).

    Not differentiable: forward only, the result does not require grad. Use :func:`render` per
    channel for gradients.

    Args:
        channels: (C, D, H, W) float32 tensor on the pose's device, finite; each channel is a volume
            in :class:`warpdrr.Volume`'s frame and storage convention (e.g. attenuation per mm).
        spacing: voxel size in mm along axes (0, 1, 2) of each channel (three positive numbers).
        pose: (B, 6) tensor (rx, ry, rz in degrees; tx, ty, tz in mm), as for :func:`render`.
        geometry: the C-arm (see :class:`warpdrr.Geometry`).
        skip_empty: skip cells where every channel of a group of four is zero (exact).
        cell: empty-space cell size in voxels.

    Returns:
        (B, C, H, W) float32 line integrals sum(value * step), row 0 at the detector's -y edge.

    Raises:
        TypeError / ValueError naming the problem for a wrong type, shape, dtype, device or option,
        non-finite values, or a NaN or infinite pose (as :func:`render`).
    """
    _check_channels(channels, pose)
    spacing = check_spacing(spacing)
    if not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a warpdrr.Geometry, got {type(geometry).__name__}")
    check_pose(pose, finite=False)  # the kernels test the values (_FiniteTest)
    _check_march_options("exact", cell)
    launcher = _Launcher(pose.device)
    a = launcher.array
    pose32 = pose.detach().to(torch.float32).contiguous()
    poses = a(pose32)
    finite_test = _finite_test(pose.device)
    finite_test.queue(launcher, pose32.shape[0], poses)
    count = channels.shape[0]
    image = torch.empty((pose32.shape[0], count, geometry.height, geometry.width), dtype=torch.float32, device=pose.device)
    image_d = a(image)
    ray_args = _ray_args((spacing[2], spacing[1], spacing[0]), poses, geometry)
    threads = kernels.pixel_threads(geometry.height, geometry.width)
    skip = bool(skip_empty)
    kernel = kernels.forward_channels_kernel(skip)
    group_size = kernels.CHANNELS_PER_MARCH
    # The buffers of every group are held until all launches are queued (CUDA runs them later).
    held = []
    for first in range(0, count, group_size):
        padded, empty_space = _channel_buffers(channels[first : first + group_size], spacing, cell, skip)
        held.append((padded, empty_space))
        launcher.launch(
            kernel,
            (pose32.shape[0], threads),
            [a(padded, wp.vec4), a(empty_space), float(cell)] + ray_args + [first, image_d],
        )
    finite_test.raise_unless_finite(pose)
    return image


def _check_channels(channels, pose) -> None:
    if not isinstance(channels, torch.Tensor):
        raise TypeError(f"channels must be a (C, D, H, W) float32 torch tensor, got {type(channels).__name__}")
    if channels.ndim != 4:
        raise ValueError(f"channels must have shape (C, D, H, W), got {tuple(channels.shape)}")
    if channels.numel() == 0:
        raise ValueError(f"channels is empty: shape {tuple(channels.shape)}")
    if channels.dtype != torch.float32:
        raise TypeError(f"channels must be float32, got {channels.dtype}; cast explicitly")
    if isinstance(pose, torch.Tensor) and pose.device != channels.device:
        raise ValueError(f"pose is on {pose.device} but channels are on {channels.device}: move one with .to(device)")
    if not bool(torch.isfinite(channels).all()):
        raise ValueError("channels contain NaN or infinity")


def _channel_buffers(group: torch.Tensor, spacing, cell: int, skip: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """What the four-channel march reads of up to four channels (C, D, H, W): their values as one
    zero-padded (D + 2 pad, H + 2 pad, W + 2 pad, 4) float32 tensor (missing channels zero), and the
    empty-space map of their union (a one-cell placeholder, never read, when not skipping)."""
    pad = kernels.VOLUME_PAD
    count, depth, height, width = group.shape
    with torch.no_grad():
        padded = torch.zeros(
            (depth + 2 * pad, height + 2 * pad, width + 2 * pad, kernels.CHANNELS_PER_MARCH),
            dtype=torch.float32,
            device=group.device,
        )
        padded[pad:-pad, pad:-pad, pad:-pad, :count] = group.detach().permute(1, 2, 3, 0)
        if skip:
            union = (group.detach() != 0).any(0).to(torch.float32)
            empty_space = Volume(union, spacing).empty_space(cell)
        else:
            empty_space = torch.zeros((1, 1, 1), dtype=torch.uint8, device=group.device)
    return padded, empty_space


def ray_directions(geometry: Geometry, dtype=torch.float32, device=None) -> torch.Tensor:
    """(H, W, 3) unit vectors in the camera frame from the source to each pixel centre (see
    :class:`warpdrr.Geometry` for where the centres are)."""
    j = torch.arange(geometry.width, dtype=dtype, device=device)
    i = torch.arange(geometry.height, dtype=dtype, device=device)
    x = (j - (geometry.width - 1) / 2) * geometry.pixel_size + geometry.x0
    y = (i - (geometry.height - 1) / 2) * geometry.pixel_size_y + geometry.y0
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    d = torch.stack([xx, yy, torch.full_like(xx, geometry.sdd)], -1)
    return d / d.norm(dim=-1, keepdim=True)


def _trilinear_reference(values: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Trilinear interpolation with zero padding at continuous indices u (..., 3) = (x, y, z)."""
    D, H, W = values.shape
    base = torch.floor(u.detach())
    frac = u - base
    base = base.long()
    flat = values.reshape(-1)
    total = 0
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                ix, iy, iz = base[..., 0] + dx, base[..., 1] + dy, base[..., 2] + dz
                inside = (ix >= 0) & (iy >= 0) & (iz >= 0) & (ix < W) & (iy < H) & (iz < D)
                index = (iz.clamp(0, D - 1) * H + iy.clamp(0, H - 1)) * W + ix.clamp(0, W - 1)
                v = flat[index] * inside
                wx = frac[..., 0] if dx else 1 - frac[..., 0]
                wy = frac[..., 1] if dy else 1 - frac[..., 1]
                wz = frac[..., 2] if dz else 1 - frac[..., 2]
                total = total + v * wx * wy * wz
    return total


def render_reference(volume: Volume, pose: torch.Tensor, geometry: Geometry, max_samples: int = 2**24) -> torch.Tensor:
    """Pure-torch DRR with exactly the kernels' ray model; differentiable to any order.

    Computes in ``pose.dtype`` (float64 poses give a float64 image from the float32 volume values cast
    up). ``max_samples`` bounds the samples evaluated at once (memory), by splitting the batch.
    """
    _check_inputs(volume, pose, geometry)
    dtype = pose.dtype
    values = volume.values.to(dtype)
    D, H, W = volume.shape
    spacing_xyz = torch.tensor(volume.spacing[::-1], dtype=dtype, device=pose.device)
    grid = torch.tensor([W, H, D], dtype=dtype, device=pose.device)
    centre = (grid - 1) / 2
    directions = ray_directions(geometry, dtype, pose.device)  # (h, w, 3)
    source = torch.tensor([0.0, 0.0, -geometry.sid], dtype=dtype, device=pose.device)
    rotations, translations = pose_to_rt(pose)
    images = []
    rays = geometry.height * geometry.width
    for b in range(pose.shape[0]):
        R, t = rotations[b], translations[b]
        u0 = (R.T @ (source - t)) / spacing_xyz + centre  # (3,)
        du = (directions @ R) / spacing_xyz  # (h, w, 3): R^T d per ray
        with torch.no_grad():
            safe = torch.where(du.abs() > 1e-12, du, torch.full_like(du, 1e-12))
            s0, s1 = (-1 - u0) / safe, (grid - u0) / safe
            near = torch.minimum(s0, s1).amax(-1)
            far = torch.maximum(s0, s1).amin(-1)
            k_first = torch.ceil(near / geometry.step - 0.5)
            k_last = torch.floor(far / geometry.step - 0.5)
            count = (k_last - k_first + 1).clamp_min(0)
            n = int(count.max().item()) if rays else 0
        if n == 0:
            images.append(torch.zeros((geometry.height, geometry.width), dtype=dtype, device=pose.device))
            continue
        chunk = max(1, max_samples // n)
        flat_du = du.reshape(-1, 3)
        flat_k, flat_count = k_first.reshape(-1), count.reshape(-1)
        pieces = []
        for start in range(0, rays, chunk):
            sl = slice(start, start + chunk)
            offsets = torch.arange(n, dtype=dtype, device=pose.device)
            s = (flat_k[sl, None] + offsets + 0.5) * geometry.step  # (r, n)
            valid = offsets < flat_count[sl, None]
            u = u0 + s[..., None] * flat_du[sl, None, :]
            mu = _trilinear_reference(values, u) * valid
            pieces.append(mu.sum(-1) * geometry.step)
        images.append(torch.cat(pieces).reshape(geometry.height, geometry.width))
    return torch.stack(images)
