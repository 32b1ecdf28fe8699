"""Never overwrite what a user or the package owns, and never load a checkpoint that is corrupt or
for something else: one test per fault.

Training runs are tiny (one 32^3 phantom, 16 x 16 projections, two steps); faults that must be
caught before any work run with the phantom cohort replaced by a function that fails, so "before
any work" is checked, not timed.
"""

import hashlib
import json
import os
import shutil
import stat
import warnings
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import importlib

import init_net
import warpdrr
import warpdrr.checkpoint as ckpt
from init_net.cli import main as init_net_main
from warpdrr.cli import main as warpdrr_main
from warpdrr.learned import CHECKPOINT_DIR as LEARNED_DIR
from warpdrr.learned.cli import main as learn_main
from warpdrr.trace import RegistrationTracer, TraceOptions, incomplete_path, read_tab_names

LEARN = ["train", "--method", "miccai", "--range", "gao", "--subjects", "0", "--val-subjects", "18",
         "--phantom-shape", "32", "--target-detector", "32", "--step", "8", "--detector", "16",
         "--projection-step", "16", "--feature-spacing", "16",
         "--model", '{"width2d": 8, "embed_channels": 16, "width3d": 4}', "--batch-size", "2",
         "--subjects-per-step", "1", "--steps", "2", "--val-samples", "2", "--val-every", "1",
         "--storage", "fp32", "--device", "cpu", "--no-progress"]
INIT = ["train", "--variant", "1", "--subjects", "0", "--val-subjects", "18", "--phantom-shape", "32",
        "--detector", "16", "--step", "8", "--samples", "4", "--val-samples", "2", "--epochs", "1",
        "--batch-size", "4", "--storage", "fp32", "--device", "cpu", "--no-progress"]
SMALL = ["--phantom", "21", "--shape", "32", "--step", "4"]
INITIALIZER = init_net.CHECKPOINT_DIR / "initializer-1-gao.safetensors"
MICCAI = LEARNED_DIR / "miccai.safetensors"
# The modules (their packages export functions of the same name).
LEARN_TRAIN = importlib.import_module("warpdrr.learned.train")
INIT_TRAIN = importlib.import_module("init_net.train")
SHIPPED = [p for folder in (init_net.CHECKPOINT_DIR, LEARNED_DIR) for p in sorted(folder.glob("*")) if p.is_file()]


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def private_umask():
    """A umask that would leave new files private (0600): outputs must still be 0644."""
    old = os.umask(0o077)
    yield
    os.umask(old)


def _fingerprint(paths):
    return {p: (hashlib.sha256(p.read_bytes()).hexdigest(), stat.S_IMODE(p.stat().st_mode)) for p in paths}


def _mode(path) -> int:
    return stat.S_IMODE(Path(path).stat().st_mode)


def _files(folder) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in Path(folder).rglob("*") if p.is_file())


def _one_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


# ------------------------------------------------------------------------------ training outputs
@pytest.mark.parametrize("cli", ["warpdrr-learn", "init-net"])
def test_training_without_out_writes_a_run_folder_under_the_working_directory(cli, tmp_path, monkeypatch,
                                                                              private_umask, capsys):
    """Issue: `warpdrr-learn train` with no --out overwrote the shipped miccai.safetensors with mode
    0600. Now: a new run folder under the working directory, every file 0644, the package untouched."""
    before = _fingerprint(SHIPPED)
    monkeypatch.chdir(tmp_path)
    main, argv, name = (learn_main, LEARN, "miccai") if cli == "warpdrr-learn" else (init_net_main, INIT, "initializer-1-gao")
    assert main(argv) == 0
    files = _files(tmp_path)
    assert len(files) == 3 and all(f.startswith("runs/") for f in files), files
    assert sorted(Path(f).name for f in files) == [f"{name}.json", f"{name}.safetensors", f"{name}.state.pt"]
    assert all(_mode(tmp_path / f) == 0o644 for f in files)
    assert _fingerprint(SHIPPED) == before
    state = torch.load(next(tmp_path.rglob("*.state.pt")), weights_only=True)
    assert state["status"] == "complete"


def _interrupt_at(monkeypatch, task_class, at_step: int):
    original = task_class.train_step

    def train_step(self, step):
        if step == at_step:
            raise KeyboardInterrupt
        return original(self, step)

    monkeypatch.setattr(task_class, "train_step", train_step)


