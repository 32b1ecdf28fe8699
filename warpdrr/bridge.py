"""The Warp bridge: torch tensors in, Warp kernel launches on torch's stream, the structures the
kernels read, and autograd around them.

Path of the data: ``warpdrr.io`` / ``warpdrr.phantom`` make a :class:`warpdrr.Volume` (data only);
this module derives what the ray march reads from its values and launches the kernels of
``warpdrr.kernels``; :func:`warpdrr.render`, :func:`warpdrr.render_channels` and
:class:`warpdrr.GraphedRenderer` are built on it. Nothing here is needed to use warpdrr; it is the
interface those three (and benchmarks that look inside them) share.

Public interface:

* Launching. ``warp_device(device)``: the Warp device name of a torch device. ``Launcher(device)``:
  ``.array(tensor, dtype=None)`` wraps a tensor as a Warp array descriptor (its address, shape and
  strides; it does not keep the tensor alive, so the caller holds the tensor through the launch);
  ``.launch(kernel, dim, inputs, block_dim=None)`` launches on torch's current stream, replaying a
  recorded launch with new arguments after the first.
* What the march reads, derived from a values tensor and cached until the tensor changes (in place,
  or by ``.data`` / ``set_`` swaps; ``tensor_version`` says when): ``padded_values(values)``, the
  values with ``kernels.VOLUME_PAD`` zero voxels on every side; ``occupied_cells(values, cell)``,
  uint8 1 where a cell of ``cell`` voxels holds a sample that is not exactly zero;
  ``empty_space(values, cell)``, the uint8 Chebyshev distance in cells from each cell to the nearest
  occupied one (0 for an occupied cell, 255 at most), which skipping reads;
  ``march_buffers(values, cell, skip_empty, sampler)``: the three the ray march takes
  (:class:`MarchBuffers`: padded values, empty-space map, texture; placeholders for what a launch
  does not read).
* The ray march. ``RayMarch(launcher, values, buffers, spacing, poses, geometry, cell, skip_empty,
  sampler)``: the launches of one volume, one (B, 6) float32 pose buffer and one geometry
  (``.image``, ``.pose_gradient``, ``.volume_gradient``, and the buffer shapes they need);
  ``segments_for_launch(device, rays, shape, spacing, step)``: the policy that splits a small CUDA
  launch's rays into segments (``SPLIT_RAYS_PER_SM``, ``sm_count``).
* The pose test. ``finite_test(device)``: the per-thread :class:`FiniteTest`, a kernel that tests
  the float32 poses for NaN / infinity ahead of the march; its answer is read after the launches
  are queued (``raise_unless_finite``).
* Whole renders. ``march(volume, pose, geometry, *, skip_empty, cell, sampler, finite_test)``: the
  differentiable image (autograd through hand-written adjoints); ``march_channels(channels,
  spacing, pose, geometry, *, skip_empty, cell, finite_test)``: the forward-only multi-channel image.
  Both queue the pose test and leave reading its answer to the caller.
* Checks: ``check_march_options(sampler, cell, geometry)``, ``check_channels(channels, pose)``.
* ``DEFAULT_CELL``: the empty-space cell size (voxels) the renderers use by default.
"""

from __future__ import annotations

import functools
import threading
import weakref
from dataclasses import dataclass

import torch
import warp as wp

from . import kernels
from .geometry import Geometry, Volume, check_pose, nonfinite_rows

__all__ = [
    "DEFAULT_CELL",
    "SPLIT_RAYS_PER_SM",
    "FiniteTest",
    "Launcher",
    "MarchBuffers",
    "RayMarch",
    "check_channels",
    "as_device",
    "check_march_options",
    "empty_space",
    "finite_test",
    "march",
    "march_buffers",
    "march_channels",
    "occupied_cells",
    "padded_values",
    "segments_for_launch",
    "sm_count",
    "synchronize",
    "tensor_version",
    "warp_device",
]

# Empty-space cells of this many voxels per side: large enough that a ray's probes are few, small
# enough to fit the bone's outline (the speed benchmark compares cell sizes).
DEFAULT_CELL = 8

