"""A patient-specific initializer: trained in minutes on the patient's own CT, for X-ray-like images.

    >>> import init_net, warpdrr
    >>> volume = warpdrr.load_ct("ct.nii.gz")           # whole: a radiograph shows soft tissue too
    >>> net = init_net.fit(volume, pose_range="gao", time_budget=200, out_dir="runs/patient")   # GPU
    >>> theta0 = net.predict(xray, volume=volume)      # (B, 6) deg, mm; warns if volume is another CT

The shipped initializers learnt the procedural phantoms; a real patient's anatomy differs from them
more than they differ from each other. Before surgery the patient's CT is always there, so the
network can learn that one anatomy (as xvr does): :func:`fit` trains on DRRs of that CT rendered
through the radiograph simulator (:func:`warpdrr.simulate_xray`) at poses drawn uniformly in the
pose range, with the realism of every group of ``group`` images drawn at random
(:func:`warpdrr.simulate.sample_realism`, per image: tube potential and filtration, photon count,
detector blur, scatter, tone curve, inversion, collimation, soft tissue on or off; per group: heel
effect and anatomy added beyond, or cut off at, the CT's superior and inferior faces), and, on this
side, a further random crop of the CT along the body axis (``crop_probability``; real X-rays show
anatomy above and below the CT's cut faces, and the network should not rely on where the CT ends). Nothing is stored on disk:
every step renders a fresh batch on the training device, drawn from a generator seeded by
(seed, step, rank), so a resumed run sees the same data as an uninterrupted one. A run that starts
from a checkpoint file draws its training images under that file's hash as well, so training on
from an earlier run of the same seed does not replay the images it was trained on; the validation
and per-level poses depend on the seed alone, so both runs are scored on the same ones.

Starting weights (``init``): ``"cohort"`` fine-tunes the shipped cohort checkpoint of variant "1"
for the range (for the "2" variants its first-layer filters go to the target channel and the extra
channels start at zero, the same rule as for ImageNet weights), ``"scratch"`` starts from
torchvision's random initialisation, or a path to any initializer checkpoint of this variant.
``"cohort"`` is the default; ``bench/patient_initializer.py`` measures the two against each other.

Validation: ``val_samples`` held-out poses with their own realism draws, scored every
``val_every`` steps (the error in deg / mm is shown as it trains); the best weights are kept. At the
end each named realism level of :data:`warpdrr.simulate.REALISM_LEVELS` is scored on
``level_samples`` further held-out poses (``metadata["errors_by_level"]``, paper-style RMSE).

The checkpoint records the CT it was trained for (``metadata["ct"]``, :func:`ct_record`: the file's
SHA-256, the label map and ids, the volume's shape, spacing and content hash);
:meth:`init_net.Initializer.predict` warns when it is given another volume.
"""

from __future__ import annotations

import hashlib
import math
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from warpdrr import POSE_RANGES, Geometry, Volume, render, sample_poses
from warpdrr import checkpoint as ckpt
from warpdrr.training import (
    LoopSettings,
    TrainingLoop,
    check_positive_ints,
    check_time_budget,
    distributed,
    output_folder,
    seeded_generator,
)

from .encoding import check_variant, normalize_drr
from .model import Initializer
from .train import Examples, InitializerTask, checkpoint_files, evaluate, finish

__all__ = [
    "PatientConfig",
    "fit",
    "fit_or_load",
    "ct_record",
    "volume_fingerprint",
    "simulate_examples",
    "patient_checkpoint_name",
    "INITS",
]

INITS = ("cohort", "scratch")


