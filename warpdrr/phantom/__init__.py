"""The built-in procedural pelvis cohort: :func:`pelvis_phantom` (subjects 0-19 train, 20-24 test)."""

from . import pelvis
from .pelvis import (
    FIELD_MM,
    GRID_CENTRE,
    PARAMETER_RANGES,
    TEST_SUBJECTS,
    TRAIN_SUBJECTS,
    hu_from_mu,
    pelvis_parameters,
    pelvis_phantom,
)

__all__ = ["cohort", "parse_subjects", *pelvis.__all__]


def cohort(subjects, shape: int = 128, device="cpu", volumes: dict | None = None) -> dict:
    """{subject id: Volume} on ``device`` for training and evaluation loops.

    Builds ``pelvis_phantom(s, shape)`` for each subject, or, when ``volumes`` (subject id -> Volume,
    e.g. another cohort of real CTs) is given, takes those and checks that every subject is there.
    """
    subjects = [int(s) for s in subjects]
    if volumes is None:
        return {s: pelvis_phantom(s, shape=shape).to(device) for s in subjects}
    missing = [s for s in subjects if s not in volumes]
    if missing:
        raise ValueError(f"volumes lacks subjects {missing}")
    return {s: volumes[s].to(device) for s in subjects}


def parse_subjects(text: str) -> list[int]:
    """"0-17" or "0,3,5-7" -> sorted unique ints; ValueError naming the bad piece."""
    out: set[int] = set()
    for piece in text.split(","):
        piece = piece.strip()
        if not piece:
            continue
        try:
            if "-" in piece:
                lo, hi = piece.split("-")
                lo_i, hi_i = int(lo), int(hi)
                if hi_i < lo_i:
                    raise ValueError
                out.update(range(lo_i, hi_i + 1))
            else:
                out.add(int(piece))
        except ValueError:
            raise ValueError(f"bad subject list piece {piece!r} in {text!r}: use e.g. '0-17' or '0,2,5-7'") from None
    if not out:
        raise ValueError(f"empty subject list {text!r}")
    return sorted(out)
