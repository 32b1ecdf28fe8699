"""Registration traces: the .rrd is read back (entities, mesh, tab names, image scale); the target is
checked before any work; a file being written is locked; an interrupted trace is marked incomplete."""

import gc
import warnings

import numpy as np
import pytest
import rerun as rr
import torch
from rerun.chunk import RrdReader

from warpdrr import Geometry, render
from warpdrr.register import Schedule, register
from warpdrr.trace import RegistrationTracer, TraceOptions, incomplete_path, read_entities, read_tab_names

from test_register import phantom_like

GEOMETRY = Geometry.paper(step=2.0).with_detector(32)


@pytest.fixture(scope="module")
def volume():
    return phantom_like(32, 7.5)


def recorded_columns(path, entity: str) -> dict[str, list]:
    """Every logged value of ``entity``'s columns, static rows first, then in iteration order."""
    rows: list[tuple] = []
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if ":" in n]  # archetype fields, not row ids or times
        iters = batch.column("iteration").to_pylist() if "iteration" in batch.schema.names else [-1] * batch.num_rows
        for i in range(batch.num_rows):
            rows.append((iters[i], {n: batch.column(n)[i].as_py() for n in names}))
    rows.sort(key=lambda r: -1 if r[0] is None else r[0])
    out: dict[str, list] = {}
    for _, row in rows:
        for name, value in row.items():
            if value is not None:
                out.setdefault(name, []).append(value)
    return out


def _images(path, entity: str) -> list[np.ndarray]:
    cols = recorded_columns(path, entity)
    images = []
    for buffer, fmt in zip(cols["Image:buffer"], cols["Image:format"]):
        fmt = fmt[0] if isinstance(fmt, list) else fmt
        data = np.asarray(buffer[0] if isinstance(buffer[0], list) else buffer, dtype=np.uint8)
        images.append(data.reshape(fmt["height"], fmt["width"], -1).squeeze(-1))
    return images


def test_trace_file_content(volume, tmp_path):
    truth = torch.tensor([[3.0, -2.0, 4.0, 5.0, -4.0, 6.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]])
    target = render(volume, truth, GEOMETRY)
    path = tmp_path / "run.rrd"
    global_before = rr.get_global_data_recording()
    result = register(
        volume, target, GEOMETRY, torch.zeros(3, 6), method="intensity", truth=truth, trace=TraceOptions(path, every=3, cases=[0, 1]), schedule=Schedule(max_iters=25)
    )
    assert rr.get_global_data_recording() is global_before  # the user's global recording is untouched
    assert result.trace_path == str(path) and path.exists()
    assert not incomplete_path(path).exists()  # renamed into place
    counts = read_entities(path)
    for c in (0, 1):
        n = int(result.iterations[c])
        assert counts[f"/case/{c}/loss"] == n
        assert counts[f"/case/{c}/pose/tz"] == n + 1  # + the static series style
        assert counts[f"/case/{c}/error/mtre_mm"] == n
        assert counts[f"/case/{c}/target"] == 1
        assert counts[f"/world/case_{c}/carm/moving"] == len(range(0, n, 3))
        assert counts[f"/case/{c}/difference"] == len(range(0, n, 3))
        assert f"/world/case_{c}/carm" in counts and f"/world/case_{c}/truth" in counts
    assert not any(k.startswith("/case/2/") for k in counts)  # case 2 was not traced
    assert counts["/world/volume"] == 1 and counts["/world/bone"] == 1
    assert read_tab_names(path) == ["case 0", "case 1"]
    reader = RrdReader(path)
    assert len(reader.blueprints()) == 1
    carm = recorded_columns(path, "/world/case_0/carm")
    assert any(c.startswith("Transform3D:") for c in carm)
    pinhole = [c for c in carm if c.startswith("Pinhole:")]
    assert pinhole and len(carm[pinhole[0]]) == 1  # the intrinsics are static, logged once
    assert "Image:buffer" in recorded_columns(path, "/case/0/difference")