def volume_fingerprint(volume: Volume) -> str:
    """SHA-256 (hex) of a volume's content: shape, spacing, attenuation values and HU grid (if any),
    as float32 bytes. Equal for the same CT loaded with the same settings, on any device."""
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
    h = hashlib.sha256()
    h.update(repr((tuple(volume.shape), tuple(float(s) for s in volume.spacing))).encode())
    h.update(volume.values.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    if volume.hu is not None:
        h.update(b"hu")
        h.update(volume.hu.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()


def ct_record(volume: Volume, path=None, labels=None, keep=None, load_options: dict | None = None) -> dict:
    """What a patient-specific checkpoint records about its CT (``metadata["ct"]``).

    Args:
        volume: the :class:`warpdrr.Volume` trained on.
        path: the CT file or DICOM folder it was loaded from (None: made in Python).
        labels: the label map file (or None); ``keep``: the label ids kept (or None: every positive label).
        load_options: the other :func:`warpdrr.load_ct` arguments used (e.g. ``{"shape": 128}``).

    Returns:
        ``{"file", "sha256", "labels": {"file", "sha256", "keep"} | None, "shape", "spacing_mm",
        "volume_sha256", "load_options"}``; ``sha256`` of a DICOM folder hashes its files' names and
        bytes in name order.
    """
    record = {
        "file": None, "sha256": None, "labels": None, "shape": list(volume.shape),
        "spacing_mm": [float(s) for s in volume.spacing], "volume_sha256": volume_fingerprint(volume),
        "load_options": dict(load_options or {}),
    }
    if path is not None:
        path = Path(path)
        record["file"] = path.name
        if path.is_dir():
            h = hashlib.sha256()
            for f in sorted(p for p in path.iterdir() if p.is_file()):
                h.update(f.name.encode())
                h.update(ckpt.sha256_file(f).encode())
            record["sha256"] = h.hexdigest()
        else:
            record["sha256"] = ckpt.sha256_file(path)
    if labels is not None:
        record["labels"] = {
            "file": Path(labels).name if isinstance(labels, (str, Path)) else None,
            "sha256": ckpt.sha256_file(labels) if isinstance(labels, (str, Path)) else None,
            "keep": None if keep is None else [int(k) for k in keep],
        }
    return record


def patient_checkpoint_name(variant: str, pose_range: str, fingerprint: str) -> str:
    """``initializer-<variant>-<range>-ct<first 12 hex of the volume fingerprint>.safetensors``."""
    return f"initializer-{variant}-{pose_range}-ct{fingerprint[:12]}.safetensors"


def _simulator():
    from warpdrr.simulate import REALISM_LEVELS, sample_realism, simulate_xray

    return simulate_xray, REALISM_LEVELS, sample_realism


def _crop_ct(volume: Volume, generator: torch.Generator, max_fraction: float) -> Volume:
    """``volume`` with a random slab of up to ``max_fraction`` of its extent set to air at each end
    of axis 1 (superior -> inferior): a CT cut off elsewhere along the body."""
    n = volume.shape[1]
    top, bottom = (torch.rand(2, generator=generator) * max_fraction * n).long().tolist()
    if top == 0 and bottom == 0:
        return volume
    keep = torch.zeros(n, dtype=torch.bool, device=volume.device)
    keep[top : n - bottom] = True
    values = volume.values.detach() * keep[None, :, None]
    hu = None if volume.hu is None else torch.where(keep[None, :, None], volume.hu, torch.full_like(volume.hu, -1000.0))
    return Volume(values, volume.spacing, hu=hu)


def simulate_examples(volume: Volume, poses: torch.Tensor, geometry: Geometry, generator: torch.Generator, *,
                      realism="random", group: int = 16, crop_probability: float = 0.0,
                      crop_fraction: float = 0.2) -> torch.Tensor:
    """(B, H, W) X-ray-like images of ``volume`` at ``poses`` (B, 6; deg, mm) through
    :func:`warpdrr.simulate_xray`, on the volume's device.

    ``realism``: ``"random"`` draws the options of every ``group`` consecutive images with
    :func:`warpdrr.simulate.sample_realism` (``generator``; per image, except the heel and the
    extension beyond the CT's faces, which a group shares); a level name of
    :data:`warpdrr.simulate.REALISM_LEVELS` or a dict of ``simulate_xray`` options uses those for all.
    With probability ``crop_probability`` a group's CT is cut off along the body axis first
    (:func:`_crop_ct`, up to ``crop_fraction`` at each end). The noise seed of each group is drawn
    from ``generator`` too, so the images are a function of the generator's state.
    """
    simulate_xray, levels, sample_realism = _simulator()
    if isinstance(realism, str) and realism != "random":
        if realism not in levels:
            raise ValueError(f"unknown realism level {realism!r}: choose 'random' or one of {sorted(levels)}")
        fixed = dict(levels[realism])
    elif isinstance(realism, dict):
        fixed = dict(realism)
    elif realism == "random":
        fixed = None
    else:
        raise TypeError(f"realism must be 'random', a level name or a dict of options, got {type(realism).__name__}")
    out = torch.empty((poses.shape[0], geometry.height, geometry.width), device=volume.device)
    with torch.no_grad():
        for start in range(0, poses.shape[0], group):
            sl = slice(start, start + group)
            n = min(group, poses.shape[0] - start)
            options = sample_realism(n, generator) if fixed is None else fixed
            seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator))
            vol = volume
            if crop_probability > 0 and float(torch.rand((), generator=generator)) < crop_probability:
                vol = _crop_ct(volume, generator, crop_fraction)
            out[sl] = simulate_xray(vol, poses[sl].to(volume.device), geometry, **options, seed=seed)
    return out


