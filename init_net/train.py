"""Training of the initializer: the task both training paths share, and cohort training
(``init-net train`` without ``--ct``).

:class:`InitializerTask` is the initializer's side of :class:`warpdrr.training.TrainingLoop`: Adam on
the MSE of the pose (deg^2 and mm^2, as the paper) over normalised images, bf16 autocast and
channels_last on CUDA, torch's DDP under torchrun, and, with int8 storage, a quantisation-aware final
phase (forward and backward see the int8-rounded weights, :func:`warpdrr.checkpoint.int8_weights`),
so that the stored file predicts what the trained network predicts. Where the images come from is
the caller's: a fixed set of DRRs of the built-in cohort here, DRRs of one patient's CT rendered on
the fly through the radiograph simulator in :mod:`init_net.patient`. :func:`finish` measures the
storage, fills the metadata and writes the checkpoint (and a ``.json`` copy of its metadata)
atomically with mode 0644 (:func:`warpdrr.training.write_outputs`).

Cohort scheme (the fastest sensible one on a GPU): render a fixed set of ``samples`` training DRRs
from the training subjects once (paper: 8,800), keep it on the device, and run ``epochs`` epochs
over it; ``fresh_every=N`` re-renders a new set at new poses every N epochs instead. A validation set
is rendered from held-out subjects (split by subject) and scored after every epoch; the weights of
the best validation epoch are the ones saved, as the authors did. Under torchrun each process renders
the same seeded sets and takes its shard of each epoch's shuffled indices
(:class:`torch.utils.data.DistributedSampler`).

Outputs are checked before any work (``out_dir`` a folder, default a new run folder under
``runs/``; an existing checkpoint there is an error unless ``overwrite``), and so is the resumable
state (default beside the checkpoint, see :class:`warpdrr.training.TrainingLoop`).
"""

from __future__ import annotations

import math
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch.utils.data import DistributedSampler

from warpdrr import POSE_RANGES, Geometry, Volume

from warpdrr import checkpoint as ckpt
from warpdrr.checkpoint import git_commit
from warpdrr.metrics import pose_errors, summarize
from warpdrr.phantom import cohort
from warpdrr.training import (
    Distributed,
    LoopResult,
    LoopSettings,
    TrainingLoop,
    check_positive_ints,
    check_time_budget,
    distributed,
    output_folder,
    seeded_generator,
)

from .data import DrrSet, render_set
from .encoding import check_variant
from .model import Initializer

__all__ = [
    "TrainConfig",
    "train",
    "checkpoint_name",
    "checkpoint_files",
    "git_commit",
    "Examples",
    "evaluate",
    "InitializerTask",
    "finish",
    "AXES",
]

AXES = ("rx_deg", "ry_deg", "rz_deg", "tx_mm", "ty_mm", "tz_mm")


def checkpoint_name(variant: str, pose_range: str) -> str:
    """File name of a checkpoint: ``initializer-<variant>-<range>.safetensors``."""
    return f"initializer-{variant}-{pose_range}.safetensors"


def checkpoint_files(name: str) -> list[str]:
    """The files a checkpoint ``name`` is written as: itself and the ``.json`` copy of its metadata."""
    return [name, str(Path(name).with_suffix(".json"))]


# ------------------------------------------------------------------------------------ shared task
@dataclass
class Examples:
    """Normalised images and their poses on one device (a validation set).

    Attributes:
        targets: (N, H, W) normalised target images (:func:`init_net.encoding.normalize_drr`).
        moving: (N, H, W) or (1, H, W) normalised zero-pose DRRs for the "2" variants, else None.
        poses: (N, 6) true poses (rx, ry, rz deg; tx, ty, tz mm).
    """

    targets: torch.Tensor
    moving: torch.Tensor | None
    poses: torch.Tensor

    def __len__(self) -> int:
        return self.targets.shape[0]


def evaluate(model: Initializer, examples: Examples) -> dict:
    """Initializer-only errors of ``model`` on ``examples``: ``loss`` (the MSE it trains on, deg^2 /
    mm^2 mixed), ``rot_rmse`` deg and ``trans_rmse`` mm (paper style: the mean over cases of each case's
    RMSE over the three axes, :func:`warpdrr.metrics.summarize`), the mean absolute error per axis
    (``mae``: rx_deg ... tz_mm) and a ``summary`` string for progress bars."""
    moving = examples.moving if model.n_images == 2 else None
    pred = model.predict_normalized(examples.targets, moving)
    err = pred - examples.poses
    s = summarize(pose_errors(pred, examples.poses))
    mae = err.abs().mean(0).tolist()
    return {
        "loss": float((err**2).mean()),
        "rot_rmse": s["rot_rmse"],
        "trans_rmse": s["trans_rmse"],
        "mae": dict(zip(AXES, mae)),
        "summary": f"{s['rot_rmse']:.2f} deg / {s['trans_rmse']:.2f} mm",
    }


