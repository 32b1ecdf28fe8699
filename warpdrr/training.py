"""The one training loop of the networks warpdrr trains: the initializer (:mod:`init_net`) and the
learned similarities (:mod:`warpdrr.learned`).

A *task* owns what differs between them: the network, its optimiser, where its data come from, its
loss and its validation score. :class:`TrainingLoop` owns what is the same:

* **steps and the time budget.** The loop runs optimiser steps ``0, 1, ...`` up to
  ``LoopSettings.steps``. With a time budget (seconds of wall time from ``started``, data and
  validation sets included) no step starts that would not end, with the validation that follows it,
  inside the budget (estimated from the running mean of earlier steps and validations).
* **validation and the best weights.** Every ``val_every`` steps, and after the last step, the task
  scores the current weights; the weights of the best (lowest) ``"loss"`` are kept and returned.
* **a final phase.** With ``final_fraction > 0`` the last fraction of the steps or of the time budget,
  whichever comes first, is run after ``task.begin_final_phase()`` (the initializer's int8-aware
  epochs); the best weights of that phase are the result, the best before it is reported beside.
* **progress.** A progress bar shows the training loss, the latest validation score (the task's
  ``"summary"``, e.g. the pose error in deg / mm) and the best one so far.
* **a resumable state**, checked when the loop is made, before any work: ``resume=True`` needs the
  file and the same settings; a run that is not resuming warns before it replaces an earlier state.
  The state is written every ``save_every`` steps (and at the end) with ``status`` ``"running"``;
  a run ended by an exception, Ctrl-C or SIGTERM writes it with ``status`` ``"interrupted"``; only a
  run that finished writes ``"complete"``. Anything but ``"complete"`` is an incomplete run.
* **several GPUs under torchrun** (``WORLD_SIZE`` set): :func:`distributed` starts the process group,
  :meth:`Distributed.wrap` gives torch's ``DistributedDataParallel`` for tasks that call the module,
  :meth:`Distributed.average_gradients` averages the gradients of tasks that do not (double backward).
  Decisions that must agree (stop, switch phase, which validation is best) are rank 0's, broadcast.
  Only rank 0 writes files.
* **outputs**: :func:`output_folder` checks ``--out`` (or makes a run folder under the working
  directory) before any work, :func:`write_outputs` moves finished files into place atomically with
  mode 0644 (:mod:`warpdrr.outputs`), never into the installed package.

Randomness: a task should draw step ``s``'s data from a generator seeded by (seed, s, rank), so a
resumed run sees the data an uninterrupted one would have seen without storing generator states.
"""

from __future__ import annotations

import copy
import datetime
import math
import os
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import torch
import torch.distributed as torch_dist
from tqdm.auto import tqdm

from .bridge import as_device
from .outputs import atomic_write, check_output, package_folders

__all__ = [
    "TrainingTask",
    "LoopSettings",
    "LoopResult",
    "TrainingLoop",
    "Distributed",
    "distributed",
    "output_folder",
    "default_run_folder",
    "write_outputs",
    "seeded_generator",
    "check_time_budget",
    "check_positive_ints",
    "STATE_FORMAT",
]

STATE_FORMAT = "warpdrr-training-state/1"


class TrainingTask(Protocol):
    """What :class:`TrainingLoop` drives.

    Attributes:
        model: the network; its ``state_dict()`` is what the best weights and the state hold.
        optimizer: its optimiser; its ``state_dict()`` goes into the resumable state.

    Methods:
        train_step(step) -> loss: one optimiser step (``step`` counts from 0 over resumed runs too);
            returns the training loss (float or 0-d tensor; tensors are averaged on the device and
            read back only at validation, so a step does not wait for the GPU), or None for a step
            the task skipped (it is left out of the average).
        validate() -> dict: the current weights' score, ``{"loss": float, ...}`` (lower is better),
            optionally ``"summary"``: a short string for the progress bar. Plain floats / strings
            only (it is stored in the history and the state).

    Optional: ``begin_final_phase()`` (called once, when the final phase starts), ``best_weights()``
    -> state dict (the weights that the last ``validate()`` scored, where they are not simply
    ``model.state_dict()``, e.g. int8-rounded ones), ``extra_state()`` -> dict and
    ``load_extra_state(dict)`` (anything else the task must resume).
    """

    model: torch.nn.Module
    optimizer: torch.optim.Optimizer

    def train_step(self, step: int): ...

    def validate(self) -> dict: ...


