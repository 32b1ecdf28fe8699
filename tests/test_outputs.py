"""warpdrr.outputs: outputs are checked before work, written atomically with mode 0644, never over
an existing file or into the package unless asked."""

import os
import stat

import pytest

import warpdrr
from warpdrr.outputs import atomic_write, atomic_write_text, check_output


def test_check_output_refuses_what_cannot_be_a_new_file(tmp_path):
    with pytest.raises(ValueError, match="must end in .png or .npy"):
        check_output(tmp_path / "a.jpg", suffixes=(".png", ".npy"))
    with pytest.raises(ValueError, match="does not exist"):
        check_output(tmp_path / "missing" / "a.png")
    with pytest.raises(ValueError, match="is a folder"):
        check_output(tmp_path)
    (tmp_path / "old.png").write_bytes(b"x")
    with pytest.raises(ValueError, match="already exists"):
        check_output(tmp_path / "old.png")
    assert check_output(tmp_path / "old.png", overwrite=True) == tmp_path / "old.png"
    os.mkfifo(tmp_path / "fifo.png")
    with pytest.raises(ValueError, match="not a regular file"):
        check_output(tmp_path / "fifo.png", overwrite=True)
    package = os.path.dirname(warpdrr.__file__)
    with pytest.raises(ValueError, match="inside the installed package"):
        check_output(os.path.join(package, "learned", "checkpoints", "miccai.safetensors"), overwrite=True)


def test_atomic_write_is_all_or_nothing_with_mode_0644(tmp_path):
    path = tmp_path / "out.txt"
    old_umask = os.umask(0o077)
    try:
        atomic_write_text(path, "first")
    finally:
        os.umask(old_umask)
    assert path.read_text() == "first"
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    with pytest.raises(ValueError, match="already exists"):
        atomic_write_text(path, "second")
    assert path.read_text() == "first"

    def broken(tmp):
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(path, broken, overwrite=True)
    assert path.read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]  # no temporary left behind
    atomic_write_text(path, "second", overwrite=True)
    assert path.read_text() == "second"
