"""Registration spread over the GPUs of one host with ``torch.distributed``, one process per GPU.

Launch a program that uses this module with ``torchrun`` (it sets ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK`` and the rendezvous address for each process)::

    torchrun --standalone --nproc-per-node 4 my_script.py      # 4 GPUs; any number works
    torchrun --standalone --nproc-per-node 4 -m bench.table1 --cases 2200

Each process calls :func:`setup` (process group: NCCL on CUDA, gloo on the CPU; its own GPU
``cuda:LOCAL_RANK``), takes its share of the cases (:func:`shard`: contiguous, sizes differing by at
most one), and sends its results to rank 0 (:func:`gather`). :func:`register` does all of that for a
batch of :func:`warpdrr.register` cases and returns the whole batch's result on rank 0. Run without
``torchrun`` the same code is one process holding every case (world size 1), so a script needs no
second path.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["Context", "setup", "shard", "gather", "broadcast", "barrier", "teardown", "register"]


@dataclass(frozen=True)
class Context:
    """This process's place: ``rank`` of ``world_size`` processes, ``local_rank`` on its host, the
    ``device`` its work runs on, and whether :func:`setup` started the process group (``owned``;
    :func:`teardown` then ends it)."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    owned: bool = False

    @property
    def is_root(self) -> bool:
        """Rank 0: the process that gathers results and writes outputs."""
        return self.rank == 0


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name}={value!r} is not an integer (set by torchrun)") from None


def setup(device: str | torch.device = "cuda") -> Context:
    """This process's :class:`Context`, with the process group started if ``torchrun`` launched it.

    Args:
        device: "cuda" (each process takes GPU ``LOCAL_RANK``; NCCL) or "cpu" (gloo). A given index
            ("cuda:1") is kept only in a single process.

    Raises:
        ValueError: CUDA asked for but fewer GPUs visible than processes on this host.
    """
    device = torch.device(device)
    world, rank, local = _env_int("WORLD_SIZE", 1), _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
    if not 0 <= rank < world:
        raise ValueError(f"RANK {rank} is outside WORLD_SIZE {world}")
    if device.type == "cuda":
        if world > 1 or device.index is None:
            count = torch.cuda.device_count()
            if local >= count:
                raise ValueError(f"process {rank} wants GPU {local} (LOCAL_RANK) but {count} are visible")
            device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    owned = False
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        owned = True
    if dist.is_initialized() and dist.get_world_size() != world:
        raise ValueError(f"the process group has {dist.get_world_size()} processes, WORLD_SIZE says {world}")
    return Context(rank=rank, world_size=world, local_rank=local, device=device, owned=owned)


def shard(n: int, context: Context) -> range:
    """The indices of ``n`` items that ``context``'s rank takes: a contiguous range, the first
    ``n % world_size`` ranks one longer; empty for ranks beyond ``n``."""
    if not isinstance(n, int) or n < 0:
        raise ValueError(f"shard needs a number of items >= 0, got {n!r}")
    size, extra = divmod(n, context.world_size)
    start = context.rank * size + min(context.rank, extra)
    return range(start, start + size + (1 if context.rank < extra else 0))


def gather(obj, context: Context) -> list | None:
    """Every rank's ``obj`` (picklable; CPU tensors) as a list in rank order on rank 0, None on the
    others. A collective: every rank must call it."""
    if context.world_size == 1:
        return [obj]
    parts = [None] * context.world_size if context.is_root else None
    dist.gather_object(obj, parts, dst=0)
    return parts


def broadcast(obj, context: Context):
    """Rank 0's ``obj`` on every rank (a collective)."""
    if context.world_size == 1:
        return obj
    box = [obj if context.is_root else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def barrier(context: Context) -> None:
    """Wait until every rank reaches this point."""
    if context.world_size > 1:
        dist.barrier()


def teardown(context: Context) -> None:
    """End the process group if :func:`setup` started it."""
    if context.owned and dist.is_initialized():
        dist.destroy_process_group()


def _to_cpu(value):
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {k: _to_cpu(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_to_cpu(v) for v in value]
    return value


def register(volume, target: torch.Tensor, geometry, init_pose: torch.Tensor, method=None, *, context: Context,
             truth: torch.Tensor | None = None, mask: torch.Tensor | None = None, **options):
    """:func:`warpdrr.register` of a batch of cases spread over the ranks; the whole batch's
    :class:`~warpdrr.register.RegistrationResult` (tensors on the CPU) on rank 0, None on the others.

    Every rank passes the same arguments (all B cases); rank r registers ``shard(B, context)`` of
    them on ``context.device`` and rank 0 joins the parts in case order
    (:meth:`RegistrationResult.concatenate`; ``wall_time`` is the slowest rank's). ``options`` are
    :func:`warpdrr.register`'s keyword arguments, except ``trace`` (one recording per call).
    """
    from .register import DEFAULT_METHOD, RegistrationResult
    from .register import register as register_one

    if options.get("trace") is not None:
        raise ValueError("distributed.register does not trace: trace one process's call of warpdrr.register")
    if not isinstance(target, torch.Tensor) or target.ndim != 3:
        raise ValueError(f"target must be a (B, H, W) tensor of every case, got {getattr(target, 'shape', target)!r}")
    B = target.shape[0]
    if not isinstance(init_pose, torch.Tensor) or init_pose.shape != (B, 6):
        raise ValueError(f"init_pose must be ({B}, 6), one row per case, got {getattr(init_pose, 'shape', init_pose)!r}")
    rows = shard(B, context)
    part = None
    if len(rows):
        index = slice(rows.start, rows.stop)
        device = context.device
        result = register_one(
            volume if volume.device == device else volume.to(device), target[index].to(device), geometry, init_pose[index].to(device),
            DEFAULT_METHOD if method is None else method,
            truth=None if truth is None else truth[index].to(device),
            mask=None if mask is None else mask[index].to(device),
            **options,
        )
        part = RegistrationResult(**{name: _to_cpu(getattr(result, name)) for name in result.__dataclass_fields__})
    parts = gather(part, context)
    if parts is None:
        return None
    return RegistrationResult.concatenate([p for p in parts if p is not None])