@dataclass
class LoopSettings:
    """How the loop runs (see the module docstring).

    Args:
        steps: optimiser steps at most (over resumed runs together).
        val_every: validate after every ``val_every`` steps (and after the last step).
        time_budget: seconds of wall time from ``started`` (passed to :meth:`TrainingLoop.run`), or None.
        validate_first: also score the untrained weights (history entry at step 0).
        final_fraction: the last fraction of ``steps`` or of ``time_budget`` run in the task's final
            phase (0: none).
        whole_rounds: the time budget ends the run, and the final phase begins, only right after a
            validation (in whole rounds of ``val_every`` steps: whole epochs for a task whose epoch
            is ``val_every`` steps); the budget check then estimates a whole round.
        state_path: the resumable state file (``.pt``), or None for none.
        resume: continue from ``state_path``.
        overwrite: replace an existing ``state_path`` of another run (without it, and without
            ``resume``, an existing state is an error: it may be all that is left of a long run).
        save_every: steps between state writes (0: at every validation).
        settings: what must be equal for ``resume`` to continue a run rather than start a different one
            (plain values; stored in the state).
        progress: show a progress bar (rank 0 only).
        desc: the progress bar's label.
    """

    steps: int
    val_every: int
    time_budget: float | None = None
    validate_first: bool = False
    final_fraction: float = 0.0
    whole_rounds: bool = False
    state_path: str | Path | None = None
    resume: bool = False
    overwrite: bool = False
    save_every: int = 0
    settings: dict = field(default_factory=dict)
    progress: bool = True
    desc: str = "train"

    def check(self) -> None:
        check_positive_ints(self, ("steps", "val_every"))
        if not isinstance(self.save_every, int) or isinstance(self.save_every, bool) or self.save_every < 0:
            raise ValueError(f"save_every must be a non-negative integer (0: at every validation), got {self.save_every!r}")
        check_time_budget(self.time_budget)
        if not (isinstance(self.final_fraction, (int, float)) and 0 <= self.final_fraction <= 1):
            raise ValueError(f"final_fraction must be in [0, 1], got {self.final_fraction!r}")
        if self.resume and self.state_path is None:
            raise ValueError("resume needs a state file (state_path)")