def test_moving_image_lies_on_the_detector_plane_of_the_carm(volume, tmp_path):
    """The moving DRR is logged under the pinhole whose image plane is the detector (sdd from the
    source), with the detector's intrinsics, so the 3-D view shows it where the X-ray is formed."""
    path = tmp_path / "run.rrd"
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    register(volume, target, GEOMETRY, torch.zeros(1, 6) + 1.0, method="intensity", trace=path, schedule=Schedule(max_iters=12))
    carm = recorded_columns(path, "/world/case_0/carm")
    (plane,) = carm["Pinhole:image_plane_distance"]
    assert np.asarray(plane).item() == pytest.approx(GEOMETRY.sdd)
    (matrix,) = carm["Pinhole:image_from_camera"]
    K = np.asarray(matrix, dtype=np.float64).reshape(3, 3).T  # stored column-major
    f = GEOMETRY.sdd / GEOMETRY.pixel_size
    np.testing.assert_allclose(K, [[f, 0, GEOMETRY.width / 2], [0, f, GEOMETRY.height / 2], [0, 0, 1]], rtol=1e-6)
    (resolution,) = carm["Pinhole:resolution"]
    assert np.asarray(resolution).ravel().tolist() == [GEOMETRY.width, GEOMETRY.height]
    moving = _images(path, "/world/case_0/carm/moving")
    assert len(moving) >= 12 and moving[0].shape == (GEOMETRY.height, GEOMETRY.width)
    # Each moving image has a C-arm pose at the same iteration (the camera carries its image).
    assert len(carm["Transform3D:translation"]) >= len(moving)


def test_bone_is_a_mesh(volume, tmp_path):
    path = tmp_path / "run.rrd"
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    register(volume, target, GEOMETRY, torch.zeros(1, 6), method="intensity", trace=path, schedule=Schedule(max_iters=11))
    bone = recorded_columns(path, "/world/bone")
    assert not any(c.startswith("Points3D:") for c in bone)
    (vertices,) = bone["Mesh3D:vertex_positions"]
    (triangles,) = bone["Mesh3D:triangle_indices"]
    vertices, triangles = np.asarray(vertices), np.asarray(triangles)
    assert len(triangles) > 500 and triangles.max() < len(vertices)
    half = np.array(volume.extent[::-1]) / 2
    assert np.all(np.abs(vertices) <= half + 1e-3)  # in the volume frame, inside the grid's box
    assert len(bone["Mesh3D:vertex_normals"][0]) == len(vertices)


def test_the_recording_a_user_opens(volume, tmp_path):
    """The recording as the viewer sees it: every image of the moving DRR sits under the C-arm's
    pinhole (so the 3-D view draws it on the detector plane), the bone is a Mesh3D, and nothing in
    the recording is a point cloud."""
    path = tmp_path / "run.rrd"
    target = render(volume, torch.zeros(2, 6), GEOMETRY)
    register(volume, target, GEOMETRY, torch.zeros(2, 6) + 1.0, trace=TraceOptions(path, names=["zero", "Proposed,1"]),
             schedule=Schedule(max_iters=11))
    archetypes: dict[str, set[str]] = {}
    for chunk in RrdReader(str(path)).stream():
        names = chunk.to_record_batch().schema.names
        archetypes.setdefault(chunk.entity_path, set()).update(n.split(":", 1)[0] for n in names if ":" in n)
    assert not any("Points3D" in a or "Points2D" in a for a in archetypes.values())
    assert "Mesh3D" in archetypes["/world/bone"]
    images = [e for e, a in archetypes.items() if "Image" in a]
    pinholes = {e for e, a in archetypes.items() if "Pinhole" in a}
    assert pinholes == {"/world/case_0/carm", "/world/case_1/carm"}
    moving = [e for e in images if e.startswith("/world/")]
    assert sorted(moving) == ["/world/case_0/carm/moving", "/world/case_1/carm/moving"]
    for entity in moving:  # the pinhole is the image's parent: the image lies on its image plane
        assert entity.rsplit("/", 1)[0] in pinholes and "Transform3D" in archetypes[entity.rsplit("/", 1)[0]]
    assert read_tab_names(path) == ["zero", "Proposed,1"]


