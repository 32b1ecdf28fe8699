"""Training of the initializer on DRRs of the built-in cohort (``init-net train``).

Scheme (the fastest sensible one on a GPU): render a fixed set of ``samples`` training DRRs from the
training subjects once (paper: 8,800), keep it on the device, and run ``epochs`` epochs of Adam on the
MSE of the pose (deg^2 and mm^2, as the paper) over it; ``fresh_every=N`` re-renders a new set at new
poses every N epochs instead. A validation set is rendered from held-out subjects (split by subject)
and scored after every epoch; the weights of the best validation epoch are the ones saved, as the
authors did. With int8 storage (the default) the last ``qat_fraction`` of the run is
quantisation-aware: forward and backward see the int8-rounded weights, the best of those epochs is
saved, and so the stored file predicts what the trained network predicts (measured and recorded in
``metadata["storage"]``, beside what plain rounding of the float weights would have changed). On CUDA the forward/backward runs under bf16 autocast with channels_last tensors.

Multi-GPU: under ``torchrun`` (``WORLD_SIZE`` set) each process renders the same seeded data sets and
a :class:`torch.utils.data.DistributedSampler` hands each its shard of the indices every epoch; the
model is wrapped in :class:`torch.nn.parallel.DistributedDataParallel`. Rank 0 writes files.

Resumable: every ``save_every`` epochs (and at the end) the full state (model, optimizer, best
weights, history) is written to ``state_path`` with ``torch.save``; ``resume=True`` reloads it with
``torch.load(weights_only=True)`` and continues. Data sets are regenerated from the seed, so a
resumed run sees the same data as an uninterrupted one.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DistributedSampler
from tqdm import tqdm

from warpdrr import POSE_RANGES, Geometry, Volume

from warpdrr import checkpoint as ckpt
from warpdrr.checkpoint import git_commit
from warpdrr.phantom import cohort

from .data import DrrSet, render_set
from .encoding import check_variant
from .model import Initializer

__all__ = ["TrainConfig", "train", "checkpoint_name", "git_commit"]


def checkpoint_name(variant: str, pose_range: str) -> str:
    """File name of a checkpoint: ``initializer-<variant>-<range>.safetensors``."""
    return f"initializer-{variant}-{pose_range}.safetensors"


@dataclass
class TrainConfig:
    """Everything a training run depends on (stored in the checkpoint's metadata).

    Units: ``lr`` per step; ``time_budget`` seconds of wall time from the start of :func:`train`
    (data included) after which no new epoch starts. ``qat_fraction``: with int8 storage, the last
    fraction of the epochs (or of the time budget, whichever comes first) trains with int8-rounded
    weights (see :func:`warpdrr.checkpoint.int8_weights`).
    """

    variant: str = "1"
    pose_range: str = "gao"
    train_subjects: list[int] = field(default_factory=lambda: list(range(0, 18)))
    val_subjects: list[int] = field(default_factory=lambda: [18, 19])
    phantom_shape: int = 128
    geometry: dict = field(default_factory=lambda: Geometry.paper().to_dict())
    samples: int = 8800
    val_samples: int = 800
    epochs: int = 1000
    batch_size: int = 256
    lr: float = 1e-4
    fresh_every: int = 0
    eight_bit: bool = False
    imagenet: str | None = None
    amp: bool = True
    seed: int = 0
    time_budget: float | None = None
    out_dir: str = "."
    state_path: str | None = None
    resume: bool = False
    save_every: int = 10
    storage: str = "int8"
    qat_fraction: float = 0.2
    device: str = "cuda" if torch.cuda.is_available() else "cpu"
    git_commit: str | None = None
    command: str | None = None
    progress: bool = True

    def check(self) -> None:
        check_variant(self.variant)
        if self.pose_range not in POSE_RANGES:
            raise ValueError(f"unknown pose range {self.pose_range!r}: choose one of {sorted(POSE_RANGES)}")
        overlap = set(self.train_subjects) & set(self.val_subjects)
        if overlap:
            raise ValueError(f"subjects {sorted(overlap)} are in both the training and the validation split")
        if not self.train_subjects or not self.val_subjects:
            raise ValueError("need at least one training and one validation subject")
        for name in ("samples", "val_samples", "epochs", "batch_size", "save_every", "phantom_shape"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.fresh_every < 0:
            raise ValueError(f"fresh_every must be >= 0 (0 = one fixed set), got {self.fresh_every}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be a positive number, got {self.lr}")
        if self.time_budget is not None and not self.time_budget > 0:
            raise ValueError(f"time_budget must be a positive number of seconds, got {self.time_budget}")
        if not 0 <= self.qat_fraction <= 1:
            raise ValueError(f"qat_fraction must be in [0, 1], got {self.qat_fraction}")
        if self.storage not in ckpt.STORAGE_FORMATS:
            raise ValueError(f"unknown storage {self.storage!r}: choose one of {ckpt.STORAGE_FORMATS}")
        Geometry.from_dict(self.geometry)

    @property
    def out_path(self) -> Path:
        return Path(self.out_dir) / checkpoint_name(self.variant, self.pose_range)

    @property
    def resolved_state_path(self) -> Path:
        if self.state_path:
            return Path(self.state_path)
        return self.out_path.with_suffix(".state.pt")


# Fields that must match for --resume to continue a run rather than start a different one.
_RESUME_KEYS = (
    "variant", "pose_range", "train_subjects", "val_subjects", "phantom_shape", "geometry", "samples",
    "val_samples", "batch_size", "fresh_every", "eight_bit", "imagenet", "seed", "storage", "qat_fraction",
)


def _seeded(seed: int, *salt: int) -> torch.Generator:
    # A distinct, reproducible stream per (seed, purpose, round): 1 = training set, 2 = validation set.
    value = seed
    for s in salt:
        value = value * 1_000_003 + s
    g = torch.Generator()
    g.manual_seed(value & 0x7FFF_FFFF_FFFF_FFFF)
    return g


def _distributed() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 1, 0, 0
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(local)
        dist.init_process_group(backend)
    return world, rank, local


def _train_set(cfg: TrainConfig, volumes, geometry, round_: int) -> DrrSet:
    train_volumes = {s: volumes[s] for s in cfg.train_subjects}
    return render_set(train_volumes, cfg.samples, cfg.pose_range, geometry, _seeded(cfg.seed, 1, round_), cfg.eight_bit)


def _val_loss(model: Initializer, val: DrrSet) -> tuple[float, list[float]]:
    pred = model.predict_normalized(val.targets, val.moving_for(torch.arange(len(val), device=val.targets.device)))
    err = pred - val.poses
    return float((err**2).mean()), err.abs().mean(0).tolist()


def train(cfg: TrainConfig, volumes: dict[int, Volume] | None = None) -> Initializer:
    """Train one initializer as ``cfg`` says, write its checkpoint to ``cfg.out_path`` (and the same
    metadata to a ``.json`` beside it) and return the model with the best validation weights.

    ``volumes`` (subject id -> Volume) replaces the built-in phantoms (tests, other cohorts); it must
    hold every training and validation subject.
    """
    start = time.perf_counter()
    cfg.check()
    owns_group = not dist.is_initialized()
    world, rank, local = _distributed()
    owns_group = owns_group and dist.is_initialized()
    device = torch.device(cfg.device)
    if device.type == "cuda":
        device = torch.device("cuda", local if world > 1 else (device.index or 0))
        torch.backends.cudnn.benchmark = True
    main = rank == 0
    geometry = Geometry.from_dict(cfg.geometry)

    subjects = list(cfg.train_subjects) + list(cfg.val_subjects)
    volumes = cohort(subjects, cfg.phantom_shape, device, volumes)
    val = render_set(
        {s: volumes[s] for s in cfg.val_subjects}, cfg.val_samples, cfg.pose_range, geometry,
        _seeded(cfg.seed, 2), cfg.eight_bit,
    )
    torch.manual_seed(cfg.seed)
    model = Initializer(cfg.variant, geometry, cfg.pose_range, imagenet=cfg.imagenet, eight_bit=cfg.eight_bit)
    model = model.to(device)
    cuda = device.type == "cuda"
    if cuda:
        model = model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)

    first_epoch, best_val, best_epoch, history, seconds_before = 0, math.inf, -1, [], 0.0
    best_state = copy.deepcopy(model.state_dict())
    # Quantisation-aware phase (int8 storage): qat_start is the epoch count when it began (None: not
    # yet); float_state / float_val keep the best float-trained weights from before it.
    qat_start, float_state, float_val, float_epoch = None, None, math.inf, -1
    state_path = cfg.resolved_state_path
    if cfg.resume:
        if not state_path.is_file():
            raise FileNotFoundError(f"--resume: no training state at {state_path}")
        saved = torch.load(state_path, map_location=device, weights_only=True)
        for k in _RESUME_KEYS:
            if saved["config"].get(k) != asdict(cfg)[k]:
                raise ValueError(
                    f"--resume: {state_path} was trained with {k}={saved['config'].get(k)!r}, this run has "
                    f"{asdict(cfg)[k]!r}; resume with the same settings or start afresh"
                )
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        best_state = saved["best_state"]
        first_epoch, best_val, best_epoch = int(saved["epoch"]), float(saved["best_val"]), int(saved["best_epoch"])
        history = [list(h) for h in saved["history"]]
        seconds_before = float(saved["seconds"])
        qat_start = None if int(saved["qat_start"]) < 0 else int(saved["qat_start"])
        float_state, float_val, float_epoch = saved["float_state"], float(saved["float_val"]), int(saved["float_epoch"])

    round_ = first_epoch // cfg.fresh_every if cfg.fresh_every else 0
    data = _train_set(cfg, volumes, geometry, round_)
    net = DistributedDataParallel(model, device_ids=[device.index] if cuda else None) if world > 1 else model
    sampler = DistributedSampler(range(cfg.samples), num_replicas=world, rank=rank, shuffle=True, seed=cfg.seed)
    use_qat = cfg.storage == "int8" and cfg.qat_fraction > 0

    def save_state(epoch: int) -> None:
        if not main:
            return
        state_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = state_path.with_name(state_path.name + ".tmp")
        torch.save(
            {
                "model": model.state_dict(), "optimizer": optimizer.state_dict(), "best_state": best_state,
                "epoch": epoch, "best_val": best_val, "best_epoch": best_epoch, "history": history,
                "seconds": seconds_before + time.perf_counter() - start, "config": asdict(cfg),
                "qat_start": -1 if qat_start is None else qat_start, "float_state": float_state,
                "float_val": float_val, "float_epoch": float_epoch,
            },
            tmp,
        )
        tmp.replace(state_path)

    def agree(flag: bool) -> bool:
        """Rank 0's decision, on every rank (they must stop / switch at the same epoch)."""
        if world == 1:
            return flag
        t = torch.tensor([float(flag)], device=device)
        dist.broadcast(t, 0)
        return bool(t.item())

    bar = tqdm(
        total=cfg.epochs, initial=first_epoch, desc=f"init-net {cfg.variant}/{cfg.pose_range}", unit="epoch",
        disable=not (main and cfg.progress), mininterval=5.0,
    )
    epoch, epoch_seconds, stopped_by_budget = first_epoch, 0.0, False
    while epoch < cfg.epochs:
        elapsed = time.perf_counter() - start
        if cfg.time_budget is not None and agree(elapsed + epoch_seconds > cfg.time_budget):
            stopped_by_budget = True
            break
        if use_qat and qat_start is None:
            due = epoch >= int(cfg.epochs * (1 - cfg.qat_fraction)) or (
                cfg.time_budget is not None and elapsed >= (1 - cfg.qat_fraction) * cfg.time_budget
            )
            if agree(due):
                # From here on the network trains and is validated with int8-rounded weights; the best
                # of these epochs is what is stored, so storing it changes nothing.
                qat_start, float_state, float_val, float_epoch = epoch, best_state, best_val, best_epoch
                best_val, best_epoch = math.inf, -1
        in_qat = qat_start is not None
        t0 = time.perf_counter()
        if cfg.fresh_every and epoch > first_epoch and epoch % cfg.fresh_every == 0:
            del data
            data = _train_set(cfg, volumes, geometry, epoch // cfg.fresh_every)
        sampler.set_epoch(epoch)
        order = torch.tensor(list(iter(sampler)), device=device)
        net.train()
        total, count = torch.zeros((), device=device), 0
        for startb in range(0, order.numel(), cfg.batch_size):
            idx = order[startb : startb + cfg.batch_size]
            x = model.encode(data.targets[idx], data.moving_for(idx) if model.n_images == 2 else None)
            if cuda:
                x = x.contiguous(memory_format=torch.channels_last)
            optimizer.zero_grad(set_to_none=True)
            with ckpt.int8_weights(model) if in_qat else nullcontext():
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.amp and cuda):
                    pred = net(x)
                loss = torch.nn.functional.mse_loss(pred.float(), data.poses[idx])
                loss.backward()
            optimizer.step()  # outside int8_weights: the step updates the float weights (straight-through)
            total += loss.detach() * idx.numel()
            count += idx.numel()
        train_loss = float(total) / max(count, 1)
        if not math.isfinite(train_loss):
            raise FloatingPointError(f"training loss became {train_loss} at epoch {epoch + 1}: lower --lr")
        with ckpt.int8_weights(model) if in_qat else nullcontext():
            val_loss, _ = _val_loss(model, val)
            epoch += 1
            history.append([epoch, train_loss, val_loss])
            if val_loss < best_val:
                best_val, best_epoch = val_loss, epoch
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        epoch_seconds = time.perf_counter() - t0
        bar.update(1)
        bar.set_postfix(
            train=f"{train_loss:.2f}", val=f"{val_loss:.2f}", best=f"{best_val:.2f}@{best_epoch}",
            **({"int8": qat_start} if in_qat else {}),
        )
        if epoch % cfg.save_every == 0:
            save_state(epoch)
    bar.close()
    save_state(epoch)
    seconds = seconds_before + time.perf_counter() - start
    if best_epoch < 0 and float_epoch < 0:
        raise RuntimeError("no epoch was trained (time budget too small for one epoch?)")
    if best_epoch < 0:  # the budget ran out the moment the int8 phase began: store the float weights
        qat_start, best_state, best_val, best_epoch = None, float_state, float_val, float_epoch

    moving_val = val.moving_for(torch.arange(len(val), device=device))

    def evaluate(m):
        return m.predict_normalized(val.targets, moving_val)

    ptq = None
    if qat_start is not None:
        # What plain rounding of the float-trained weights would have done (reported, not stored).
        model.load_state_dict(float_state)
        ptq = ckpt.measure_storage(model, evaluate, "int8")
    model.load_state_dict(best_state)
    val_loss, val_mae = _val_loss(model, val)
    storage = ckpt.measure_storage(model, evaluate, cfg.storage)
    storage["quantization_aware_epochs"] = 0 if qat_start is None else epoch - qat_start
    if ptq is not None:
        storage["post_training_int8_of_float_weights"] = {
            k: ptq[k] for k in ("max_delta_deg", "max_delta_mm", "bound_met")
        }
        storage["float_val_loss"] = float_val
        storage["float_best_epoch"] = float_epoch
    if main and not storage["bound_met"]:
        print(
            f"WARNING: storing the weights as {cfg.storage} changes predictions by up to "
            f"{storage['max_delta_deg']:.3f} deg / {storage['max_delta_mm']:.3f} mm on the validation set "
            f"(bound {storage['bound_deg']} / {storage['bound_mm']}); use --storage fp16 or more int8 epochs",
            flush=True,
        )
    model.metadata.update(
        {
            "train_subjects": list(cfg.train_subjects),
            "val_subjects": list(cfg.val_subjects),
            "phantom_shape": cfg.phantom_shape,
            "samples": cfg.samples,
            "val_samples": cfg.val_samples,
            "fresh_every": cfg.fresh_every,
            "epochs": epoch,
            "epochs_requested": cfg.epochs,
            "stopped_by_time_budget": stopped_by_budget,
            "best_epoch": best_epoch,
            "val_loss": val_loss,
            "val_mae": dict(zip(["rx_deg", "ry_deg", "rz_deg", "tx_mm", "ty_mm", "tz_mm"], val_mae)),
            "batch_size": cfg.batch_size,
            "world_size": world,
            "lr": cfg.lr,
            "optimizer": "Adam",
            "loss": "MSE on (rx, ry, rz deg, tx, ty, tz mm)",
            "seed": cfg.seed,
            "amp_bf16": bool(cfg.amp and cuda),
            "device": torch.cuda.get_device_name(device) if cuda else "cpu",
            "train_seconds": round(seconds, 1),
            "git_commit": cfg.git_commit or git_commit(),
            "command": cfg.command,
            "history": [[e, round(t, 4), round(v, 4)] for e, t, v in history],
            "storage": storage,
        }
    )
    if main:
        out = model.save(cfg.out_path, cfg.storage)
        out.with_suffix(".json").write_text(json.dumps(model.metadata, indent=1, sort_keys=True) + "\n")
    if world > 1:
        dist.barrier()
        if owns_group:
            dist.destroy_process_group()
    return model
