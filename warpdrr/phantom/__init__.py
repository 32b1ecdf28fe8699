"""The built-in procedural pelvis cohort: :func:`pelvis_phantom` (subjects 0-19 train, 20-24 test)."""

from .pelvis import (
    FIELD_MM,
    GRID_CENTRE,
    PARAMETER_RANGES,
    TEST_SUBJECTS,
    TRAIN_SUBJECTS,
    pelvis_parameters,
    pelvis_phantom,
)

__all__ = [
    "pelvis_phantom",
    "pelvis_parameters",
    "PARAMETER_RANGES",
    "TRAIN_SUBJECTS",
    "TEST_SUBJECTS",
    "FIELD_MM",
    "GRID_CENTRE",
]