class InitializerTask:
    """One Adam step of the initializer on the MSE of the pose per :meth:`train_step`.

    Args:
        model: the :class:`Initializer` (on its training device).
        dist: this process's :class:`warpdrr.training.Distributed` (DDP wrapping under torchrun).
        batch: ``batch(step) -> (targets (B, H, W), moving (B or 1, H, W) or None, poses (B, 6))``,
            normalised images on the model's device: step ``step``'s training batch of this process.
        val: the validation :class:`Examples`.
        lr: Adam learning rate.
        amp: bf16 autocast (CUDA only).
        int8_final: train the final phase with int8-rounded weights (quantisation-aware).
    """

    def __init__(self, model: Initializer, dist: Distributed, batch, val: Examples, lr: float, amp: bool = True,
                 int8_final: bool = False) -> None:
        self.model = model
        self.device = next(model.parameters()).device
        self.cuda = self.device.type == "cuda"
        if self.cuda:
            self.model = model.to(memory_format=torch.channels_last)
        self.optimizer = torch.optim.Adam(model.parameters(), lr=lr)
        self.net = dist.wrap(model)
        self.batch = batch
        self.val = val
        self.amp = bool(amp and self.cuda)
        self.int8_final = int8_final
        self.in_int8 = False

    def begin_final_phase(self) -> None:
        # From here on the network trains and is validated with int8-rounded weights; the best of
        # these steps is what is stored, so storing it changes nothing.
        self.in_int8 = self.int8_final

    def _weights(self):
        return ckpt.int8_weights(self.model) if self.in_int8 else nullcontext()

    def train_step(self, step: int) -> torch.Tensor:
        target, moving, poses = self.batch(step)
        x = self.model.encode(target, moving if self.model.n_images == 2 else None)
        if self.cuda:
            x = x.contiguous(memory_format=torch.channels_last)
        self.net.train()
        self.optimizer.zero_grad(set_to_none=True)
        with self._weights():
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp):
                pred = self.net(x)
            loss = torch.nn.functional.mse_loss(pred.float(), poses)
            loss.backward()
        self.optimizer.step()  # outside int8_weights: the step updates the float weights (straight-through)
        return loss.detach()

    def validate(self) -> dict:
        with self._weights():
            return evaluate(self.model, self.val)

    def best_weights(self) -> dict:
        """The weights :meth:`validate` scored (int8-rounded in the int8-aware phase), copied."""
        with self._weights():
            return {k: v.detach().clone() for k, v in self.model.state_dict().items()}


def finish(model: Initializer, result: LoopResult, val: Examples, storage: str, dist: Distributed,
           metadata: dict, out_path: Path | None, overwrite: bool = False, unit: tuple[str, int] = ("steps", 1)
           ) -> Initializer:
    """Load the best weights into ``model``, measure what storing them as ``storage`` changes, add
    the run's record to ``model.metadata`` (``metadata`` first, then storage, validation, timing) and,
    on rank 0 when ``out_path`` is given, write the checkpoint and its ``.json`` atomically.
    ``unit``: (name, steps per unit) in which the int8-aware part is counted
    (``storage["quantization_aware_<name>"]``)."""
    def predictions(m):
        return m.predict_normalized(val.targets, val.moving if m.n_images == 2 else None)

    ptq = None
    int8_aware = result.final_start is not None and storage == "int8"
    if int8_aware and result.before_final is not None:
        # What plain rounding of the float-trained weights would have done (reported, not stored).
        model.load_state_dict(result.before_final["state"])
        ptq = ckpt.measure_storage(model, predictions, "int8")
    model.load_state_dict(result.best_state)
    final = evaluate(model, val)
    stored = ckpt.measure_storage(model, predictions, storage)
    stored[f"quantization_aware_{unit[0]}"] = (result.steps - result.final_start) // unit[1] if int8_aware else 0
    if ptq is not None:
        stored["post_training_int8_of_float_weights"] = {k: ptq[k] for k in ("max_delta_deg", "max_delta_mm", "bound_met")}
        stored["float_val_loss"] = result.before_final["best"]["loss"]
    if dist.main and not stored["bound_met"]:
        print(
            f"WARNING: storing the weights as {storage} changes predictions by up to "
            f"{stored['max_delta_deg']:.3f} deg / {stored['max_delta_mm']:.3f} mm on the validation set "
            f"(bound {stored['bound_deg']} / {stored['bound_mm']}); use --storage fp16 or more int8 steps",
            flush=True,
        )
    device = next(model.parameters()).device
    model.metadata.update(metadata)
    model.metadata.update(
        {
            "stopped_by_time_budget": result.stopped_by_time_budget,
            "val_loss": final["loss"],
            "val_rot_rmse_deg": final["rot_rmse"],
            "val_trans_rmse_mm": final["trans_rmse"],
            "val_mae": final["mae"],
            "world_size": dist.world,
            "optimizer": "Adam",
            "loss": "MSE on (rx, ry, rz deg, tx, ty, tz mm)",
            "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "train_seconds": round(result.seconds, 1),
            "storage": stored,
        }
    )
    model.metadata.setdefault("git_commit", None)
    if model.metadata["git_commit"] is None:
        model.metadata["git_commit"] = git_commit()
    if dist.main and out_path is not None:
        model.save(out_path, storage, overwrite=overwrite)
    model.saved_path = out_path
    return model


