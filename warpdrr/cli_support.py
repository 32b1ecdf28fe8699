"""What the command lines (``warpdrr``, ``init-net``, ``warpdrr-learn``) share: one error style.

Every bad value is one line on stderr naming the option and the value, exit status 2; a traceback
only with ``--debug``. :class:`Parser` makes argparse's own errors one line (no usage block); the
argument types below check values as they are parsed (``--samples 0``, ``--detector 0``, a missing
``--ct``), so a bad value never reaches the code that would divide by it; :func:`run_command` turns
what the library raises for bad input (ValueError, TypeError, FileNotFoundError, OSError, each already
naming its problem) into that one line too.
"""

from __future__ import annotations

import argparse
import math
import sys
import traceback
from collections.abc import Callable
from pathlib import Path

__all__ = [
    "Parser",
    "UsageError",
    "positive_int",
    "nonnegative_int",
    "int_in",
    "detector_pixels",
    "volume_voxels",
    "DETECTOR_RANGE",
    "SHAPE_RANGE",
    "positive_float",
    "finite_float",
    "fraction",
    "existing_file",
    "existing_path",
    "check_device",
    "run_command",
]


class UsageError(ValueError):
    """A bad combination of options, found after parsing (e.g. overlapping subject splits)."""


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``prog: error: argument --x: ...``, exit 2)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _number(text: str, kind, what: str, ok: Callable[[float], bool]):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return _number(text, int, "a positive integer", lambda v: v >= 1)


def nonnegative_int(text: str) -> int:
    """An integer >= 0."""
    return _number(text, int, "a non-negative integer", lambda v: v >= 0)


# Limits of sizes: beyond them a value is a mistake or would not fit in memory (a
# 200000^2 detector, a 100000^3 volume), refused while parsing rather than by the allocator.
DETECTOR_RANGE = (3, 4096)
SHAPE_RANGE = (8, 1024)


def int_in(lo: int, hi: int) -> Callable[[str], int]:
    """An argument type: an integer in ``lo..hi``."""
    def parse(text: str) -> int:
        value = _number(text, int, f"an integer in {lo}..{hi}", lambda v: True)
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer in {lo}..{hi}, got {text!r}")
        return value
    parse.__name__ = f"int_in_{lo}_{hi}"
    return parse


def detector_pixels(text: str) -> int:
    """Detector pixels per side, in :data:`DETECTOR_RANGE`."""
    return int_in(*DETECTOR_RANGE)(text)


def volume_voxels(text: str) -> int:
    """Volume voxels per side, in :data:`SHAPE_RANGE`."""
    return int_in(*SHAPE_RANGE)(text)


def positive_float(text: str) -> float:
    """A finite number > 0."""
    return _number(text, float, "a positive number", lambda v: math.isfinite(v) and v > 0)


def finite_float(text: str) -> float:
    """A finite number (a pose component, an offset in mm)."""
    return _number(text, float, "a finite number", math.isfinite)


def fraction(text: str) -> float:
    """A number in [0, 1]."""
    return _number(text, float, "a number in [0, 1]", lambda v: 0 <= v <= 1)


def _kind(path: Path) -> str:
    """What a path that is neither a regular file nor a folder is, for messages naming the real cause."""
    import stat

    mode = path.stat().st_mode
    for test, name in ((stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device")):
        if test(mode):
            return name
    return "not a regular file"


def existing_file(text: str) -> str:
    """A path to an existing regular file."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"no such file: {text!r}")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a folder, not a file")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text!r} is {_kind(path)}, not a regular file")
    return text


def existing_path(text: str) -> str:
    """A path to an existing file or folder (a NIfTI file or a DICOM folder)."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"no such file or folder: {text!r}")
    if not (path.is_file() or path.is_dir()):
        raise argparse.ArgumentTypeError(f"{text!r} is {_kind(path)}, not a regular file or folder")
    return text


def check_device(text: str | None, option: str = "--device") -> str | None:
    """A device: None (the default), "cpu", "cuda" or "cuda:N" with a GPU present;
    UsageError naming ``option`` otherwise."""
    if text is None:
        return None
    from .bridge import as_device

    try:
        as_device(text, option)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return text


def run_command(prog: str, handler: Callable[[], int], debug: bool) -> int:
    """Run ``handler()`` and return its exit status; bad input becomes one line and status 2.

    ValueError, TypeError, FileNotFoundError and other OSErrors (what the library raises for bad
    input, each naming its problem) print ``prog: error: <first line>``, status 2; a run that fails
    on its way (RuntimeError: e.g. a time budget too small for one step, CUDA out of memory;
    FloatingPointError: a loss that diverged) prints ``prog: failed: <first line>``, status 1; Ctrl-C
    prints one line and gives 130; any other exception is a bug: one line pointing to ``--debug``,
    status 1. With ``debug`` every exception propagates with its traceback.
    """
    if debug:
        return handler()
    try:
        return handler()
    except (ValueError, TypeError, OSError) as exc:
        text = str(exc).strip() or type(exc).__name__
        if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
            text = f"{exc.strerror}: {exc.filename!r}"
        print(f"{prog}: error: {text.splitlines()[0]}", file=sys.stderr)
        return 2
    except (RuntimeError, FloatingPointError) as exc:
        text = str(exc).strip() or type(exc).__name__
        print(f"{prog}: failed: {text.splitlines()[0]}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - a bug: one line, the traceback with --debug
        last = traceback.extract_tb(exc.__traceback__)[-1]
        print(f"{prog}: internal error: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''} "
              f"(at {Path(last.filename).name}:{last.lineno}; run with --debug for the traceback)", file=sys.stderr)
        return 1
