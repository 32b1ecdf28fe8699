"""Registration traces: the .rrd is read back and its entities counted; failures only warn."""

import warnings
from types import SimpleNamespace

import pytest
import rerun as rr
import torch
from rerun.chunk import RrdReader

from warpdrr import Geometry, render
from warpdrr.register import Schedule, register
from warpdrr.trace import read_entities

from test_register import phantom_like

GEOMETRY = Geometry.paper(step=2.0).with_detector(32)


@pytest.fixture(scope="module")
def volume():
    return phantom_like(32, 7.5)


def test_trace_file_content(volume, tmp_path):
    truth = torch.tensor([[3.0, -2.0, 4.0, 5.0, -4.0, 6.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]])
    target = render(volume, truth, GEOMETRY)
    path = tmp_path / "run.rrd"
    global_before = rr.get_global_data_recording()
    result = register(
        volume, target, GEOMETRY, torch.zeros(3, 6), truth=truth, schedule=Schedule(max_iters=25),
        # TraceOptions's fields (warpdrr.trace.TraceOptions where the tracing module provides it)
        trace=SimpleNamespace(target=path, every=3, cases=[0, 1]),
    )
    assert rr.get_global_data_recording() is global_before  # the user's global recording is untouched
    assert result.trace_path == str(path) and path.exists()
    counts = read_entities(path)
    for c in (0, 1):
        n = int(result.iterations[c])
        assert counts[f"/case/{c}/loss"] == n
        assert counts[f"/case/{c}/pose/tz"] == n + 1  # + the static series style
        assert counts[f"/case/{c}/error/mtre_mm"] == n
        assert counts[f"/case/{c}/target"] == 1
        assert counts[f"/case/{c}/moving"] == len(range(0, n, 3))
        assert counts[f"/case/{c}/difference"] == len(range(0, n, 3))
        assert f"/world/case_{c}/carm" in counts and f"/world/case_{c}/truth" in counts
    assert not any(k.startswith("/case/2/") for k in counts)  # case 2 was not traced
    assert counts["/world/volume"] == 1 and counts["/world/bone"] == 1
    reader = RrdReader(path)
    assert len(reader.blueprints()) == 1
    # The camera entity carries both a Transform3D and a Pinhole; the difference image is RGB.
    columns = set()
    for chunk in reader.stream():
        if chunk.entity_path in ("/world/case_0/carm", "/case/0/difference"):
            columns.update(chunk.to_record_batch().schema.names)
    assert any(c.startswith("Transform3D:") for c in columns)
    assert any(c.startswith("Pinhole:") for c in columns)
    assert "Image:buffer" in columns


def test_trace_into_an_open_recording(volume, tmp_path):
    path = tmp_path / "mine.rrd"
    rec = rr.RecordingStream("user-app", recording_id="user-run")
    rec.save(str(path))
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    result = register(volume, target, GEOMETRY, torch.zeros(1, 6) + 1.0, trace=rec, schedule=Schedule(max_iters=12))
    assert result.trace_path is None  # the caller owns the stream
    rec.flush()
    rec.disconnect()
    counts = read_entities(path)
    assert counts["/case/0/loss"] == int(result.iterations[0])


def test_trace_failure_is_a_warning_not_an_error(volume, tmp_path):
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    with pytest.warns(RuntimeWarning, match="trace disabled"):
        result = register(volume, target, GEOMETRY, torch.zeros(1, 6), trace=tmp_path / "missing" / "x.rrd", schedule=Schedule(max_iters=11))
    assert result.trace_path is None and result.pose.shape == (1, 6)
    with pytest.warns(RuntimeWarning, match="must end in .rrd"):
        register(volume, target, GEOMETRY, torch.zeros(1, 6), trace=tmp_path / "x.txt", schedule=Schedule(max_iters=11))


def test_untraced_run_logs_nothing(volume, tmp_path, monkeypatch):
    import warpdrr.trace

    def boom(*args, **kwargs):
        raise AssertionError("tracer used without trace=")

    monkeypatch.setattr(warpdrr.trace.RegistrationTracer, "open", boom)
    target = render(volume, torch.zeros(1, 6), GEOMETRY)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register(volume, target, GEOMETRY, torch.zeros(1, 6), schedule=Schedule(max_iters=11))