# --------------------------------------------------------------------------------------- launching

_wp_initialised = False


def _init_warp() -> None:
    global _wp_initialised
    if not _wp_initialised:
        wp.init()
        _wp_initialised = True


def warp_device(device: torch.device) -> str:
    """The Warp device name ("cpu", "cuda:N") of a torch device; initialises Warp on first use."""
    _init_warp()
    if device.type == "cpu":
        return "cpu"
    if device.type == "cuda":
        return f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}"
    raise ValueError(f"render supports 'cpu' and 'cuda' devices, got {device}")


class Launcher:
    """Launches kernels on torch's current stream for ``device`` and wraps torch tensors as Warp
    array descriptors that share their memory (no copies)."""

    def __init__(self, device: torch.device):
        self.wp_device = warp_device(device)
        # torch's current stream (None on the CPU) and the wp.Stream wrapping it.
        self.torch_stream = torch.cuda.current_stream(device) if device.type == "cuda" else None
        self.stream = _warp_stream(self.torch_stream) if self.torch_stream is not None else None

    @staticmethod
    def array(t: torch.Tensor, dtype=None):
        """A Warp array descriptor of ``t`` (its address, shape and strides), shared by every tensor
        with the same ones. ``dtype`` a Warp vector or matrix type takes ``t``'s last one or two axes
        as its elements; None takes ``t``'s own dtype.

        The descriptor is what a kernel argument is (``wp.array.__ctype__()``, which a recorded
        launch's ``set_param_at_index_from_ctype`` takes): passing it costs a third of the host time
        of passing a wp.array. It comes from a ``wp.array(ptr=...)`` over the tensor's memory, which
        neither owns nor references the tensor, so neither this cache nor a recorded launch's last
        arguments keep a tensor alive. A descriptor is only passed for a live tensor at its address,
        held by the caller through the launch. Sharing lets ``launch`` skip re-setting an argument a
        recorded launch already holds: the volume's, and often a new tensor's that the caching
        allocator placed where the last one was (about every other new tensor of a render loop).
        """
        key = (t.data_ptr(), t.shape, t.stride(), t.dtype, t.device, dtype)
        descriptor = _descriptors.get(key)
        if descriptor is None:
            if len(_descriptors) >= 256:  # addresses come and go: keep the recent ones
                _descriptors.clear()
            descriptor = _wrap(t, dtype).__ctype__()
            _descriptors[key] = descriptor
        return descriptor

    def launch(self, kernel, dim: tuple, inputs: list, block_dim: int | None = None):
        """Launch ``kernel`` over ``dim`` threads (tiled in blocks of ``block_dim`` when given).

        ``inputs`` are the kernel's arguments as Warp descriptors (arrays from :meth:`array`,
        textures from :func:`march_buffers`), Python numbers and Warp vectors. The first launch of a
        (kernel, device, dim, block) is recorded (``record_cmd``); later ones replay the record with
        the new arguments: wp.launch re-validates and re-packs every argument each call, about half
        the host time of a batch-1 render.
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


def _wrap(t: torch.Tensor, dtype=None):
    """A wp.array over ``t``'s memory that does not own it (no deleter) and holds no reference to it."""
    element_axes = 2 if wp.types.type_is_matrix(dtype) else 1 if wp.types.type_is_vector(dtype) else 0
    if dtype is None:
        dtype = wp.dtype_from_torch(t.dtype)
    shape = tuple(t.shape)[: t.ndim - element_axes]
    strides = tuple(stride * t.element_size() for stride in t.stride())[: t.ndim - element_axes]
    return wp.array(ptr=t.data_ptr(), dtype=dtype, shape=shape, strides=strides, device=warp_device(t.device))


# (kernel, Warp device, launch dims, block size) -> (wp.Launch, the arguments it holds). The lock keeps
# one thread's arguments from being replaced by another's between setting them and launching
# (autograd runs backward on its own thread).
_recorded_launches: dict = {}
_recorded_lock = threading.Lock()

# (address, shape, strides, torch dtype, device, Warp dtype) -> descriptor (see Launcher.array).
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


# ------------------------------------------------------------------- what the march reads, cached