@dataclass
class PatientConfig:
    """Everything a patient-specific training run depends on (stored in the checkpoint's metadata).

    Units: poses deg / mm; ``time_budget`` seconds of wall time from the start of :func:`fit`
    (validation set included) after which no step starts that would not end in time; ``lr`` per Adam
    step. ``steps`` caps the steps (the budget usually ends the run first). ``batch_size`` images per
    step and process; ``group`` images per simulator call share the realism options drawn per group
    (heel, extension beyond the CT's faces). ``storage``: the checkpoint's weights, ``"fp16"`` (22 MB)
    or ``"int8"`` (11 MB; then the last ``qat_fraction`` of the steps or of the time budget trains
    with int8-rounded weights, as cohort training does, so storing them changes nothing). ``out_dir``: folder
    of the checkpoint (None with ``save=True``: a run folder under ``runs/``); ``state_path``: the
    resumable state (None: beside the checkpoint). ``geometry``: the C-arm the X-rays come from, a
    :class:`warpdrr.Geometry` or its ``to_dict()`` (stored as the latter).
    """

    variant: str = "1"
    pose_range: str = "gao"
    geometry: dict = field(default_factory=lambda: Geometry.paper().to_dict())
    init: str = "cohort"
    time_budget: float | None = 300.0
    steps: int = 1_000_000
    batch_size: int = 128
    group: int = 16
    lr: float = 1e-4
    realism: str = "random"
    crop_probability: float = 0.3
    val_samples: int = 256
    val_every: int = 100
    level_samples: int = 128
    seed: int = 0
    amp: bool = True
    storage: str = "fp16"
    qat_fraction: float = 0.2
    save: bool = True
    out_dir: str | None = None
    state_path: str | None = None
    resume: bool = False
    overwrite: bool = False
    device: str = "cuda" if torch.cuda.is_available() else "cpu"
    git_commit: str | None = None
    command: str | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.geometry, Geometry):  # a Geometry is stored as its fields (plain values)
            self.geometry = self.geometry.to_dict()

    def check(self) -> None:
        check_variant(self.variant)
        if self.pose_range not in POSE_RANGES:
            raise ValueError(f"unknown pose range {self.pose_range!r}: choose one of {sorted(POSE_RANGES)}")
        if not isinstance(self.init, (str, Path)) or (str(self.init) not in INITS and not Path(self.init).is_file()):
            raise ValueError(f"init must be one of {INITS} or an initializer checkpoint file, got {self.init!r}")
        check_time_budget(self.time_budget)
        check_positive_ints(self, ("steps", "batch_size", "group", "val_samples", "val_every"))
        if not isinstance(self.level_samples, int) or isinstance(self.level_samples, bool) or self.level_samples < 0:
            raise ValueError(f"level_samples must be a non-negative integer (0: no per-level errors), got {self.level_samples!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a positive number, got {self.lr!r}")
        if not (isinstance(self.qat_fraction, (int, float)) and 0 <= self.qat_fraction <= 1):
            raise ValueError(f"qat_fraction must be in [0, 1], got {self.qat_fraction!r}")
        if not (isinstance(self.crop_probability, (int, float)) and 0 <= self.crop_probability <= 1):
            raise ValueError(f"crop_probability must be in [0, 1], got {self.crop_probability!r}")
        if self.storage not in ckpt.STORAGE_FORMATS:
            raise ValueError(f"unknown storage {self.storage!r}: choose one of {ckpt.STORAGE_FORMATS}")
        if not isinstance(self.realism, (str, dict)):
            raise TypeError(f"realism must be 'random', a level name or a dict of options, got {self.realism!r}")
        if isinstance(self.realism, str) and self.realism != "random":
            _, levels, _ = _simulator()
            if self.realism not in levels:
                raise ValueError(f"unknown realism level {self.realism!r}: choose 'random' or one of {sorted(levels)}")
        if not isinstance(self.geometry, dict):
            raise TypeError(f"geometry must be a warpdrr.Geometry or its to_dict(), got {type(self.geometry).__name__}")
        Geometry.from_dict(self.geometry)


