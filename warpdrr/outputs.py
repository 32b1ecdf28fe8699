"""Writing files that a user or the package owns: checked before any work, written atomically.

Every file warpdrr, ``init-net`` and ``warpdrr-learn`` write goes through :func:`check_output` (before
the work that produces it starts, so a bad ``--out`` costs nothing) and :func:`atomic_write` (to a
temporary name in the destination folder, then renamed over the destination, with mode 0644), so a
reader never sees a half-written file and a crash leaves the old file, or none, in place.

Nothing is overwritten unless the caller says ``overwrite=True``, and nothing is ever written inside
the installed ``warpdrr`` or ``init_net`` packages (their shipped checkpoints are read-only data).
"""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

__all__ = ["check_output", "atomic_write", "atomic_write_text", "atomic_write_bytes", "package_folders"]

FILE_MODE = 0o644


def package_folders() -> list[Path]:
    """The folders of the installed ``warpdrr`` and ``init_net`` packages (never written into)."""
    folders = [Path(__file__).resolve().parent]
    try:
        import init_net

        folders.append(Path(init_net.__file__).resolve().parent)
    except ImportError:  # warpdrr installed without the initializer package
        pass
    return folders


def check_output(
    path,
    *,
    suffixes: Iterable[str] | None = None,
    overwrite: bool = False,
    what: str = "output",
) -> Path:
    """Check that ``path`` can be written as a new file, before any work; return it as a Path.

    Raises ValueError with one line naming ``what`` and the problem: a suffix not in ``suffixes``
    (e.g. ``(".png", ".npy")``), a folder that does not exist or is not writable, a path that is a
    folder or a special file, a file that exists (unless ``overwrite``), or a place inside the
    installed package.
    """
    path = Path(path)
    if suffixes is not None:
        allowed = tuple(suffixes)
        if not any(path.name.endswith(s) for s in allowed):
            raise ValueError(f"{what} {str(path)!r} must end in {' or '.join(allowed)}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise ValueError(f"{what} {str(path)!r}: the folder {str(parent)!r} does not exist")
    if not parent.is_dir():
        raise ValueError(f"{what} {str(path)!r}: {str(parent)!r} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {str(path)!r}: the folder {str(parent)!r} is not writable")
    resolved = parent.resolve() / path.name
    for folder in package_folders():
        if resolved == folder or folder in resolved.parents:
            raise ValueError(
                f"{what} {str(path)!r} is inside the installed package ({folder}); write it somewhere else"
            )
    if path.exists() or path.is_symlink():
        mode = path.lstat().st_mode
        if stat.S_ISDIR(mode):
            raise ValueError(f"{what} {str(path)!r} is a folder, not a file")
        if not stat.S_ISREG(mode):
            raise ValueError(f"{what} {str(path)!r} exists and is not a regular file")
        if not overwrite:
            raise ValueError(f"{what} {str(path)!r} already exists (choose another name, or allow overwriting)")
    return path


def atomic_write(path, write: Callable[[Path], None], *, overwrite: bool = False) -> Path:
    """Run ``write(temporary_path)`` and move the result to ``path`` in one rename, mode 0644.

    The temporary file lies in ``path``'s folder (so the rename is atomic on one file system) and is
    removed if ``write`` raises. Without ``overwrite`` an existing ``path`` is an error, also one that
    appeared while ``write`` ran (the final step links rather than renames, which fails if the name
    is taken).
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.chmod(tmp, FILE_MODE)
        if overwrite:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise ValueError(f"{str(path)!r} already exists (it appeared while it was being written)") from None
            except OSError:  # a file system without hard links: check, then rename
                if path.exists():
                    raise ValueError(f"{str(path)!r} already exists (it appeared while it was being written)") from None
                os.replace(tmp, path)
            tmp.unlink(missing_ok=True)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path, data: bytes, *, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: tmp.write_bytes(data), overwrite=overwrite)


def atomic_write_text(path, text: str, *, overwrite: bool = False) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"), overwrite=overwrite)