def test_an_interrupted_run_marks_its_state_and_a_rerun_does_not_replace_it_unasked(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    argv = LEARN + ["--out", str(out), "--save-every", "1", "--steps", "4"]
    _interrupt_at(monkeypatch, LEARN_TRAIN.LearnTask, 2)
    assert learn_main(argv) == 130
    state = torch.load(out / "miccai.state.pt", weights_only=True)
    assert state["status"] == "interrupted" and state["step"] == 2
    assert not (out / "miccai.safetensors").exists()  # no checkpoint from an unfinished run
    assert "marked incomplete" in capsys.readouterr().out
    monkeypatch.undo()
    # Starting afresh (no --resume) is refused, naming the state, before any work; --overwrite allows it.
    monkeypatch.setattr(LEARN_TRAIN, "cohort", _no_work)
    assert learn_main(argv) == 2
    assert "miccai.state.pt' (interrupted run at step 2) already exists" in _one_line(capsys.readouterr().err)
    assert torch.load(out / "miccai.state.pt", weights_only=True)["status"] == "interrupted"
    assert learn_main(argv + ["--overwrite"]) == 1  # _no_work: the checks passed and work began


def _no_work(*args, **kwargs):
    raise RuntimeError("work started before the outputs were checked")


@pytest.mark.parametrize("cli", ["warpdrr-learn", "init-net"])
@pytest.mark.parametrize(
    "fault, extra, message",
    [
        ("out is a file", lambda t: ["--out", str(t / "a-file")], "is a file, not a folder"),
        ("out in the package", lambda t: ["--out", str(LEARNED_DIR)], "inside the installed package"),
        ("checkpoint exists", lambda t: ["--out", str(t / "old")], "already exists"),
        ("state folder missing", lambda t: ["--out", str(t / "o"), "--state", str(t / "nope" / "s.pt")], "does not exist"),
        ("state is a folder", lambda t: ["--out", str(t / "o"), "--state", str(t / "old")], "must end in .pt"),
        ("state in the package", lambda t: ["--out", str(t / "o"), "--state", str(LEARNED_DIR / "s.pt")],
         "inside the installed package"),
        ("resume without state", lambda t: ["--out", str(t / "o"), "--resume"], "no training state"),
        ("resume a foreign file", lambda t: ["--out", str(t / "o"), "--resume", "--state", str(t / "bad.pt")],
         "cannot be read"),
    ],
)
def test_outputs_and_states_are_checked_before_any_work(cli, fault, extra, message, tmp_path, monkeypatch, capsys):
    """Issue: `init-net train` found out only after training that --out was a file or unwritable."""
    (tmp_path / "a-file").write_text("mine")
    (tmp_path / "old").mkdir()
    (tmp_path / "bad.pt").write_bytes(b"not a state")
    main, argv, name = (learn_main, LEARN, "miccai") if cli == "warpdrr-learn" else (init_net_main, INIT, "initializer-1-gao")
    (tmp_path / "old" / f"{name}.safetensors").write_text("an earlier run")
    monkeypatch.setattr(LEARN_TRAIN, "cohort", _no_work)
    monkeypatch.setattr(INIT_TRAIN, "cohort", _no_work)
    before = _files(tmp_path)
    assert main(argv + extra(tmp_path)) == 2
    line = _one_line(capsys.readouterr().err)
    assert message in line and line.startswith(f"{cli} train: error:")
    assert _files(tmp_path) == before and (tmp_path / "old" / f"{name}.safetensors").read_text() == "an earlier run"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_an_unwritable_out_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    monkeypatch.setattr(LEARN_TRAIN, "cohort", _no_work)
    assert learn_main(LEARN + ["--out", str(locked / "run")]) == 2
    assert "not writable" in _one_line(capsys.readouterr().err)


# ------------------------------------------------------------------------------------- traces
def test_a_trace_being_written_is_refused_when_the_options_are_made(tmp_path):
    """Issue: two registrations tracing to one .rrd both exited 0 and the file was unreadable. The
    second is refused already when its options are made (a command line checks them first)."""
    volume = warpdrr.pelvis_phantom(21, shape=32)
    geometry = warpdrr.Geometry.paper(step=4.0).with_detector(16)
    target = warpdrr.render(volume, torch.zeros(1, 6), geometry)
    path = tmp_path / "run.rrd"
    first = RegistrationTracer.open(path, volume=volume, geometry=geometry, target=target)
    try:
        with pytest.raises(ValueError, match="being written by another registration"):
            TraceOptions(path)
        with pytest.raises(ValueError, match="being written by another registration"):
            TraceOptions.of(str(path), names=["zero"])
    finally:
        assert first.close() == str(path)
    assert _mode(path) == 0o644


def test_trace_options_of_names_the_tabs_and_honours_overwrite(tmp_path):
    """The one call a command line needs: the tab names of its starts and its --overwrite."""
    (tmp_path / "old.rrd").write_bytes(b"an earlier trace")
    with pytest.raises(ValueError, match="already exists"):
        TraceOptions.of(str(tmp_path / "old.rrd"), names=["init"])
    options = TraceOptions.of(str(tmp_path / "old.rrd"), names=["zero", "Proposed,1"], overwrite=True)
    assert options.overwrite and options.names == ("zero", "Proposed,1") and options.traced_cases(2) == [0, 1]
    mine = TraceOptions(tmp_path / "a.rrd", names=["mine"])
    assert TraceOptions.of(mine, names=["other"]) is mine  # the caller's names win
    picked = TraceOptions.of(TraceOptions(tmp_path / "b.rrd", cases=[1]), names=["zero", "Proposed,1"])
    assert picked.names == ("Proposed,1",) and picked.cases == (1,)
    assert TraceOptions.of(None, names=["zero"]) is None


def _render_target(tmp_path) -> Path:
    npy = tmp_path / "t.npy"
    assert warpdrr_main(["render", *SMALL, "--detector", "16", "--pose", "3", "0", "0", "4", "0", "0", "--out", str(npy)]) == 0
    return npy


def test_cli_trace_and_json_are_0644_and_never_overwritten(tmp_path, private_umask, capsys):
    npy = _render_target(tmp_path)
    rrd, out = tmp_path / "r.rrd", tmp_path / "r.json"
    argv = ["register", *SMALL, "--xray", str(npy), "--max-iters", "4", "--trace", str(rrd), "--json", str(out)]
    assert warpdrr_main(argv) == 0
    assert _mode(rrd) == _mode(out) == _mode(npy) == 0o644
    before = rrd.read_bytes(), out.read_bytes()
    capsys.readouterr()
    assert warpdrr_main(argv) == 2
    assert "already exists" in _one_line(capsys.readouterr().err)
    assert (rrd.read_bytes(), out.read_bytes()) == before


def test_cli_trace_overwrite_replaces_an_existing_trace(tmp_path, capsys):
    npy = _render_target(tmp_path)
    rrd = tmp_path / "r.rrd"
    rrd.write_bytes(b"an earlier trace")
    assert warpdrr_main(["register", *SMALL, "--xray", str(npy), "--max-iters", "4", "--trace", str(rrd), "--overwrite"]) == 0
    assert rrd.read_bytes() != b"an earlier trace"


def test_cli_trace_tabs_are_named_by_the_start(tmp_path, capsys):
    npy = _render_target(tmp_path)
    rrd = tmp_path / "r.rrd"
    assert warpdrr_main(["register", *SMALL, "--xray", str(npy), "--max-iters", "4", "--trace", str(rrd)]) == 0
    assert read_tab_names(rrd) == ["init"]


def test_cli_second_writer_to_a_trace_exits_2_before_any_work(tmp_path, capsys):
    npy = _render_target(tmp_path)
    volume = warpdrr.pelvis_phantom(21, shape=32)
    geometry = warpdrr.Geometry.paper(step=4.0).with_detector(16)
    path = tmp_path / "run.rrd"
    first = RegistrationTracer.open(path, volume=volume, geometry=geometry,
                                    target=warpdrr.render(volume, torch.zeros(1, 6), geometry))
    try:
        capsys.readouterr()
        code = warpdrr_main(["register", *SMALL, "--xray", str(npy), "--max-iters", "4", "--trace", str(path)])
        line = _one_line(capsys.readouterr().err)
        assert "being written by another registration" in line
        assert code == 2
    finally:
        first.close()


def test_an_interrupted_registration_releases_its_trace_and_notes_the_stop(tmp_path):
    from test_trace import recorded_columns

    volume = warpdrr.pelvis_phantom(21, shape=32)
    geometry = warpdrr.Geometry.paper(step=4.0).with_detector(16)
    target = warpdrr.render(volume, torch.zeros(1, 6), geometry)
    calls = []

    def interrupting(moving, fixed):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return warpdrr.similarity.ncc(moving, fixed)

    path = tmp_path / "run.rrd"
    with pytest.raises(KeyboardInterrupt) as kept:  # the traceback stays alive, as in a notebook
        warpdrr.register(volume, target, geometry, torch.ones(1, 6), method="intensity", similarity=interrupting, trace=path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        texts = recorded_columns(incomplete_path(path), "/case/0/stage").get("TextLog:text", [])
    assert any("registration stopped" in str(t) for t in texts)
    TraceOptions(path)  # not locked any more
    del kept


# --------------------------------------------------------------------------------- checkpoints
def _edited(src: Path, dst: Path, edit=None, edit_tensors=None) -> Path:
    with safe_open(str(src), framework="pt") as f:
        meta = json.loads(f.metadata()[ckpt.METADATA_KEY])
    tensors = load_file(str(src))
    if edit is not None:
        edit(meta)
    if edit_tensors is not None:
        edit_tensors(tensors)
    save_file(tensors, str(dst), metadata={ckpt.METADATA_KEY: json.dumps(meta)})
    return dst


def _nan(tensors):
    name = next(k for k, v in tensors.items() if v.is_floating_point() and not k.endswith(":scale"))
    tensors[name].view(-1)[0] = float("nan")


def _nan_scale(tensors):
    tensors[next(k for k in tensors if k.endswith(":scale"))][0] = float("nan")


@pytest.mark.parametrize(
    "src, edit, edit_tensors, message",
    [
        (INITIALIZER, lambda m: m["normalization"].update(eight_bit="false"), None, "'normalization.eight_bit' must be true or false"),
        (INITIALIZER, lambda m: m["geometry"].update(height=0), None, "'geometry' is not a valid C-arm geometry"),
        (INITIALIZER, lambda m: m.update(pose_range="extended"), None, "pose_range_half_widths"),
        (INITIALIZER, lambda m: m.update(variant="9"), None, "'variant' must be one of"),
        (INITIALIZER, None, _nan, "NaN or infinite"),
        (INITIALIZER, None, _nan_scale, ":scale' holds 1 NaN"),
        (MICCAI, lambda m: m["gradient_scale"].update(rot_per_rad=-1.0), None, "must be positive"),
        (MICCAI, lambda m: m["projection_geometry"].update(pixel_size=-1.0), None, "not a valid C-arm geometry"),
        (MICCAI, None, _nan, "NaN or infinite"),
    ],
)
def test_info_refuses_an_edited_or_non_finite_checkpoint(src, edit, edit_tensors, message, tmp_path, capsys):
    """Issue: edited metadata loaded silently (geometry 128 -> 64, gao -> extended, eight_bit
    "false" read as True) and NaN weights loaded. `info` now refuses what loading refuses, one line."""
    path = _edited(src, tmp_path / "edited.safetensors", edit, edit_tensors)
    for main, prog in ((init_net_main, "init-net info"), (learn_main, "warpdrr-learn info")):
        assert main(["info", str(path)]) == 2
        line = _one_line(capsys.readouterr().err)
        assert line.startswith(f"{prog}: error:") and message in line


def test_register_refuses_an_edited_initializer(tmp_path, capsys):
    npy = _render_target(tmp_path)
    path = _edited(INITIALIZER, tmp_path / "edited.safetensors", lambda m: m["normalization"].update(eight_bit="false"))
    capsys.readouterr()
    assert warpdrr_main(["register", *SMALL, "--xray", str(npy), "--initializer", str(path)]) == 2
    assert "eight_bit" in _one_line(capsys.readouterr().err)


def test_a_sha256_mismatch_is_an_error_for_shipped_and_user_files(tmp_path, monkeypatch, capsys):
    for path in SHIPPED:
        if path.suffix == ".safetensors":
            assert json.loads(ckpt.sidecar_path(path).read_text())["sha256"] == ckpt.sha256_file(path)
    user = _edited(INITIALIZER, tmp_path / "mine.safetensors", lambda m: m.update(note="edited"))
    shutil.copy(ckpt.sidecar_path(INITIALIZER), ckpt.sidecar_path(user))
    capsys.readouterr()
    assert init_net_main(["info", str(user)]) == 2
    assert "corrupt or was edited" in _one_line(capsys.readouterr().err)
    # The same file where shipped files live is refused as a shipped one.
    monkeypatch.setattr(ckpt, "package_folders", lambda: [tmp_path])
    assert init_net_main(["info", str(user)]) == 2
    assert "shipped checkpoint" in _one_line(capsys.readouterr().err)
    with pytest.raises(ValueError, match="shipped checkpoint .* differs"):
        init_net.Initializer.load(user)