# Fields that must match for resume to continue a run rather than start a different one.
_RESUME_KEYS = ("variant", "pose_range", "geometry", "init", "batch_size", "group", "lr", "realism",
                "crop_probability", "val_samples", "seed", "storage", "qat_fraction")


def _starting_model(cfg: PatientConfig, geometry: Geometry) -> tuple[Initializer, dict]:
    """The initializer to train and a record of where its weights came from."""
    model = Initializer(cfg.variant, geometry, cfg.pose_range)
    if cfg.init == "scratch":
        return model, {"init": "scratch"}
    if cfg.init == "cohort":
        from . import checkpoint_path

        source = checkpoint_path("1", cfg.pose_range)
        if not source.is_file():
            raise FileNotFoundError(f"init='cohort': the shipped checkpoint {source} is missing; use init='scratch'")
    else:
        source = Path(cfg.init)
    start = Initializer.load(source)
    if start.pose_range != cfg.pose_range:
        raise ValueError(f"init {str(source)!r} was trained for the {start.pose_range!r} range, this run is {cfg.pose_range!r}")
    if start.variant != "1" and start.variant != cfg.variant:
        raise ValueError(f"init {str(source)!r} is variant {start.variant!r}; it can start variant {start.variant!r} or be variant '1'")
    own, theirs = model.state_dict(), start.state_dict()
    for k, v in theirs.items():
        if k == "net.conv1.weight" and v.shape != own[k].shape:
            # A variant-1 first layer starts a "2" variant: its filters read the target channel, the
            # moving image and the PE / AC channels start at zero (as for ImageNet weights).
            conv = torch.zeros_like(own[k])
            conv[:, :1] = v
            own[k] = conv
        else:
            own[k] = v
    model.load_state_dict(own)
    return model, {"init": "cohort" if cfg.init == "cohort" else "file", "init_file": source.name,
                   "init_sha256": ckpt.sha256_file(source), "init_geometry": start.geometry.to_dict()}


class _PatientBatches:
    """Step -> this process's batch: fresh poses and realism, simulated on the volume's device."""

    def __init__(self, volume: Volume, geometry: Geometry, cfg: PatientConfig, rank: int, moving,
                 stream: tuple[int, ...] = ()) -> None:
        self.volume, self.geometry, self.cfg, self.rank, self.moving = volume, geometry, cfg, rank, moving
        self.stream = stream

    def __call__(self, step: int):
        g = seeded_generator(self.cfg.seed, 1, step, self.rank, *self.stream)
        poses = sample_poses(self.cfg.batch_size, self.cfg.pose_range, g)
        images = simulate_examples(self.volume, poses, self.geometry, g, realism=self.cfg.realism,
                                   group=self.cfg.group, crop_probability=self.cfg.crop_probability)
        return normalize_drr(images, False, "simulated X-ray"), self.moving, poses.to(self.volume.device)


