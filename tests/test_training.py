"""warpdrr.training: the one training loop (budget, best weights, final phase, resumable state and
its protection) and the output folder checks, on a toy task that takes milliseconds a step."""

import os
import stat
import warnings

import pytest
import torch

import warpdrr
from warpdrr.training import (
    LoopSettings,
    TrainingLoop,
    default_run_folder,
    output_folder,
    seeded_generator,
    write_outputs,
)


class Toy:
    """Fit y = 3x with one weight; validation loss = (w - 3)^2. ``fail_at``: raise in that step."""

    def __init__(self, fail_at=None, final_log=None):
        torch.manual_seed(0)
        self.model = torch.nn.Linear(1, 1, bias=False)
        with torch.no_grad():
            self.model.weight.fill_(0.0)
        self.optimizer = torch.optim.SGD(self.model.parameters(), lr=0.1)
        self.fail_at, self.final_log, self.seen = fail_at, final_log, []

    def train_step(self, step):
        if step == self.fail_at:
            raise KeyboardInterrupt
        self.seen.append(step)
        x = torch.randn(8, 1, generator=seeded_generator(0, step))
        loss = ((self.model(x) - 3 * x) ** 2).mean()
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        return loss.detach()

    def validate(self):
        w = float(self.model.weight.detach())
        return {"loss": (w - 3) ** 2, "summary": f"w={w:.3f}"}

    def begin_final_phase(self):
        if self.final_log is not None:
            self.final_log.append(len(self.seen))


def test_loop_validates_keeps_the_best_and_counts_steps():
    loop = TrainingLoop(LoopSettings(steps=7, val_every=3, validate_first=True, progress=False))
    result = loop.run(Toy())
    assert [h["step"] for h in result.history] == [0, 3, 6, 7]  # and after the last step
    assert result.history[0]["train"] is None and result.history[1]["train"] > 0
    losses = [h["loss"] for h in result.history]
    assert result.best["loss"] == min(losses) and result.best_step == result.history[losses.index(min(losses))]["step"]
    assert float(result.best_state["weight"]) == pytest.approx(3 - result.best["loss"] ** 0.5, abs=1e-6)
    assert result.steps == 7 and not result.stopped_by_time_budget and result.final_start is None


def test_time_budget_and_final_phase(monkeypatch, tmp_path):
    import warpdrr.training as training

    ticks = iter(range(10**6))  # a clock one second further on at every reading
    monkeypatch.setattr(training.time, "perf_counter", lambda: float(next(ticks)))
    log = []
    result = TrainingLoop(LoopSettings(steps=10**6, val_every=5, time_budget=200.0, final_fraction=0.25,
                                       progress=False)).run(Toy(final_log=log), started=0.0)
    assert result.stopped_by_time_budget and 5 < result.steps < 10**6
    assert log == [result.final_start] and result.final_start < result.steps
    assert result.before_final is not None and result.before_final["step"] <= result.final_start
    assert result.best_step > result.final_start  # the result is the final phase's best
    with pytest.raises(RuntimeError, match="no training step ran"):
        TrainingLoop(LoopSettings(steps=5, val_every=1, time_budget=1.0, progress=False)).run(Toy(), started=0.0)
    # A validation of the untrained weights is no training: still an error, and no state is saved.
    state = tmp_path / "run.state.pt"
    with pytest.raises(RuntimeError, match="no training step ran"):
        TrainingLoop(LoopSettings(steps=5, val_every=1, time_budget=3.0, validate_first=True, state_path=state,
                                  progress=False)).run(Toy(), started=0.0)
    assert not state.exists()