# ---------------------------------------------------------------------------------- cohort training
@dataclass
class TrainConfig:
    """Everything a cohort training run depends on (stored in the checkpoint's metadata).

    Units: ``lr`` per step; ``time_budget`` seconds of wall time from the start of :func:`train`
    (data included) after which no new epoch starts. ``qat_fraction``: with int8 storage, the last
    fraction of the epochs (or of the time budget, whichever comes first) trains with int8-rounded
    weights (see :func:`warpdrr.checkpoint.int8_weights`). ``out_dir``: the folder the checkpoint goes
    to (None: a new run folder under ``runs/`` in the working directory; never the package);
    ``state_path``: the resumable state (None: ``<checkpoint>.state.pt`` beside it).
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
    out_dir: str | None = None
    state_path: str | None = None
    resume: bool = False
    overwrite: bool = False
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
        check_positive_ints(self, ("samples", "val_samples", "epochs", "batch_size", "save_every", "phantom_shape"))
        if self.samples < len(self.train_subjects):
            raise ValueError(f"samples={self.samples} cannot cover {len(self.train_subjects)} training subjects")
        if self.val_samples < len(self.val_subjects):
            raise ValueError(f"val_samples={self.val_samples} cannot cover {len(self.val_subjects)} validation subjects")
        if not isinstance(self.fresh_every, int) or self.fresh_every < 0:
            raise ValueError(f"fresh_every must be >= 0 (0 = one fixed set), got {self.fresh_every!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a positive number, got {self.lr!r}")
        check_time_budget(self.time_budget)
        if not 0 <= self.qat_fraction <= 1:
            raise ValueError(f"qat_fraction must be in [0, 1], got {self.qat_fraction}")
        if self.storage not in ckpt.STORAGE_FORMATS:
            raise ValueError(f"unknown storage {self.storage!r}: choose one of {ckpt.STORAGE_FORMATS}")
        Geometry.from_dict(self.geometry)

    @property
    def name(self) -> str:
        return checkpoint_name(self.variant, self.pose_range)


# Fields that must match for resume to continue a run rather than start a different one.
_RESUME_KEYS = (
    "variant", "pose_range", "train_subjects", "val_subjects", "phantom_shape", "geometry", "samples",
    "val_samples", "batch_size", "fresh_every", "eight_bit", "imagenet", "seed", "storage", "qat_fraction", "lr",
)


class _CohortBatches:
    """Step -> this process's batch of the fixed (or every ``fresh_every`` epochs fresh) cohort set."""

    def __init__(self, cfg: TrainConfig, volumes: dict, geometry: Geometry, dist: Distributed) -> None:
        self.cfg, self.volumes, self.geometry = cfg, {s: volumes[s] for s in cfg.train_subjects}, geometry
        self.sampler = DistributedSampler(range(cfg.samples), num_replicas=dist.world, rank=dist.rank, shuffle=True,
                                          seed=cfg.seed)
        self.steps_per_epoch = math.ceil(len(self.sampler) / cfg.batch_size)
        self.round, self.data, self.epoch, self.order = None, None, None, None

    def prepare(self, step: int) -> None:
        """Render the set that step ``step`` trains on, if it is not the one held."""
        epoch = step // self.steps_per_epoch
        round_ = epoch // self.cfg.fresh_every if self.cfg.fresh_every else 0
        if round_ != self.round:
            self.data = None  # free the old set before rendering the next
            self.data = render_set(self.volumes, self.cfg.samples, self.cfg.pose_range, self.geometry,
                                   seeded_generator(self.cfg.seed, 1, round_), self.cfg.eight_bit)
            self.round = round_
        if epoch != self.epoch:
            self.sampler.set_epoch(epoch)
            self.order = torch.tensor(list(iter(self.sampler)), device=self.data.targets.device)
            self.epoch = epoch

    def __call__(self, step: int):
        self.prepare(step)
        b = step % self.steps_per_epoch
        idx = self.order[b * self.cfg.batch_size : (b + 1) * self.cfg.batch_size]
        data: DrrSet = self.data
        return data.targets[idx], data.moving_for(idx), data.poses[idx]


