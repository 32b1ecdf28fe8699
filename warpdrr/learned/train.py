"""Training of the learned similarities on DRRs of the built-in cohort (``warpdrr-learn train``).

One step: draw ``batch_size`` cases from ``subjects_per_step`` training phantoms; for each a true pose
uniform in ``pose_range`` and a start pose ``truth + u * offset`` (offset uniform in ``offset_range``,
``u`` uniform in [0.05, 1], so near and far starts both occur); render the target at the truth with the
fast renderer at the targets' C-arm (``geometry``, 128 x 128 by default) and resample it to the
projection detector (``detector``, 64 x 64 by default, the same field of view), as registration does;
(TMI, or ``augment=True``) jitter its gamma, add a smooth intensity ramp and noise; render the moving
channels at the start pose with the twice-differentiable torch renderer and take the gradient of the
similarity with respect to the optimiser's coordinates at the start (``create_graph=True``); the loss is
:func:`warpdrr.learned.geodesic.direction_loss` of that gradient (rotation + translation, mean over the
batch), minimised with Adam over the network's weights. A fixed validation set from held-out phantoms
is scored every ``val_every`` steps with the Warp renderer (first derivatives only); the weights of the
best validation score are saved. Everything is seeded.

At the end the saved weights' median gradient norms on the validation set are recorded
(``metadata["gradient_scale"]``): the learned loss is trained for its gradient's *direction* only, its
scale is arbitrary, and :mod:`warpdrr.register.learned_methods` sets its SGD learning rates from it.
"""

from __future__ import annotations

import copy
import math
import time
import warnings
from dataclasses import asdict, dataclass, field, replace

import torch
from tqdm.auto import tqdm

from ..geometry import POSE_RANGES, Geometry, Volume, sample_poses
from ..phantom import cohort
from ..register.optimize import Parameterisation
from ..render import render
from ..training import (
    Distributed,
    LoopSettings,
    TrainingLoop,
    check_positive_ints,
    check_time_budget,
    distributed,
    output_folder,
    seeded_generator,
    write_outputs,
)
from .checkpoint import save_model
from .geodesic import direction_loss, geodesic_direction
from .models import LearnedSimilarity, build_model, check_model_config, project, resample_images

__all__ = ["LearnConfig", "LearnTask", "train", "pose_gradient", "evaluate", "make_cases", "augment", "training_loss", "Cases", "projection_geometry"]


def projection_geometry(geometry: Geometry, detector: int, step: float) -> Geometry:
    """The C-arm ``geometry`` with a ``detector x detector`` detector over the same field of view and
    ray step ``step`` mm: where the learned stage renders."""
    return replace(geometry.with_detector(detector), step=float(step))