def test_state_is_checked_first_resumes_and_warns_before_replacing(tmp_path):
    state = tmp_path / "run.state.pt"
    with pytest.raises(FileNotFoundError, match="resume: no training state"):
        TrainingLoop(LoopSettings(steps=4, val_every=2, state_path=state, resume=True, progress=False))
    with pytest.raises(ValueError, match="must end in .pt"):
        TrainingLoop(LoopSettings(steps=4, val_every=2, state_path=tmp_path / "state.txt", progress=False))
    with pytest.raises(ValueError, match="inside the installed package"):
        TrainingLoop(LoopSettings(steps=4, val_every=2, state_path=os.path.join(os.path.dirname(warpdrr.__file__), "s.pt"),
                                  progress=False))

    settings = dict(steps=4, val_every=2, state_path=state, settings={"lr": 0.1}, progress=False)
    first = TrainingLoop(LoopSettings(**settings)).run(Toy())
    saved = torch.load(state, weights_only=True)
    assert saved["status"] == "complete" and saved["step"] == 4
    assert stat.S_IMODE(state.stat().st_mode) == 0o644

    # Resuming continues where it stopped, with the same history and data stream.
    toy = Toy()
    more = TrainingLoop(LoopSettings(**{**settings, "steps": 6, "resume": True})).run(toy)
    assert toy.seen == [4, 5] and more.history[: len(first.history)] == first.history
    uninterrupted = TrainingLoop(LoopSettings(steps=6, val_every=2, progress=False)).run(Toy())
    assert torch.equal(more.best_state["weight"], uninterrupted.best_state["weight"])
    with pytest.raises(ValueError, match=r"resume: .* lr=0.1, this run has 0.2"):
        TrainingLoop(LoopSettings(**{**settings, "resume": True, "settings": {"lr": 0.2}}))

    # A new run over an earlier state is refused before any work, naming what it would replace,
    # unless it is asked to replace it.
    with pytest.raises(ValueError, match=r"complete run at step 6\) already exists: pass resume=True"):
        TrainingLoop(LoopSettings(**settings))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        TrainingLoop(LoopSettings(**settings, overwrite=True)).run(Toy())
    assert torch.load(state, weights_only=True)["step"] == 4


def test_an_interrupted_run_marks_its_state_incomplete(tmp_path):
    state = tmp_path / "run.state.pt"
    with pytest.raises(KeyboardInterrupt):
        TrainingLoop(LoopSettings(steps=10, val_every=2, state_path=state, progress=False)).run(Toy(fail_at=5))
    saved = torch.load(state, weights_only=True)
    assert saved["status"] == "interrupted" and saved["step"] == 5
    toy = Toy()
    resumed = TrainingLoop(LoopSettings(steps=10, val_every=2, state_path=state, resume=True, progress=False)).run(toy)
    assert toy.seen == [5, 6, 7, 8, 9] and resumed.steps == 10
    assert torch.load(state, weights_only=True)["status"] == "complete"


def test_output_folder_checks_before_work(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    made = output_folder(None, "demo", ["a.safetensors"])
    assert made.parent == tmp_path / "runs" or made.parent.resolve() == (tmp_path / "runs").resolve()
    assert made.is_dir() and made.name.startswith("demo-")
    assert default_run_folder("demo") != made
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="--out 'file' is a file, not a folder"):
        output_folder("file", "x", ["a"])
    with pytest.raises(ValueError, match="inside the installed package"):
        output_folder(os.path.join(os.path.dirname(warpdrr.__file__), "learned", "checkpoints"), "x", ["a"])
    (made / "a.safetensors").write_text("old")
    with pytest.raises(ValueError, match="already exists .*--overwrite"):
        output_folder(made, "x", ["a.safetensors"])
    assert output_folder(made, "x", ["a.safetensors"], overwrite=True) == made
    nested = output_folder(tmp_path / "new" / "deeper", "x", ["a"])
    assert nested.is_dir()


def test_write_outputs_moves_every_file_atomically(tmp_path):
    target = tmp_path / "m.safetensors"

    def write(staged):
        staged.write_text("weights")
        staged.with_suffix(".json").write_text("{}")

    old = os.umask(0o077)
    try:
        done = write_outputs(target, write)
    finally:
        os.umask(old)
    assert [p.name for p in done] == ["m.json", "m.safetensors"]
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o644 for p in done)
    with pytest.raises(ValueError, match="already exists"):
        write_outputs(target, write)

    def broken(staged):
        staged.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        write_outputs(target, broken, overwrite=True)
    assert target.read_text() == "weights"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.safetensors"]  # no staging left behind