def tensor_version(t: torch.Tensor) -> tuple[int, int]:
    """(in-place write counter, data address) of ``t``: equal while its values cannot have changed
    (every in-place write bumps the counter; ``.data`` or ``set_`` swaps change the address)."""
    return t._version, t.data_ptr()


@dataclass
class _Derived:
    owner: weakref.ref  # the tensor the items were derived from
    version: tuple
    items: dict


# id(tensor) -> what was derived from it. An entry goes when its tensor is freed (the weak
# reference's callback) and is renewed when the tensor changes, so a tensor that reuses a freed one's
# address (at version 0) is never served the old one's structures.
_derived: dict = {}
_derived_lock = threading.Lock()


def _cached(values: torch.Tensor, key, make):
    """``make()``, the structure ``key`` derived from ``values``, cached until ``values`` change."""
    ident, version = id(values), tensor_version(values)
    with _derived_lock:
        entry = _derived.get(ident)
        if entry is None or entry.owner() is not values or entry.version != version:
            owner = weakref.ref(values, lambda _, ident=ident: _derived.pop(ident, None))
            entry = _derived[ident] = _Derived(owner, version, {})
        item = entry.items.get(key)
    if item is None:
        item = make()  # outside the lock: it may derive (and cache) another structure first
        entry.items[key] = item
    return item


def padded_values(values: torch.Tensor, margin: int = kernels.VOLUME_PAD) -> torch.Tensor:
    """``values`` (D, H, W) with ``margin`` zero voxels on every side, float32 contiguous, detached:
    what the samplers read, so that their 8 corner loads need no bounds checks."""

    def make():
        with torch.no_grad():
            return torch.nn.functional.pad(values.detach(), (margin,) * 6).contiguous()

    return _cached(values, ("padded values", margin), make)