@dataclass
class LearnConfig:
    """Everything a training run depends on (stored in the checkpoint's metadata).

    Units: poses in degrees / mm; ``projection_step`` and ``model_config["feature_spacing"]`` in mm;
    ``time_budget`` seconds of wall time from the start of :func:`train` (phantoms and validation set
    included) after which no new step starts; ``lr`` per Adam step.
    """

    method: str = "miccai"
    pose_range: str = "extended"
    offset_range: str | None = None
    train_subjects: list[int] = field(default_factory=lambda: list(range(0, 18)))
    val_subjects: list[int] = field(default_factory=lambda: [18, 19])
    phantom_shape: int = 128
    geometry: dict = field(default_factory=lambda: Geometry.paper().to_dict())
    detector: int = 64
    projection_step: float = 2.0
    model_config: dict = field(default_factory=dict)
    batch_size: int = 16
    subjects_per_step: int = 2
    steps: int = 100_000
    lr: float = 3e-4
    grad_clip: float = 1.0
    augment: bool | None = None
    val_samples: int = 64
    val_every: int = 50
    seed: int = 0
    time_budget: float | None = None
    out: str | None = None
    overwrite: bool = False
    state_path: str | None = None
    resume: bool = False
    save_every: int = 0
    storage: str = "fp16"
    device: str = "cuda" if torch.cuda.is_available() else "cpu"
    git_commit: str | None = None
    command: str | None = None
    progress: bool = True

    def check(self) -> None:
        if self.method not in ("miccai", "tmi"):
            raise ValueError(f"unknown method {self.method!r}: choose 'miccai' or 'tmi'")
        for name in ("pose_range", "offset_range"):
            value = getattr(self, name)
            if value is not None and value not in POSE_RANGES:
                raise ValueError(f"unknown {name} {value!r}: choose one of {sorted(POSE_RANGES)}")
        overlap = set(self.train_subjects) & set(self.val_subjects)
        if overlap:
            raise ValueError(f"subjects {sorted(overlap)} are in both the training and the validation split")
        if not self.train_subjects or not self.val_subjects:
            raise ValueError("need at least one training and one validation subject")
        check_positive_ints(self, ("phantom_shape", "detector", "batch_size", "subjects_per_step", "steps", "val_samples", "val_every"))
        if self.batch_size < self.subjects_per_step:
            raise ValueError(f"batch_size {self.batch_size} is smaller than subjects_per_step {self.subjects_per_step}")
        for name in ("lr", "grad_clip", "projection_step"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        check_time_budget(self.time_budget)
        if not isinstance(self.save_every, int) or isinstance(self.save_every, bool) or self.save_every < 0:
            raise ValueError(f"save_every must be a non-negative integer (0: at every validation), got {self.save_every!r}")
        from ..checkpoint import STORAGE_FORMATS

        if self.storage not in STORAGE_FORMATS:
            raise ValueError(f"unknown storage {self.storage!r}: choose one of {STORAGE_FORMATS}")
        Geometry.from_dict(self.geometry)
        check_model_config(self.method, self.model_arguments())

    def model_arguments(self) -> dict:
        """``model_config`` as the model is built from it: TMI reads images of the projection detector
        unless ``image_size`` says otherwise."""
        if not isinstance(self.model_config, dict):
            raise ValueError(f"model_config must be a dict of model arguments, got {self.model_config!r}")
        config = dict(self.model_config)
        if self.method == "tmi":
            config.setdefault("image_size", [self.detector, self.detector])
        return config

    @property
    def use_augment(self) -> bool:
        return self.method == "tmi" if self.augment is None else bool(self.augment)

    @property
    def output_name(self) -> str:
        """The checkpoint's file name in ``out``: ``<method>.safetensors``."""
        return f"{self.method}.safetensors"


def augment(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Per image: min-max to [0, 1], gamma in exp(U(-0.4, 0.4)), a linear intensity ramp of up to
    +-0.15 across the field in a random direction, Gaussian noise of standard deviation U(0, 0.04).
    (Brightness / contrast changes are not drawn: the encoders standardise every image.)"""
    B, H, W = images.shape
    dev, dt = images.device, images.dtype
    lo = images.amin(dim=(1, 2), keepdim=True)
    hi = images.amax(dim=(1, 2), keepdim=True)
    x = (images - lo) / (hi - lo).clamp_min(1e-12)
    r = lambda *s: torch.rand(s, generator=generator).to(device=dev, dtype=dt)  # noqa: E731
    gamma = torch.exp((r(B, 1, 1) * 2 - 1) * 0.4)
    x = x.clamp_min(0).pow(gamma)
    angle = r(B, 1, 1) * 2 * math.pi
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, H, device=dev, dtype=dt), torch.linspace(-1, 1, W, device=dev, dtype=dt),
                            indexing="ij")
    x = x + (r(B, 1, 1) * 0.15) * (torch.cos(angle) * xx + torch.sin(angle) * yy)
    noise = torch.randn((B, H, W), generator=generator).to(device=dev, dtype=dt)
    return x + r(B, 1, 1) * 0.04 * noise


@dataclass
class Cases:
    """Training or validation cases: ``subject`` (N,) ids, ``truth`` / ``start`` (N, 6) deg, mm,
    ``target`` (N, h, w) at the projection detector (not yet augmented or prepared)."""

    subject: torch.Tensor
    truth: torch.Tensor
    start: torch.Tensor
    target: torch.Tensor


def make_cases(volumes: dict[int, Volume], subjects: list[int], n: int, pose_range: str, offset_range: str,
               geometry: Geometry, proj: Geometry, generator: torch.Generator) -> Cases:
    """``n`` cases spread over ``subjects`` (in turn), targets rendered at ``geometry`` and resampled
    to ``proj``'s detector."""
    device = volumes[subjects[0]].device
    subject = torch.tensor([subjects[i % len(subjects)] for i in range(n)])
    truth = sample_poses(n, pose_range, generator)
    scale = 0.05 + 0.95 * torch.rand((n, 1), generator=generator)
    start = truth + sample_poses(n, offset_range, generator) * scale
    target = torch.empty((n, proj.height, proj.width), device=device)
    with torch.no_grad():
        for s in subject.unique().tolist():
            rows = (subject == s).nonzero().flatten()
            image = render(volumes[s], truth[rows].to(device), geometry)
            target[rows.to(device)] = resample_images(image, proj.height, proj.width)
    return Cases(subject, truth.to(device), start.to(device), target)


def pose_gradient(model: LearnedSimilarity, channels: list[Volume], start: torch.Tensor, prepared: torch.Tensor,
                  proj: Geometry, backend: str, create_graph: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(loss (B,), dloss/dx (B, 6)) at ``start``, x the optimiser's coordinates of
    :class:`warpdrr.register.Parameterisation` ("increment": rad about the camera axes, mm) at 0."""
    param = Parameterisation("increment", start)
    x = param.initial().requires_grad_(True)
    pose = param.pose(x, torch.arange(start.shape[0], device=start.device))
    loss = model.similarity(project(channels, pose, proj, backend), prepared)
    (grad,) = torch.autograd.grad(loss.sum(), x, create_graph=create_graph)
    return loss, grad


def training_loss(model: LearnedSimilarity, volume: Volume, cases: Cases, proj: Geometry,
                  augment_generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(rot (N,), trans (N,)) :func:`direction_loss` of ``cases`` (all of one ``volume``), differentiable
    with respect to the model's weights: the gradient is taken through the torch renderer with
    ``create_graph=True``. ``augment_generator`` jitters the targets with :func:`augment`."""
    target = cases.target if augment_generator is None else augment(cases.target, augment_generator)
    channels = model.channel_volumes(volume)
    prepared = model.prepare_target(target)
    _, g = pose_gradient(model, channels, cases.start, prepared, proj, "torch", create_graph=True)
    return direction_loss(g, geodesic_direction(cases.start, cases.truth))


def evaluate(model: LearnedSimilarity, volumes: dict[int, Volume], cases: Cases, proj: Geometry,
             backend: str = "warp") -> dict:
    """Direction loss and gradient statistics of ``model`` on ``cases`` (first derivatives only)."""
    rot_all, trans_all, grads = [], [], []
    order = []
    for s in cases.subject.unique().tolist():
        rows = (cases.subject == s).nonzero().flatten().to(cases.start.device)
        with torch.no_grad():
            channels = [Volume(v.values.detach(), v.spacing) for v in model.channel_volumes(volumes[s])]
            prepared = model.prepare_target(cases.target[rows])
        _, g = pose_gradient(model, channels, cases.start[rows], prepared, proj, backend, create_graph=False)
        rot, trans = direction_loss(g, geodesic_direction(cases.start[rows], cases.truth[rows]))
        rot_all.append(rot.detach())
        trans_all.append(trans.detach())
        grads.append(g.detach())
        order.append(rows)
    rot, trans, g = torch.cat(rot_all), torch.cat(trans_all), torch.cat(grads)
    return {
        "loss": float((rot + trans).mean()),
        "rot": float(rot.mean()),
        "trans": float(trans.mean()),
        # cos of the angle between the descent direction and the way to the truth, and how often it is
        # below 90 degrees (a small step gets closer).
        "cos_rot": float((1 - rot / 2).mean()),
        "cos_trans": float((1 - trans / 2).mean()),
        "descent_rot": float((rot < 2).double().mean()),
        "descent_trans": float((trans < 2).double().mean()),
        "grad_rot_median": float(g[:, :3].norm(dim=-1).median()),
        "grad_trans_median": float(g[:, 3:].norm(dim=-1).median()),
        "n": int(rot.numel()),
    }


class LearnTask:
    """The learned similarity's side of :class:`warpdrr.training.TrainingLoop`: one Adam step on the
    direction loss of ``batch_size`` fresh cases per :meth:`train_step`, drawn from a generator seeded
    by (seed, step, rank); :meth:`validate` scores the fixed validation cases with the Warp renderer."""

    def __init__(self, cfg: LearnConfig, model: LearnedSimilarity, volumes: dict, val: Cases, geometry: Geometry,
                 proj: Geometry, dist: Distributed) -> None:
        self.cfg, self.model, self.volumes, self.val = cfg, model, volumes, val
        self.geometry, self.proj, self.dist = geometry, proj, dist
        self.optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        self.offset_range = cfg.offset_range or cfg.pose_range
        self.skipped = 0

    def train_step(self, step: int) -> float | None:
        cfg, model = self.cfg, self.model
        data_gen = seeded_generator(cfg.seed, 1, step, self.dist.rank)
        aug_gen = seeded_generator(cfg.seed, 3, step, self.dist.rank) if cfg.use_augment else None
        model.train()
        pick = torch.randperm(len(cfg.train_subjects), generator=data_gen)[: cfg.subjects_per_step]
        chosen = [cfg.train_subjects[i] for i in pick.tolist()]
        per_subject = cfg.batch_size // cfg.subjects_per_step
        extra = cfg.batch_size - per_subject * len(chosen)
        self.optimizer.zero_grad(set_to_none=True)
        total, finite = 0.0, True
        for k, s in enumerate(chosen):
            n = per_subject + (1 if k < extra else 0)
            cases = make_cases(self.volumes, [s], n, cfg.pose_range, self.offset_range, self.geometry, self.proj, data_gen)
            rot, trans = training_loss(model, self.volumes[s], cases, self.proj, aug_gen)
            loss = (rot + trans).sum() / cfg.batch_size
            if not bool(torch.isfinite(loss)):
                finite = False
                break
            loss.backward()  # per subject: frees that subject's double-backward graph at once
            total += float(loss.detach())
        # Every process must take part in the gradient average, finite or not, and skip together.
        finite = self.dist.agree(finite)
        if finite:
            self.dist.average_gradients(model)
            norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            finite = self.dist.agree(bool(torch.isfinite(norm)))
        if finite:
            self.optimizer.step()
            self.skipped = 0
        else:
            self.skipped += 1
            warnings.warn(f"learn {cfg.method}: non-finite loss or gradient at step {step + 1}; step skipped")
            if self.skipped >= 10:
                raise FloatingPointError(f"10 steps in a row were not finite (at step {step + 1}): lower --lr")
            return None  # a skipped step has no loss to average
        return total

    def validate(self) -> dict:
        self.model.eval()
        v = evaluate(self.model, self.volumes, self.val, self.proj)
        return {**v, "summary": f"{v['loss']:.3f} (cos rot {v['cos_rot']:.2f}, trans {v['cos_trans']:.2f})"}

    def extra_state(self) -> dict:
        return {"skipped": self.skipped}

    def load_extra_state(self, state: dict) -> None:
        self.skipped = int(state.get("skipped", 0))


# Fields that must match for resume to continue a run rather than start a different one.
_RESUME_KEYS = ("method", "pose_range", "offset_range", "train_subjects", "val_subjects", "phantom_shape", "geometry",
                "detector", "projection_step", "model_config", "batch_size", "subjects_per_step", "lr", "grad_clip",
                "augment", "val_samples", "seed", "storage")


def train(cfg: LearnConfig, volumes: dict[int, Volume] | None = None) -> tuple[LearnedSimilarity, dict]:
    """Train one learned similarity as ``cfg`` says, save the best-validation weights into
    ``cfg.out`` (``<method>.safetensors`` + a ``.json`` copy of the metadata; default a new run
    folder under ``runs/``, never the package) and return (model, metadata); ``model.saved_path``
    says where the file went.

    ``volumes`` (subject id -> Volume) replaces the built-in phantoms (tests, other cohorts). The
    output folder and the resumable state are checked before any work (see
    :class:`warpdrr.training.TrainingLoop`).
    """
    t_start = time.perf_counter()
    cfg.check()
    dist = distributed(cfg.device)
    try:
        out_path = None
        if dist.main:
            out = output_folder(cfg.out, f"warpdrr-learn-{cfg.method}", [cfg.output_name, cfg.output_name.replace(".safetensors", ".json")],
                                overwrite=cfg.overwrite)
            out_path = out / cfg.output_name
        state_path = cfg.state_path or (None if out_path is None else out_path.with_suffix(".state.pt"))
        loop = TrainingLoop(
            LoopSettings(
                steps=cfg.steps, val_every=cfg.val_every, time_budget=cfg.time_budget, validate_first=True,
                state_path=state_path, resume=cfg.resume, overwrite=cfg.overwrite, save_every=cfg.save_every,
                settings={k: asdict(cfg)[k] for k in _RESUME_KEYS} | {"world_size": dist.world},
                progress=cfg.progress, desc=f"learn {cfg.method}",
            ),
            dist,
        )
        device = dist.device
        geometry = Geometry.from_dict(cfg.geometry)
        proj = projection_geometry(geometry, cfg.detector, cfg.projection_step)
        offset_range = cfg.offset_range or cfg.pose_range
        subjects = list(cfg.train_subjects) + list(cfg.val_subjects)
        volumes = cohort(subjects, cfg.phantom_shape, device, volumes)

        torch.manual_seed(cfg.seed)
        model = build_model(cfg.method, cfg.model_arguments()).to(device)
        val = make_cases(volumes, list(cfg.val_subjects), cfg.val_samples, cfg.pose_range, offset_range, geometry, proj,
                         seeded_generator(cfg.seed, 2))
        task = LearnTask(cfg, model, volumes, val, geometry, proj, dist)
        result = loop.run(task, started=t_start)

        model.load_state_dict(result.best_state)
        model.eval()
        final = evaluate(model, volumes, val, proj)
        from .. import checkpoint as ckpt

        stored = copy.deepcopy(model)
        stored.load_state_dict(ckpt.dequantize_state(ckpt.quantize_state(
            {k: v.detach().cpu() for k, v in model.state_dict().items()}, cfg.storage)))
        stored_eval = evaluate(stored.to(device), volumes, val, proj)
        from ..checkpoint import git_commit

        first = result.history[0]
        metadata = {
            "method": cfg.method,
            "pose_range": cfg.pose_range,
            "offset_range": offset_range,
            "train_subjects": list(cfg.train_subjects),
            "val_subjects": list(cfg.val_subjects),
            "phantom_shape": cfg.phantom_shape,
            "target_geometry": geometry.to_dict(),
            "projection_geometry": proj.to_dict(),
            "augment": cfg.use_augment,
            "steps": result.steps,
            "steps_requested": cfg.steps,
            "samples_seen": result.steps * cfg.batch_size * dist.world,
            "stopped_by_time_budget": result.stopped_by_time_budget,
            "best_step": result.best_step,
            "batch_size": cfg.batch_size,
            "subjects_per_step": cfg.subjects_per_step,
            "world_size": dist.world,
            "lr": cfg.lr,
            "grad_clip": cfg.grad_clip,
            "optimizer": "Adam",
            "loss": "|unit(dL/dw) + unit(w*)|^2 + |unit(dL/dt) + unit(t* - t)|^2 (increment coordinates at the start)",
            "untrained_val": {k: v for k, v in first.items() if k not in ("step", "train", "summary")},
            "val": final,
            "gradient_scale": {"rot_per_rad": final["grad_rot_median"], "trans_per_mm": final["grad_trans_median"]},
            "storage": {"val_loss_fp32": final["loss"], "val_loss_stored": stored_eval["loss"]},
            "seed": cfg.seed,
            "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "train_seconds": round(result.seconds, 1),
            "git_commit": cfg.git_commit or git_commit(),
            "command": cfg.command,
            "history": [[h["step"], None if h["train"] is None else round(h["train"], 4), round(h["loss"], 4)]
                        for h in result.history],
            "config": {k: v for k, v in asdict(cfg).items() if k not in ("progress",)},
        }
        if out_path is not None:
            write_outputs(out_path, lambda staged: save_model(model, staged, metadata, cfg.storage),
                          overwrite=cfg.overwrite)
        else:
            model.metadata = metadata
        model.saved_path = out_path
        dist.barrier()
        return model, model.metadata
    finally:
        dist.close()