def train(cfg: TrainConfig, volumes: dict[int, Volume] | None = None) -> Initializer:
    """Train one initializer on DRRs of the cohort as ``cfg`` says, write its checkpoint into
    ``cfg.out_dir`` (and the same metadata to a ``.json`` beside it) and return the model with the
    best validation weights (its ``metadata["out_path"]`` says where it went).

    ``volumes`` (subject id -> Volume) replaces the built-in phantoms (tests, other cohorts); it must
    hold every training and validation subject. The output folder and the state file are checked
    before anything is rendered.
    """
    start = time.perf_counter()
    cfg.check()
    dist = distributed(cfg.device)
    try:
        out = output_folder(cfg.out_dir, f"init-net-{cfg.variant}-{cfg.pose_range}", checkpoint_files(cfg.name),
                            overwrite=cfg.overwrite) if dist.main else None
        out_path = None if out is None else out / cfg.name
        state_path = cfg.state_path or (None if out_path is None else out_path.with_suffix(".state.pt"))
        geometry = Geometry.from_dict(cfg.geometry)
        spe_probe = math.ceil(math.ceil(cfg.samples / dist.world) / cfg.batch_size)
        loop = TrainingLoop(
            LoopSettings(
                steps=cfg.epochs * spe_probe, val_every=spe_probe, time_budget=cfg.time_budget,
                final_fraction=cfg.qat_fraction if cfg.storage == "int8" else 0.0, whole_rounds=True,
                state_path=state_path, resume=cfg.resume, overwrite=cfg.overwrite, save_every=cfg.save_every * spe_probe,
                settings={k: asdict(cfg)[k] for k in _RESUME_KEYS} | {"world_size": dist.world},
                progress=cfg.progress, desc=f"init-net {cfg.variant}/{cfg.pose_range}",
            ),
            dist,
        )
        device = dist.device
        if device.type == "cuda":
            torch.backends.cudnn.benchmark = True
        subjects = list(cfg.train_subjects) + list(cfg.val_subjects)
        volumes = cohort(subjects, cfg.phantom_shape, device, volumes)
        val_set = render_set({s: volumes[s] for s in cfg.val_subjects}, cfg.val_samples, cfg.pose_range, geometry,
                             seeded_generator(cfg.seed, 2), cfg.eight_bit)
        val = Examples(val_set.targets, val_set.moving_for(torch.arange(len(val_set), device=device)), val_set.poses)
        torch.manual_seed(cfg.seed)
        model = Initializer(cfg.variant, geometry, cfg.pose_range, imagenet=cfg.imagenet, eight_bit=cfg.eight_bit)
        model = model.to(device)
        batches = _CohortBatches(cfg, volumes, geometry, dist)
        batches.prepare(0 if loop.resume_state is None else int(loop.resume_state["step"]))
        task = InitializerTask(model, dist, batches, val, cfg.lr, amp=cfg.amp, int8_final=cfg.storage == "int8")
        result = loop.run(task, started=start)
        spe = batches.steps_per_epoch
        metadata = {
            "train_subjects": list(cfg.train_subjects),
            "val_subjects": list(cfg.val_subjects),
            "phantom_shape": cfg.phantom_shape,
            "samples": cfg.samples,
            "val_samples": cfg.val_samples,
            "fresh_every": cfg.fresh_every,
            "epochs": result.steps // spe,
            "epochs_requested": cfg.epochs,
            "best_epoch": result.best_step // spe,
            "batch_size": cfg.batch_size,
            "lr": cfg.lr,
            "seed": cfg.seed,
            "amp_bf16": task.amp,
            "git_commit": cfg.git_commit,
            "command": cfg.command,
            "history": [[h["step"] // spe, None if h["train"] is None else round(h["train"], 4), round(h["loss"], 4)]
                        for h in result.history],
        }
        model = finish(model, result, val, cfg.storage, dist, metadata, out_path, overwrite=cfg.overwrite,
                       unit=("epochs", spe))
        dist.barrier()
        return model
    finally:
        dist.close()