def _examples(volume, geometry, cfg, n, salt, realism, moving) -> Examples:
    g = seeded_generator(cfg.seed, salt)
    poses = sample_poses(n, cfg.pose_range, g)
    images = simulate_examples(volume, poses, geometry, g, realism=realism, group=cfg.group,
                               crop_probability=cfg.crop_probability if realism == "random" else 0.0)
    return Examples(normalize_drr(images, False, "simulated X-ray"), moving, poses.to(volume.device))


def fit(volume: Volume, config: PatientConfig | None = None, *, ct: dict | None = None, **options) -> Initializer:
    """Train an initializer for one patient's CT (see the module docstring) and return it with the
    best validation weights, in eval mode on the training device.

    Args:
        volume: the patient's :class:`warpdrr.Volume` with its HU grid (``volume.hu``, which
            :func:`warpdrr.load_ct` fills; the simulator needs it), on any device.
        config: a :class:`PatientConfig`, or None to build one from ``options`` (its field names:
            ``variant``, ``pose_range``, ``time_budget``, ``init``, ``out_dir``, ``device`` ...).
        ct: the CT record to store (:func:`ct_record`); default: one made from ``volume`` alone.

    With ``save`` (default) the checkpoint (``initializer-<variant>-<range>-ct<hash>.safetensors`` and
    a ``.json``) is written into ``out_dir`` (default a new run folder under ``runs/``), which is
    checked before anything is rendered; ``metadata["saved_path"]`` is not stored, the path is in
    the returned model's ``saved_path``. Everything is checked before any training starts
    (ValueError / TypeError / FileNotFoundError naming the problem).
    """
    start = time.perf_counter()
    if config is None:
        config = PatientConfig(**options)
    elif options:
        raise TypeError(f"pass either config or keyword options, not both ({sorted(options)})")
    cfg = config
    cfg.check()
    if not isinstance(volume, Volume):
        raise TypeError(f"volume must be a warpdrr.Volume, got {type(volume).__name__}")
    if volume.hu is None:
        raise ValueError("volume has no HU grid (volume.hu): the radiograph simulator needs it; load the CT with "
                         "warpdrr.load_ct, which fills it")
    ct = ct_record(volume) if ct is None else dict(ct)
    if ct.get("volume_sha256") != volume_fingerprint(volume):
        raise ValueError("ct record does not describe this volume (its volume_sha256 differs): make it with ct_record(volume, ...)")
    geometry = Geometry.from_dict(cfg.geometry)
    name = patient_checkpoint_name(cfg.variant, cfg.pose_range, ct["volume_sha256"])
    dist = distributed(cfg.device)
    try:
        out_path = None
        if cfg.save and dist.main:
            out = output_folder(cfg.out_dir, f"init-net-patient-{cfg.variant}-{cfg.pose_range}", checkpoint_files(name),
                                overwrite=cfg.overwrite)
            out_path = out / name
        state_path = cfg.state_path or (None if out_path is None else out_path.with_suffix(".state.pt"))
        loop = TrainingLoop(
            LoopSettings(
                steps=cfg.steps, val_every=cfg.val_every, time_budget=cfg.time_budget, validate_first=True,
                final_fraction=cfg.qat_fraction if cfg.storage == "int8" else 0.0,
                # The state (weights, Adam, best weights: ~200 MB) every 10th validation, not every one;
                # an interrupted or finished run writes it anyway.
                save_every=10 * cfg.val_every,
                state_path=state_path, resume=cfg.resume, overwrite=cfg.overwrite,
                settings={k: asdict(cfg)[k] for k in _RESUME_KEYS} | {"volume_sha256": ct["volume_sha256"],
                                                                       "world_size": dist.world},
                progress=cfg.progress, desc=f"init-net patient {cfg.variant}/{cfg.pose_range}",
            ),
            dist,
        )
        device = dist.device
        if device.type == "cuda":
            torch.backends.cudnn.benchmark = True
        model, init_record = _starting_model(cfg, geometry)
        model = model.to(device)
        vol = volume.to(device)
        moving = None
        if model.n_images == 2:
            with torch.no_grad():
                moving = normalize_drr(render(vol, torch.zeros((1, 6), device=device), geometry), False, "zero-pose DRR")
        val = _examples(vol, geometry, cfg, cfg.val_samples, 2, cfg.realism, moving)
        torch.manual_seed(cfg.seed)
        stream = (int(init_record["init_sha256"][:12], 16),) if init_record["init"] == "file" else ()
        batches = _PatientBatches(vol, geometry, cfg, dist.rank, moving, stream)
        task = InitializerTask(model, dist, batches, val, cfg.lr, amp=cfg.amp, int8_final=cfg.storage == "int8")
        result = loop.run(task, started=start)
        untrained = result.history[0] if result.history and result.history[0]["step"] == 0 else None
        metadata = {
            "kind": "patient",
            "ct": ct,
            **init_record,
            "realism": cfg.realism if isinstance(cfg.realism, str) else dict(cfg.realism),
            "crop_probability": cfg.crop_probability,
            "steps": result.steps,
            "steps_requested": cfg.steps,
            "best_step": result.best_step,
            "samples_seen": result.steps * cfg.batch_size * dist.world,
            "batch_size": cfg.batch_size,
            "group": cfg.group,
            "lr": cfg.lr,
            "seed": cfg.seed,
            "val_samples": cfg.val_samples,
            "time_budget": cfg.time_budget,
            "amp_bf16": task.amp,
            "untrained_val": None if untrained is None else {k: untrained[k] for k in ("loss", "rot_rmse", "trans_rmse")},
            "git_commit": cfg.git_commit,
            "command": cfg.command,
            "history": [[h["step"], None if h["train"] is None else round(h["train"], 4), round(h["loss"], 4),
                         round(h["rot_rmse"], 4), round(h["trans_rmse"], 4)] for h in result.history],
        }
        metadata["errors_by_level"] = None
        if cfg.level_samples:
            _, levels, _ = _simulator()
            by_level = {}
            model.load_state_dict(result.best_state)
            for k, level in enumerate(sorted(levels)):
                ex = _examples(vol, geometry, cfg, cfg.level_samples, 100 + k, level, moving)
                e = evaluate(model, ex)
                by_level[level] = {"rot_rmse": e["rot_rmse"], "trans_rmse": e["trans_rmse"], "mae": e["mae"],
                                   "cases": cfg.level_samples}
            metadata["errors_by_level"] = by_level
        model = finish(model, result, val, cfg.storage, dist, metadata, out_path, overwrite=cfg.overwrite)
        dist.barrier()
        return model.eval()
    finally:
        dist.close()