def _occupied_cells(nonzero: torch.Tensor, cell: int) -> torch.Tensor:
    """uint8 (nz, ny, nx): 1 where a cell of ``cell`` voxels holds a sample whose 8 trilinear
    neighbours are not all zero, for the boolean (D, H, W) ``nonzero`` mask of the voxels.

    Cell c along an axis covers continuous voxel indices [c*cell - 1, (c+1)*cell - 1); its samples
    read voxels c*cell - 1 ... (c+1)*cell - 1, so the map is a max-pool of the mask with a kernel of
    cell + 1 voxels and stride cell.
    """
    with torch.no_grad():
        mask = nonzero.to(torch.float32)[None, None]
        shape = tuple(nonzero.shape)
        cells = [(n + 1 + cell - 1) // cell for n in shape]
        pads = []
        for n, c in zip(reversed(shape), reversed(cells)):
            pads += [1, c * cell + 1 - (n + 1)]
        padded = torch.nn.functional.pad(mask, pads)
        return torch.nn.functional.max_pool3d(padded, kernel_size=cell + 1, stride=cell)[0, 0].to(torch.uint8).contiguous()


def _distance_to_occupied(occupied: torch.Tensor) -> torch.Tensor:
    """uint8 map of the Chebyshev distance in cells from each cell to the nearest occupied one (0 for
    an occupied cell, 255 at most), for the boolean map ``occupied``.

    A value d > 0 says every cell within d - 1 cells of this one, on every axis, is empty too, so a
    ray can leap to the exit of that (2d - 1)-cell cube with one probe instead of probing each cell.
    """
    with torch.no_grad():
        distance = torch.full(occupied.shape, 255, dtype=torch.uint8, device=occupied.device)
        distance = distance.masked_fill(occupied, 0)
        # After d dilations by a 3 x 3 x 3 max-pool, reached holds the cells within d of an occupied
        # one; those first reached at step d are at distance d. No early exit: testing for one would
        # synchronise with the host (the map is made once per cell size).
        reached = occupied.to(torch.float32)[None, None]
        for d in range(1, min(max(occupied.shape), 255)):
            reached = torch.nn.functional.max_pool3d(reached, kernel_size=3, stride=1, padding=1)
            distance = distance.masked_fill((reached[0, 0] > 0) & (distance == 255), d)
        return distance.contiguous()


def occupied_cells(values: torch.Tensor, cell: int) -> torch.Tensor:
    """uint8 (nz, ny, nx) map of the cells of ``cell`` voxels per side that hold a sample of
    ``values`` (D, H, W) that is not exactly zero (1) or only zeros (0); see :func:`empty_space`."""
    return _cached(values, ("occupied cells", cell), lambda: _occupied_cells(values.detach() != 0, cell))


def empty_space(values: torch.Tensor, cell: int) -> torch.Tensor:
    """What empty-space skipping reads: uint8 (nz, ny, nx) over the cells of :func:`occupied_cells`,
    0 for an occupied cell, else the Chebyshev distance in cells to the nearest occupied one (255 at
    most). A value d > 0 says every cell within d - 1 cells of this one, on every axis, is empty too,
    so a ray can leap to the exit of that (2d - 1)-cell cube with one probe (kernels.raymarch,
    ``cell_segment``)."""
    return _cached(values, ("empty space", cell), lambda: _distance_to_occupied(occupied_cells(values, cell).bool()))


@dataclass(frozen=True)
class MarchBuffers:
    """What the ray march reads of one volume: ``padded`` (its values with ``kernels.VOLUME_PAD``
    zero voxels on every side), ``empty_space`` (the map skipping reads; a one-cell placeholder, never
    read, when not skipping), and ``texture`` / ``texture_descriptor`` (a wp.Texture3D of the values
    for ``sampler="texture"``, else a one-voxel placeholder). Hold it while launches may read it."""

    padded: torch.Tensor
    empty_space: torch.Tensor
    texture: wp.Texture3D
    texture_descriptor: object


def march_buffers(values: torch.Tensor, cell: int, skip_empty: bool, sampler: str) -> MarchBuffers:
    """The :class:`MarchBuffers` of ``values`` (D, H, W float32) for a march with these options,
    each cached until ``values`` change."""
    wp_device = warp_device(values.device)
    if skip_empty:
        space = empty_space(values, cell)
    else:
        space = torch.zeros((1, 1, 1), dtype=torch.uint8, device=values.device)
    if sampler == "texture":
        texture, descriptor = _cached(values, ("texture", wp_device), lambda: _make_texture(values, wp_device))
    else:
        texture, descriptor = _placeholder_texture(wp_device)
    return MarchBuffers(padded_values(values), space, texture, descriptor)


def _make_texture(values: torch.Tensor | None, wp_device: str):
    """A zero-bordered, linearly filtered wp.Texture3D of ``values`` (None: one zero voxel) and its
    kernel-argument descriptor."""
    if values is None:
        data = wp.zeros((1, 1, 1), dtype=wp.float32, device=wp_device)
    else:
        data = wp.from_torch(values.detach().contiguous())
    texture = wp.Texture3D(
        data,
        filter_mode=wp.TextureFilterMode.LINEAR,
        address_mode=wp.TextureAddressMode.BORDER,
        normalized_coords=False,
        device=wp_device,
    )
    return texture, texture.__ctype__()


@functools.lru_cache(maxsize=16)
def _placeholder_texture(wp_device: str):
    """The one-voxel texture for launches that do not sample a texture (a kernel argument still)."""
    return _make_texture(None, wp_device)


def _channel_group(channels: torch.Tensor, first: int, cell: int, skip_empty: bool):
    """What the four-channel march reads of channels ``first`` ... ``first + 3`` of ``channels``
    (C, D, H, W): their values as one zero-padded (D + 2 pad, H + 2 pad, W + 2 pad, 4) float32 tensor
    (channels past C zero), and the empty-space map of their union (a one-cell placeholder, never
    read, when not skipping). Cached until ``channels`` change."""

    def make():
        pad = kernels.VOLUME_PAD
        group = channels.detach()[first : first + kernels.CHANNELS_PER_MARCH]
        count, depth, height, width = group.shape
        with torch.no_grad():
            padded = torch.zeros(
                (depth + 2 * pad, height + 2 * pad, width + 2 * pad, kernels.CHANNELS_PER_MARCH),
                dtype=torch.float32,
                device=group.device,
            )
            padded[pad:-pad, pad:-pad, pad:-pad, :count] = group.permute(1, 2, 3, 0)
            if skip_empty:
                space = _distance_to_occupied(_occupied_cells((group != 0).any(0), cell).bool())
            else:
                space = torch.zeros((1, 1, 1), dtype=torch.uint8, device=group.device)
        return padded, space

    return _cached(channels, ("channel group", first, cell, bool(skip_empty)), make)


# ------------------------------------------------------------------------------------ the ray march


@functools.lru_cache(maxsize=64)
def _vector(values: tuple):
    """The wp.vec3 or wp.vec4 of ``values``, one object per value, so a recorded launch sees it is
    already set."""
    return wp.vec3(*values) if len(values) == 3 else wp.vec4(*values)


def _ray_args(spacing_xyz, poses, geometry: Geometry) -> list:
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
# threads on 132 SMs). The speed benchmark's small-batch rows are what set it.
SPLIT_RAYS_PER_SM = 340


def as_device(device, name: str = "device") -> torch.device:
    """``device`` ("cpu", "cuda", "cuda:N" or a torch.device) as a torch.device warpdrr can run on;
    ValueError naming ``name`` for anything else, or for a CUDA device this machine lacks."""
    try:
        parsed = torch.device(device)
    except (RuntimeError, ValueError, TypeError):
        raise ValueError(f"{name} {device!r} is not a device (cpu, cuda, cuda:N)") from None
    if parsed.type not in ("cpu", "cuda"):
        raise ValueError(f"{name} {device!r}: warpdrr runs on cpu or cuda")
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{name} {device!r}: no CUDA GPU is available here")
        if parsed.index is not None and parsed.index >= torch.cuda.device_count():
            raise ValueError(f"{name} {device!r}: there are {torch.cuda.device_count()} CUDA GPUs")
    return parsed


def synchronize(device: torch.device) -> None:
    """Wait for the work queued on ``device`` (nothing to wait for on the CPU): timings read the clock
    after it, since CUDA launches return before their kernels finish."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@functools.lru_cache(maxsize=16)
def sm_count(device: torch.device) -> int:
    """Streaming multiprocessors of a CUDA device."""
    return torch.cuda.get_device_properties(device).multi_processor_count


def segments_for_launch(device: torch.device, rays: int, shape: tuple, spacing: tuple, step: float) -> int:
    """Segments per ray of a launch of ``rays`` rays through a volume of ``shape`` voxels and
    ``spacing`` mm at ``step`` mm (1: a thread per ray). Only small CUDA launches split."""
    if device.type != "cuda" or rays > SPLIT_RAYS_PER_SM * sm_count(device):
        return 1
    return kernels.segments_per_ray(tuple(shape), tuple(spacing), float(step))


class RayMarch:
    """The kernel launches of one volume, one float32 pose buffer (B, 6) and one geometry, with every
    tensor wrapped for Warp once, queued on ``launcher``'s stream.

    ``values`` is the volume's (D, H, W) float32 values (contiguous, detached), ``buffers`` its
    :func:`march_buffers` for these options, ``spacing`` in mm along the volume's axes (0, 1, 2).
    :func:`march` makes one per call; :class:`warpdrr.GraphedRenderer` one over its fixed buffers,
    which it captures in CUDA graphs. Holds ``buffers`` (the texture too) while its launches may
    still read them.

    ``segments``: how many segments of ``kernels.SEGMENT`` samples a launch splits each ray into
    (:func:`segments_for_launch`; 1 for a thread per ray).
    """

    def __init__(self, launcher, values, buffers: MarchBuffers, spacing, poses, geometry, cell, skip_empty, sampler):
        a = launcher.array
        self.launcher = launcher
        self.batch = poses.shape[0]
        self.threads = kernels.pixel_threads(geometry.height, geometry.width)
        rays = self.batch * geometry.height * geometry.width
        self.segments = segments_for_launch(values.device, rays, values.shape, spacing, geometry.step)
        self.cell = float(cell)
        self.skip_empty = skip_empty
        self.sampler = sampler
        self.buffers = buffers
        self.poses = a(poses)
        self.padded, self.empty_space = a(buffers.padded), a(buffers.empty_space)
        self.ray_args = _ray_args((spacing[2], spacing[1], spacing[0]), self.poses, geometry)

    def image(self, out: torch.Tensor, split: bool = False, segment_sums: torch.Tensor | None = None) -> None:
        """Queue the ray march writing the (B, H, W) float32 line integrals into ``out``.

        ``split``: a small launch (``self.segments`` > 1) runs a thread per (ray, segment) and a second
        kernel adding the segments' sums: less GPU time, but a second launch and a buffer, and pixels
        equal to float rounding rather than bit for bit (kernels.raymarch, "Segments"). For CUDA-graph
        replays. ``segment_sums`` is that buffer (``segment_sums_shape``), made here if not given.
        """
        launcher, a = self.launcher, self.launcher.array
        volume_args = [self.padded, self.buffers.texture_descriptor, self.empty_space, self.cell]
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


# --------------------------------------------------------------------------------- the pose test


class FiniteTest:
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

    One per thread and device (:func:`finite_test`): each call reads the answer before it returns, so
    the next call on the same thread may reuse the flag.
    """

    def __init__(self, device: torch.device):
        on_cuda = device.type == "cuda"
        self.flag = torch.ones(1, dtype=torch.int32, pin_memory=on_cuda)
        self.host_view = self.flag.numpy()
        # A descriptor is a bare pointer, shape and strides: on CUDA the kernel writes through the
        # pinned buffer's host address, which is also its device address (unified addressing).
        self.descriptor = Launcher.array(self.flag)
        self.event = torch.cuda.Event() if on_cuda else None

    def queue(self, launcher: Launcher, batch: int, poses) -> None:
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


def finite_test(device: torch.device) -> FiniteTest:
    """This thread's :class:`FiniteTest` for ``device``."""
    tests = getattr(_finite_tests, "by_device", None)
    if tests is None:
        tests = _finite_tests.by_device = {}
    test = tests.get(device)
    if test is None:
        test = tests[device] = FiniteTest(device)
    return test


# ------------------------------------------------------------------------------------------ checks


def check_march_options(sampler: str, cell: int, geometry: Geometry) -> None:
    """ValueError unless ``sampler`` is "exact" or "texture", ``cell`` a positive number of voxels,
    and ``geometry``'s detector small enough for a launch (a thread per pixel, counted in int32)."""
    if sampler not in ("exact", "texture"):
        raise ValueError(f"unknown sampler {sampler!r}: choose 'exact' or 'texture'")
    if not isinstance(cell, int) or isinstance(cell, bool) or cell < 1:
        raise ValueError(f"cell must be a positive number of voxels, got {cell!r}")
    threads = kernels.pixel_threads(geometry.height, geometry.width)
    if threads >= 2**31:
        raise ValueError(
            f"a {geometry.height} x {geometry.width} detector needs {threads} threads per image, more than "
            "a Warp launch's 2**31: use a smaller detector"
        )


def check_channels(channels, pose) -> None:
    """TypeError / ValueError unless ``channels`` is a non-empty, finite (C, D, H, W) float32 tensor
    on the pose's device (the finite test reads the values: a host synchronisation on CUDA)."""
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


# ----------------------------------------------------------------------------------- whole renders


class _WarpRender(torch.autograd.Function):
    """Image (B, H, W) from values and pose (B, 6). Backward: hand-written Warp adjoints.

    Gradients flow to ``values`` only (``buffers.padded`` is its padded copy). Each ray-march thread
    turns its pose into (R, t) itself, and the adjoint's dL/dR, dL/dt become dL/dpose in a Warp
    kernel (``kernels.pose``), not in torch: a batch-1 call is bound by per-call work, and torch
    would need some thirty launches for it. For the same reason each tensor is wrapped for Warp at
    most once per call, through descriptors shared between calls (:meth:`Launcher.array`).
    """

    @staticmethod
    def forward(ctx, values, pose, buffers, spacing, geometry, cell, skip_empty, sampler, test):
        values_c = values.detach().contiguous()
        pose32 = pose.detach().to(torch.float32).contiguous()
        shape = (pose32.shape[0], geometry.height, geometry.width)
        image = torch.empty(shape, dtype=torch.float32, device=values.device)
        launcher = Launcher(values.device)
        march_ = RayMarch(launcher, values_c, buffers, spacing, pose32, geometry, cell, skip_empty, sampler)
        test.queue(launcher, march_.batch, march_.poses)
        march_.image(image)
        ctx.save_for_backward(values_c, buffers.padded, pose32, buffers.empty_space)
        # The march (its launcher and the descriptors of the saved tensors, valid while ctx holds
        # them) is kept for the backward: on CUDA autograd runs it on its device thread, where the
        # same Python takes about 3x as long as on the calling thread. The backward is queued on the
        # forward's stream, which is also the stream autograd makes current for it.
        ctx.march = march_
        ctx.pose_dtype = pose.dtype
        return image

    @staticmethod
    def backward(ctx, grad_image):
        values_c, _, _, _ = ctx.saved_tensors  # also autograd's in-place check
        # Contiguous float32 (an incoming gradient may be expanded or of the pose's dtype); only read.
        grad_image = grad_image.to(torch.float32).contiguous()
        grad_values = grad_pose = None
        if ctx.needs_input_grad[1]:
            grad_pose = ctx.march.pose_gradient(grad_image).to(ctx.pose_dtype)
        if ctx.needs_input_grad[0]:
            grad_values = ctx.march.volume_gradient(values_c, grad_image)
        return grad_values, grad_pose, None, None, None, None, None, None, None


def march(
    volume: Volume, pose: torch.Tensor, geometry: Geometry, *, skip_empty: bool, cell: int, sampler: str, finite_test: FiniteTest
) -> torch.Tensor:
    """The (B, H, W) float32 image of :func:`warpdrr.render`'s Warp backend, differentiable with
    respect to ``pose`` and ``volume.values``, for inputs already checked.

    Skipping is off when the values require grad (a zero voxel's own gradient is not zero). The pose
    test is queued on ``finite_test`` ahead of the march; the caller reads its answer
    (``finite_test.raise_unless_finite(pose)``) and drops the image of a bad pose, whose rays have
    no samples (kernels.raymarch, ``ray_samples``).
    """
    skip = bool(skip_empty) and not volume.values.requires_grad
    buffers = march_buffers(volume.values, cell, skip, sampler)
    return _WarpRender.apply(volume.values, pose, buffers, volume.spacing, geometry, cell, skip, sampler, finite_test)


def march_channels(
    channels: torch.Tensor, spacing, pose: torch.Tensor, geometry: Geometry, *, skip_empty: bool, cell: int,
    finite_test: FiniteTest,
) -> torch.Tensor:
    """The (B, C, H, W) float32 image of :func:`warpdrr.render_channels` for inputs already checked
    (``spacing`` three floats, mm): one launch of the four-channel kernel per group of four channels,
    not differentiable. The pose test is queued on ``finite_test``; the caller reads its answer."""
    launcher = Launcher(pose.device)
    a = launcher.array
    pose32 = pose.detach().to(torch.float32).contiguous()
    poses = a(pose32)
    finite_test.queue(launcher, pose32.shape[0], poses)
    count = channels.shape[0]
    image = torch.empty((pose32.shape[0], count, geometry.height, geometry.width), dtype=torch.float32, device=pose.device)
    image_d = a(image)
    ray_args = _ray_args((spacing[2], spacing[1], spacing[0]), poses, geometry)
    dim = (pose32.shape[0], kernels.pixel_threads(geometry.height, geometry.width))
    kernel = kernels.forward_channels_kernel(skip_empty)
    texture = _placeholder_texture(launcher.wp_device)[1]
    for first in range(0, count, kernels.CHANNELS_PER_MARCH):
        # Cached with the channels tensor, which the caller holds: alive until the launches have run.
        padded, space = _channel_group(channels, first, cell, skip_empty)
        volume_args = [a(padded, wp.vec4), texture, a(space), float(cell)]
        launcher.launch(kernel, dim, volume_args + ray_args + [first, image_d])
    return image