def test_a_coarse_to_fine_registration_is_traced_at_each_stage_detector(volume, tmp_path):
    """The default method ("xray") on a 32 x 32 detector runs a 16 x 16 stage, then the 32 x 32 one:
    each stage's moving image, target and difference are logged at its own detector size, the C-arm's
    pinhole is resized with them, and target and moving share one intensity window within a stage."""
    from warpdrr.register import DEFAULT_METHOD
    from warpdrr.register.xray_method import downsample

    assert DEFAULT_METHOD == "xray"
    init = torch.tensor([[2.0, -1.0, 1.0, 3.0, -2.0, 4.0]])
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    path = tmp_path / "run.rrd"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = register(volume, target, GEOMETRY, init, trace=path, schedule=Schedule(max_iters=4))
    assert not [str(w.message) for w in caught if "trace" in str(w.message)]
    assert result.trace_path == str(path) and not incomplete_path(path).exists()
    assert len(result.stage_names) == 2
    n0, n1 = result.stage_iterations[0].tolist()
    coarse = GEOMETRY.with_detector(16)
    sizes = [(16, 16)] * n0 + [(32, 32)] * n1  # per iteration, every one logged (every=1)
    counts = read_entities(path)
    assert counts["/case/0/loss"] == n0 + n1
    moving = _images(path, "/world/case_0/carm/moving")
    difference = recorded_columns(path, "/case/0/difference")["Image:format"]
    assert [m.shape for m in moving] == sizes
    assert [(f["height"], f["width"]) for f in (d[0] if isinstance(d, list) else d for d in difference)] == sizes
    targets = _images(path, "/case/0/target")
    assert [t.shape for t in targets] == [(16, 16), (32, 32)]  # one per stage, with its first moving image
    carm = recorded_columns(path, "/world/case_0/carm")
    resolutions = [np.asarray(r).ravel().tolist() for r in carm["Pinhole:resolution"]]
    assert resolutions == [[16, 16], [32, 32]]
    K = np.asarray(carm["Pinhole:image_from_camera"][0], dtype=np.float64).reshape(3, 3).T
    assert K[0, 0] == pytest.approx(coarse.sdd / coarse.pixel_size) and K[0, 2] == pytest.approx(8.0)
    # Stage 0: the target's block means and the first coarse moving image on their joint range.
    t0 = downsample(target, 2)[0].double().numpy()
    m0 = render(volume, init, coarse)[0].double().numpy()
    lo, hi = min(t0.min(), m0.min()), max(t0.max(), m0.max())
    expect = lambda x: np.clip(np.rint((x - lo) * 255 / (hi - lo)), 0, 255)  # noqa: E731
    assert np.abs(targets[0].astype(int) - expect(t0)).max() <= 1
    assert np.abs(moving[0].astype(int) - expect(m0)).max() <= 1
    # Stage 1 has its own window: its target and first moving image together span 0..255.
    first = moving[n0]
    assert min(targets[1].min(), first.min()) == 0 and max(targets[1].max(), first.max()) == 255
    texts = [str(t) for t in recorded_columns(path, "/case/0/stage")["TextLog:text"]]
    for s, name in enumerate(result.stage_names):
        assert any(f"stage {s}: {name}" in t for t in texts)