def check_positive_ints(config, names) -> None:
    """Each attribute of ``config`` named in ``names`` is an int >= 1 (not a bool); ValueError naming
    the first that is not."""
    for name in names:
        value = getattr(config, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")


def check_time_budget(value, name: str = "time_budget") -> None:
    """None or a positive finite number of seconds; ValueError naming ``name`` otherwise."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")


@dataclass
class LoopResult:
    """What a run left.

    Attributes:
        steps: optimiser steps taken in all (resumed runs included).
        best_step: the step after which the best weights were scored (0: the untrained weights).
        best: the best validation dict; ``best_state``: those weights (a state dict on the model's device).
        history: one dict per validation: ``{"step", "train" (mean training loss since the previous
            validation, None at step 0), **validate()}``.
        stopped_by_time_budget: the budget, not ``steps``, ended the run.
        seconds: wall time of this run and of the runs it resumed.
        final_start: the step at which the final phase began (None: it did not).
        before_final: ``{"step", "best", "state"}``: the best before the final phase (None without one).
    """

    steps: int
    best_step: int
    best: dict
    best_state: dict
    history: list[dict]
    stopped_by_time_budget: bool
    seconds: float
    final_start: int | None
    before_final: dict | None


def seeded_generator(seed: int, *salt: int) -> torch.Generator:
    """A CPU generator of a distinct, reproducible stream per (seed, salt...), e.g. (seed, purpose, step)."""
    value = int(seed)
    for s in salt:
        value = value * 1_000_003 + int(s)
    return torch.Generator().manual_seed(value & 0x7FFF_FFFF_FFFF_FFFF)


# ------------------------------------------------------------------------------------ distributed
@dataclass
class Distributed:
    """This process's place in a torchrun job (world 1, rank 0 without one)."""

    world: int = 1
    rank: int = 0
    local_rank: int = 0
    owns_group: bool = False
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        """Rank 0: the process that writes files and shows progress."""
        return self.rank == 0

    def agree(self, flag: bool) -> bool:
        """Rank 0's ``flag`` on every rank (they must stop, switch and keep weights together)."""
        if self.world == 1:
            return bool(flag)
        t = torch.tensor([float(flag)], device=self.device)
        torch_dist.broadcast(t, 0)
        return bool(t.item())

    def wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        """``DistributedDataParallel(model)`` in a job of several processes, else ``model``."""
        if self.world == 1:
            return model
        from torch.nn.parallel import DistributedDataParallel

        ids = [self.device.index] if self.device.type == "cuda" else None
        return DistributedDataParallel(model, device_ids=ids)

    def average_gradients(self, model: torch.nn.Module) -> None:
        """Average the parameters' ``.grad`` over the processes (one all-reduce of one flat buffer),
        for tasks whose loss does not go through :meth:`wrap`'s module call."""
        if self.world == 1:
            return
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        if not grads:
            return
        flat = torch.cat([g.reshape(-1) for g in grads])
        torch_dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for g in grads:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()

    def barrier(self) -> None:
        if self.world > 1:
            torch_dist.barrier()

    def close(self) -> None:
        """Leave the process group if :func:`distributed` started it."""
        if self.owns_group and torch_dist.is_initialized():
            torch_dist.destroy_process_group()
            self.owns_group = False


def distributed(device) -> Distributed:
    """This process's :class:`Distributed` on ``device`` ("cpu", "cuda", "cuda:N"); under torchrun
    (``WORLD_SIZE`` > 1) it joins (or starts) the process group (NCCL on CUDA, gloo on CPU) and
    moves each process to its ``LOCAL_RANK``'s GPU."""
    device = as_device(device)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        if device.type == "cuda" and device.index is None:
            device = torch.device("cuda", 0)
        return Distributed(device=device)
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    owns = False
    if not torch_dist.is_initialized():
        torch_dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        owns = True
    return Distributed(world=world, rank=rank, local_rank=local, owns_group=owns, device=device)


# ------------------------------------------------------------------------------------------ state
def _load_state(path: Path) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same one-line message
        raise ValueError(f"training state {str(path)!r} cannot be read (corrupt or not a state file): {exc}") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise ValueError(f"training state {str(path)!r} is not a {STATE_FORMAT} file")
    return state


def check_state(settings: LoopSettings, main: bool = True) -> dict | None:
    """Check ``settings.state_path`` before any work: returns the state to resume, or None.

    ``resume``: the file must exist and have been made with the same ``settings.settings``
    (FileNotFoundError / ValueError). Otherwise an existing state is a ValueError naming its status
    and step, unless ``settings.overwrite`` replaces it. A folder, a special file, a missing folder or
    a place in the installed package is a ValueError either way.
    """
    if settings.state_path is None:
        return None
    path = Path(settings.state_path)
    if settings.resume and not path.exists():
        raise FileNotFoundError(f"resume: no training state at {str(path)!r}")
    check_output(path, suffixes=(".pt",), overwrite=True, what="training state")
    if settings.resume:
        state = _load_state(path)
        saved = state.get("settings") or {}
        for key in sorted(set(saved) | set(settings.settings)):
            if saved.get(key) != settings.settings.get(key):
                raise ValueError(
                    f"resume: {str(path)!r} was trained with {key}={saved.get(key)!r}, this run has "
                    f"{settings.settings.get(key)!r}; resume with the same settings or start afresh"
                )
        return state
    if path.exists() and main and not settings.overwrite:
        try:
            old = _load_state(path)
            what = f"{old.get('status')} run at step {old.get('step')}"
        except ValueError:
            what = "an unreadable file"
        raise ValueError(
            f"training state {str(path)!r} ({what}) already exists: pass resume=True (--resume) to continue "
            "it, or overwrite=True (--overwrite) to replace it"
        )
    return None


class _Interrupted(KeyboardInterrupt):
    """SIGTERM (torchrun stopping a job, a scheduler's time limit), raised as an interrupt."""


class TrainingLoop:
    """Checks the state file at construction (before any work); :meth:`run` trains a task."""

    def __init__(self, settings: LoopSettings, dist: Distributed | None = None) -> None:
        settings.check()
        self.settings = settings
        self.dist = dist or Distributed()
        self.resume_state = check_state(settings, self.dist.main)

    def run(self, task: TrainingTask, started: float | None = None) -> LoopResult:
        """Train ``task`` as the settings say and return the result with the best weights.

        ``started``: the ``time.perf_counter()`` reading the time budget counts from (default now).
        Raises RuntimeError when no step ran (a budget too small for one), FloatingPointError when the
        training loss is not finite.
        """
        s, dist = self.settings, self.dist
        started = time.perf_counter() if started is None else started
        model, optimizer = task.model, task.optimizer
        device = next(model.parameters()).device
        step, best_step, best_loss, best, history, seconds_before = 0, -1, math.inf, {}, [], 0.0
        best_state = None
        final_start, before_final = None, None
        if self.resume_state is not None:
            r = self.resume_state
            model.load_state_dict(r["model"])
            optimizer.load_state_dict(r["optimizer"])
            step, best_step, best = int(r["step"]), int(r["best_step"]), dict(r["best"])
            best_loss = float(best["loss"]) if best else math.inf
            best_state = {k: v.to(device) for k, v in r["best_state"].items()} if r["best_state"] else None
            history = [dict(h) for h in r["history"]]
            seconds_before = float(r["seconds"])
            final_start = None if r["final_start"] is None else int(r["final_start"])
            if r["before_final"] is not None:
                bf = r["before_final"]
                before_final = {"step": int(bf["step"]), "best": dict(bf["best"]),
                                "state": {k: v.to(device) for k, v in bf["state"].items()}}
            if hasattr(task, "load_extra_state"):
                task.load_extra_state(r.get("task") or {})
            if final_start is not None and hasattr(task, "begin_final_phase"):
                task.begin_final_phase()
        first_step = step
        status = {"value": "running"}

        def elapsed() -> float:
            return time.perf_counter() - started

        def save(state_status: str) -> None:
            if s.state_path is None or not dist.main:
                return
            payload = {
                "format": STATE_FORMAT, "status": state_status, "step": step, "settings": s.settings,
                "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "best_step": best_step, "best": best, "best_state": best_state, "history": history,
                "seconds": seconds_before + elapsed(), "final_start": final_start, "before_final": before_final,
                "task": task.extra_state() if hasattr(task, "extra_state") else {},
                "saved": datetime.datetime.now().isoformat(timespec="seconds"),
            }
            atomic_write(Path(s.state_path), lambda tmp: torch.save(payload, tmp), overwrite=True)

        train_sum, train_count = torch.zeros((), dtype=torch.float64, device=device), 0
        step_seconds, val_seconds = 0.0, 0.0

        def validate() -> None:
            nonlocal best_step, best_loss, best, best_state, train_sum, train_count, val_seconds
            t0 = time.perf_counter()
            train = None
            if train_count:
                train = float(train_sum) / train_count
                if not math.isfinite(train):
                    raise FloatingPointError(f"the training loss became {train} by step {step}: lower the learning rate")
            v = dict(task.validate())
            if "loss" not in v:
                raise ValueError("a task's validate() must return a dict with 'loss'")
            loss = float(v["loss"])
            history.append({"step": step, "train": train, **v})
            train_sum, train_count = torch.zeros_like(train_sum), 0
            if dist.agree(loss < best_loss):
                best_loss, best_step, best = loss, step, v
                weights = task.best_weights() if hasattr(task, "best_weights") else model.state_dict()
                best_state = {k: t.detach().clone() for k, t in weights.items()}
            val_seconds = time.perf_counter() - t0
            if bar is not None:
                bar.set_postfix_str(
                    f"train {'-' if train is None else f'{train:.4g}'} | val {v.get('summary', f'{loss:.4g}')}"
                    f" | best@{best_step}", refresh=False,
                )

        bar = tqdm(total=s.steps, initial=step, desc=s.desc, unit="step", mininterval=5.0, dynamic_ncols=True,
                   disable=not (s.progress and dist.main))
        previous_handler = None
        if threading.current_thread() is threading.main_thread():
            def on_sigterm(signum, frame):  # noqa: ARG001
                raise _Interrupted()

            previous_handler = signal.signal(signal.SIGTERM, on_sigterm)
        stopped_by_budget = False
        try:
            if s.validate_first and not history:
                validate()
            while step < s.steps:
                boundary = not s.whole_rounds or step % s.val_every == 0
                ahead = (s.val_every if s.whole_rounds else 1) * step_seconds + val_seconds
                if boundary and s.time_budget is not None and dist.agree(elapsed() + ahead > s.time_budget):
                    stopped_by_budget = True
                    break
                if boundary and s.final_fraction > 0 and final_start is None:
                    due = step >= int(s.steps * (1 - s.final_fraction)) or (
                        s.time_budget is not None and elapsed() >= (1 - s.final_fraction) * s.time_budget
                    )
                    if dist.agree(due):
                        if step > 0 and (not history or history[-1]["step"] != step):
                            validate()  # score the last weights of the first phase before leaving it
                        final_start = step
                        if best_state is not None:
                            before_final = {"step": best_step, "best": best, "state": best_state}
                        best_step, best_loss, best, best_state = -1, math.inf, {}, None
                        if hasattr(task, "begin_final_phase"):
                            task.begin_final_phase()
                t0 = time.perf_counter()
                loss = task.train_step(step)
                if loss is not None:
                    train_sum += loss.detach().to(train_sum) if isinstance(loss, torch.Tensor) else float(loss)
                    train_count += 1
                step += 1
                if step % s.val_every == 0 or step == s.steps:
                    validate()
                validated = bool(history) and history[-1]["step"] == step
                if (step % s.save_every == 0) if s.save_every else validated:
                    save("running")
                dt = time.perf_counter() - t0
                if validated:
                    dt -= val_seconds
                step_seconds = dt if step == first_step + 1 else 0.9 * step_seconds + 0.1 * dt
                bar.update(1)
            if step == 0:  # a validation of the untrained weights alone is no model to save
                raise RuntimeError("no training step ran (the time budget is too small for one step)")
            if not history or history[-1]["step"] != step:
                validate()  # stopped between validations: score the last weights too
            if best_state is None and before_final is not None:
                # The budget ran out as the final phase began: the best weights are those before it.
                best_step, best, best_state = before_final["step"], before_final["best"], before_final["state"]
                final_start, before_final = None, None
            status["value"] = "complete"
            save("complete")
        except BaseException as exc:
            if status["value"] == "running" and step > first_step:
                try:
                    save("interrupted")
                    if dist.main and s.state_path is not None:
                        print(f"training interrupted at step {step} ({type(exc).__name__}): state {s.state_path} "
                              "is marked incomplete; resume with --resume / resume=True", flush=True)
                except Exception:  # noqa: BLE001 - never hide the original error behind a failed save
                    pass
            raise
        finally:
            bar.close()
            if previous_handler is not None:
                signal.signal(signal.SIGTERM, previous_handler)
        return LoopResult(
            steps=step, best_step=best_step, best=best, best_state=best_state, history=history,
            stopped_by_time_budget=stopped_by_budget, seconds=seconds_before + elapsed(),
            final_start=final_start, before_final=before_final,
        )


# ---------------------------------------------------------------------------------------- outputs
def default_run_folder(name: str, root: str | Path = "runs") -> Path:
    """``<root>/<name>-<YYYYmmdd-HHMMSS>`` under the working directory (a new name; not created)."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    folder = Path(root) / f"{name}-{stamp}"
    k = 1
    while folder.exists():
        k += 1
        folder = Path(root) / f"{name}-{stamp}-{k}"
    return folder


def output_folder(out: str | Path | None, name: str, files: list[str], *, overwrite: bool = False,
                  what: str = "--out") -> Path:
    """Check an output folder and the ``files`` to be written into it, before any work; return it.

    ``out`` None: a new run folder ``runs/<name>-<time>`` under the working directory
    (:func:`default_run_folder`). The folder is created (with its parents) when missing. ValueError
    (one line naming ``what`` and the value) for a path that is a file, a place inside the installed
    package, a folder that cannot be made or written, or a file in ``files`` that exists already
    (unless ``overwrite``).
    """
    folder = default_run_folder(name) if out is None else Path(out)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{what} {str(folder)!r} is a file, not a folder")
    resolved = folder.resolve()
    for package in package_folders():
        if resolved == package or package in resolved.parents:
            raise ValueError(f"{what} {str(folder)!r} is inside the installed package ({package}); write it somewhere else")
    ancestor = folder
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ValueError(f"{what} {str(folder)!r}: {str(ancestor)!r} is a file, not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {str(folder)!r}: {str(ancestor)!r} is not writable")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{what} {str(folder)!r} cannot be made: {exc.strerror}") from None
    for file in files:
        try:
            check_output(folder / file, overwrite=overwrite, what="output")
        except ValueError as exc:
            hint = " (pass --overwrite / overwrite=True to replace it)" if "already exists" in str(exc) else ""
            raise ValueError(f"{what} {str(folder)!r}: {exc}{hint}") from None
    return folder


def write_outputs(path: str | Path, write: Callable[[Path], None], *, overwrite: bool = False) -> list[Path]:
    """Run ``write(staging_path)``, which writes ``path``'s file (and any files beside it, e.g. a
    ``.json``) under a private staging folder, then move each file into ``path``'s folder atomically
    with mode 0644 (:func:`warpdrr.outputs.atomic_write`); ``path`` itself last, so a reader that finds
    it finds the others complete. Returns the final paths. Nothing is left behind if ``write`` fails.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".staging", dir=folder))
    try:
        write(staging / path.name)
        made = sorted(staging.iterdir(), key=lambda p: p.name == path.name)
        if not any(p.name == path.name for p in made):
            raise RuntimeError(f"the writer did not write {path.name}")
        done = []
        for produced in made:
            target = folder / produced.name
            atomic_write(target, lambda tmp, src=produced: os.replace(src, tmp), overwrite=overwrite)
            done.append(target)
        return done
    finally:
        shutil.rmtree(staging, ignore_errors=True)