def fit_or_load(volume: Volume, folder, *, variant: str = "1", pose_range: str = "gao", geometry: Geometry | None = None,
                time_budget: float = 300.0, ct: dict | None = None, **options) -> Initializer:
    """The patient-specific initializer of ``volume`` in ``folder``: loaded when a checkpoint of this
    variant, range and geometry made for this very volume (same content hash) is there, else trained
    with :func:`fit` for ``time_budget`` seconds and saved there. For benchmarks and the demo, which
    ask for "the" patient-specific start of a CT. ``options`` go to :class:`PatientConfig`.

    Returns the initializer in eval mode on ``options.get("device")`` (default: the training device).
    """
    geometry = Geometry.paper() if geometry is None else geometry
    fingerprint = volume_fingerprint(volume)
    path = Path(folder) / patient_checkpoint_name(variant, pose_range, fingerprint)
    device = options.get("device", PatientConfig.device)
    if path.is_file():
        model = Initializer.load(path, device=device)
        meta = model.metadata
        if (meta.get("ct") or {}).get("volume_sha256") == fingerprint and model.geometry == geometry \
                and meta.get("variant") == variant and meta.get("pose_range") == pose_range:
            return model
        warnings.warn(f"{path} is not a checkpoint of this volume, variant, range and geometry: training a new one")
        options["overwrite"] = True
    return fit(volume, ct=ct, variant=variant, pose_range=pose_range, geometry=geometry.to_dict(),
               time_budget=time_budget, out_dir=str(folder), **options)