def test_tabs_are_named_by_the_start_and_images_share_one_scale(volume, tmp_path):
    """Case 0 starts at the truth but its target is half as bright: on a shared window the target is
    shown at half the moving's grey levels (per-image scaling would show them equal)."""
    truth = torch.tensor([[2.0, 0.0, -3.0, 4.0, 0.0, 5.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    target = render(volume, truth, GEOMETRY) * torch.tensor([0.5, 1.0])[:, None, None]
    path = tmp_path / "run.rrd"
    options = TraceOptions(path, names=["zero", "Proposed,1"])
    result = register(volume, target, GEOMETRY, truth, method="intensity", similarity="ncc", trace=options, schedule=Schedule(max_iters=11))
    assert result.trace_path == str(path)
    assert read_tab_names(path) == ["zero", "Proposed,1"]
    moving0 = render(volume, truth, GEOMETRY)  # the first moving image of each case
    for c in (0, 1):
        (shown_target,) = _images(path, f"/case/{c}/target")
        shown_moving = _images(path, f"/world/case_{c}/carm/moving")[0]
        lo = min(float(target[c].min()), float(moving0[c].min()))
        hi = max(float(target[c].max()), float(moving0[c].max()))
        expect_t = np.clip(np.rint((target[c].double().numpy() - lo) * 255 / (hi - lo)), 0, 255)
        expect_m = np.clip(np.rint((moving0[c].double().numpy() - lo) * 255 / (hi - lo)), 0, 255)
        assert np.abs(shown_target.astype(int) - expect_t).max() <= 1
        assert np.abs(shown_moving.astype(int) - expect_m).max() <= 1
    (dim,) = _images(path, "/case/0/target")
    assert dim.max() <= 129 and _images(path, "/world/case_0/carm/moving")[0].max() == 255
    texts = recorded_columns(path, "/case/1/stage")["TextLog:text"]
    assert any("Proposed,1" in str(t) for t in texts)


def test_trace_into_an_open_recording(volume, tmp_path):
    path = tmp_path / "mine.rrd"
    rec = rr.RecordingStream("user-app", recording_id="user-run")
    rec.save(str(path))
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    result = register(volume, target, GEOMETRY, torch.zeros(1, 6) + 1.0, method="intensity", trace=rec, schedule=Schedule(max_iters=12))
    assert result.trace_path is None  # the caller owns the stream
    rec.flush()
    rec.disconnect()
    counts = read_entities(path)
    assert counts["/case/0/loss"] == int(result.iterations[0])


def test_bad_trace_targets_are_errors_before_any_work(volume, tmp_path):
    (tmp_path / "old.rrd").write_bytes(b"an earlier run")
    (tmp_path / "folder.rrd").mkdir()
    bad = [
        (tmp_path / "missing" / "x.rrd", "does not exist"),
        (tmp_path / "x.txt", "must end in .rrd"),
        (tmp_path / "folder.rrd", "is a folder"),
        (tmp_path / "old.rrd", "already exists"),
    ]
    for target, message in bad:
        with pytest.raises(ValueError, match=message):
            TraceOptions(target)
    import warpdrr

    with pytest.raises(ValueError, match="inside the installed package"):
        TraceOptions(warpdrr.outputs.package_folders()[0] / "x.rrd")
    with pytest.raises(TypeError, match="trace target must be"):
        TraceOptions(3)
    with pytest.raises(ValueError, match="one name per case"):
        TraceOptions(tmp_path / "a.rrd", cases=[0, 1], names=["zero"])
    with pytest.raises(ValueError, match="names must differ"):
        TraceOptions(tmp_path / "a.rrd", names=["zero", "zero"])
    with pytest.raises(ValueError, match="every must be a positive"):
        TraceOptions(tmp_path / "a.rrd", every=0)
    # Through register: the same errors, before the registration runs; nothing is written.
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    for path, message in bad:
        with pytest.raises(ValueError, match=message):
            register(volume, target, GEOMETRY, torch.zeros(1, 6), method="intensity", trace=path, schedule=Schedule(max_iters=11))
    with pytest.raises(ValueError, match="outside the batch"):
        register(volume, target, GEOMETRY, torch.zeros(1, 6), method="intensity", trace=TraceOptions(tmp_path / "a.rrd", cases=[3]))
    assert (tmp_path / "old.rrd").read_bytes() == b"an earlier run"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.rrd", "old.rrd"]
    # overwrite=True replaces it.
    options = TraceOptions(tmp_path / "old.rrd", overwrite=True)
    result = register(volume, target, GEOMETRY, torch.zeros(1, 6), method="intensity", trace=options, schedule=Schedule(max_iters=11))
    assert result.trace_path == str(tmp_path / "old.rrd")
    assert read_entities(tmp_path / "old.rrd")["/case/0/loss"] == int(result.iterations[0])


def test_a_second_writer_to_the_same_file_gets_a_clear_error(volume, tmp_path):
    """Two registrations tracing to one .rrd: the second is refused while the first writes, and the
    first's file reads back whole."""
    path = tmp_path / "run.rrd"
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    first = RegistrationTracer.open(TraceOptions(path), volume=volume, geometry=GEOMETRY, target=target)
    assert first is not None and incomplete_path(path).exists() and not path.exists()
    with pytest.raises(ValueError, match="being written by another registration"):
        register(volume, target, GEOMETRY, torch.zeros(1, 6), method="intensity", trace=path, schedule=Schedule(max_iters=11))
    with pytest.raises(ValueError, match="being written by another registration"):
        RegistrationTracer.open(path, volume=volume, geometry=GEOMETRY, target=target)
    first.log_iteration([0], [0], torch.zeros(1, 6), torch.tensor([0.5]), target)
    assert first.close() == str(path)
    assert read_entities(path)["/case/0/loss"] == 1  # readable: no second writer mixed into it
    assert not incomplete_path(path).exists()
    with pytest.raises(ValueError, match="already exists"):
        register(volume, target, GEOMETRY, torch.zeros(1, 6), method="intensity", trace=path, schedule=Schedule(max_iters=11))


def test_an_interrupted_trace_is_marked_incomplete(volume, tmp_path):
    path = tmp_path / "run.rrd"
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    calls = []

    def interrupting_ncc(moving, fixed):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        from warpdrr.similarity import ncc

        return ncc(moving, fixed)

    with pytest.raises(KeyboardInterrupt):
        register(volume, target, GEOMETRY, torch.zeros(1, 6) + 1.0, method="intensity", similarity=interrupting_ncc, trace=path, schedule=Schedule(max_iters=20))
    gc.collect()  # the tracer of the interrupted call goes away, and its lock with it
    assert not path.exists()
    partial = incomplete_path(path)
    assert partial.name == "run.incomplete.rrd" and partial.exists()
    # A new trace to the same target warns that it replaces the leftover, then completes normally.
    with pytest.warns(RuntimeWarning, match="incomplete trace left by an interrupted"):
        result = register(volume, target, GEOMETRY, torch.zeros(1, 6) + 1.0, method="intensity", similarity="ncc", trace=path, schedule=Schedule(max_iters=11))
    assert result.trace_path == str(path) and not partial.exists()
    # abort(): what a registration calls when it is interrupted; the file keeps the incomplete name.
    other = tmp_path / "other.rrd"
    tracer = RegistrationTracer.open(other, volume=volume, geometry=GEOMETRY, target=target)
    tracer.log_iteration([0], [0], torch.zeros(1, 6), torch.tensor([0.5]), target)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a file with no footer reads back with a legacy-format warning
        assert tracer.abort("KeyboardInterrupt") == str(incomplete_path(other))
        texts = recorded_columns(incomplete_path(other), "/case/0/stage")["TextLog:text"]
    assert not other.exists() and any("stopped: KeyboardInterrupt" in str(t) for t in texts)


def test_cli_register_traces_and_never_overwrites(tmp_path, capsys):
    from warpdrr.cli import main

    small = ["--phantom", "21", "--shape", "32", "--step", "2"]
    npy = tmp_path / "t.npy"
    assert main(["render", *small, "--detector", "24", "--pose", "3", "0", "0", "4", "0", "0", "--out", str(npy)]) == 0
    rrd = tmp_path / "run.rrd"
    argv = ["register", *small, "--target", str(npy), "--trace", str(rrd), "--max-iters", "12"]
    assert main(argv) == 0
    counts = read_entities(rrd)
    assert counts["/case/0/loss"] >= 10 and "/world/bone" in counts and "/world/case_0/carm/moving" in counts
    before = rrd.read_bytes()
    capsys.readouterr()
    assert main(argv) != 0
    err = capsys.readouterr().err.strip()
    assert "already exists" in err and len(err.splitlines()) == 1
    assert rrd.read_bytes() == before


def test_trace_failure_while_logging_is_a_warning_not_an_error(volume, tmp_path, monkeypatch):
    """Once the options are right, a failing rerun call only stops the trace; the file keeps the
    incomplete name and the registration finishes."""
    import warpdrr.trace

    def broken(self, *args):
        raise RuntimeError("disk full")

    monkeypatch.setattr(warpdrr.trace.RegistrationTracer, "_log_iteration", broken)
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    path = tmp_path / "x.rrd"
    with pytest.warns(RuntimeWarning) as caught:
        result = register(volume, target, GEOMETRY, torch.zeros(1, 6), method="intensity", trace=path, schedule=Schedule(max_iters=11))
    messages = [str(w.message) for w in caught]
    assert any("trace stopped after an error: disk full" in m for m in messages)
    assert any("registration trace is incomplete; kept as" in m for m in messages)
    assert result.trace_path is None and result.pose.shape == (1, 6)
    assert incomplete_path(path).exists() and not path.exists()


def test_untraced_run_logs_nothing(volume, tmp_path, monkeypatch):
    import warpdrr.trace

    def boom(*args, **kwargs):
        raise AssertionError("tracer used without trace=")

    monkeypatch.setattr(warpdrr.trace.RegistrationTracer, "open", boom)
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register(volume, target, GEOMETRY, torch.zeros(1, 6), schedule=Schedule(max_iters=11))
