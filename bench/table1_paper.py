"""The paper's Table 1, transcribed (Suh, Martin, Moyer: regression-based pelvic pose initialization).

``PAPER[range][estimator][start] = (mean iters, rot RMSE deg, trans RMSE mm, rot MAE deg,
xy-trans MAE mm, z-trans MAE mm)``; ``mean iters`` is None for the "initializer" rows (the paper's
"-"). Ranges: "gao" (+-20 deg, +-30 mm) and "extended" (+-45 deg, +-50 mm). Estimators: "initializer"
(theta0 itself, no registration), "intensity", "miccai", "tmi". Starts: "original" (zero pose),
"proposed1", "proposed2pe", "proposed2peac". tests/test_table1.py checks this transcription against
the paper's LaTeX source when ../shared/paper/ is present.
"""

from __future__ import annotations

__all__ = ["PAPER", "PAPER_COLUMNS"]

PAPER_COLUMNS = ("iterations", "rot_rmse", "trans_rmse", "rot_mae", "xy_mae", "z_mae")

_S = ("original", "proposed1", "proposed2pe", "proposed2peac")


def _rows(*values):
    return dict(zip(_S, values))


PAPER = {
    "gao": {
        "initializer": _rows(
            (None, 11.95, 17.18, 10.71, 15.45, 15.38),
            (None, 6.12, 15.93, 5.26, 9.70, 20.92),
            (None, 8.38, 20.00, 7.24, 14.52, 23.86),
            (None, 7.29, 20.33, 6.26, 11.30, 28.95),
        ),
        "intensity": _rows(
            (211.04, 9.41, 15.48, 8.37, 11.65, 16.98),
            (110.56, 3.48, 9.99, 2.98, 5.54, 13.88),
            (131.42, 5.48, 14.29, 4.70, 10.27, 17.24),
            (121.07, 4.57, 12.98, 3.87, 7.15, 18.80),
        ),
        "miccai": _rows(
            (263.13, 12.41, 35.81, 11.03, 31.18, 30.52),
            (141.11, 2.51, 8.14, 2.04, 5.83, 8.43),
            (154.30, 3.19, 8.59, 2.66, 6.28, 9.29),
            (154.91, 3.02, 11.57, 2.50, 7.21, 14.46),
        ),
        "tmi": _rows(
            (280.19, 16.61, 49.71, 14.73, 49.57, 32.92),
            (249.00, 9.39, 41.85, 7.98, 40.20, 31.84),
            (253.76, 8.85, 42.59, 7.51, 38.24, 38.64),
            (252.87, 8.74, 45.86, 7.46, 38.67, 47.55),
        ),
    },
    "extended": {
        "initializer": _rows(
            (None, 24.20, 28.61, 21.96, 26.08, 25.71),
            (None, 8.45, 23.88, 7.35, 17.46, 27.26),
            (None, 11.19, 25.42, 9.60, 19.66, 27.45),
            (None, 9.65, 24.25, 8.35, 15.95, 31.02),
        ),
        "intensity": _rows(
            (247.77, 23.85, 30.98, 21.29, 25.21, 32.01),
            (154.09, 7.14, 18.90, 6.21, 12.85, 23.45),
            (156.85, 8.93, 21.15, 7.63, 16.07, 23.81),
            (152.98, 7.68, 19.06, 6.60, 12.21, 24.80),
        ),
        "miccai": _rows(
            (299.15, 26.10, 80.92, 23.48, 75.11, 65.95),
            (250.42, 8.34, 63.48, 6.99, 58.41, 49.24),
            (241.02, 8.56, 58.37, 7.29, 53.87, 45.29),
            (242.99, 8.66, 59.94, 7.25, 54.00, 49.79),
        ),
        "tmi": _rows(
            (300.00, 26.96, 46.98, 24.30, 47.12, 30.76),
            (273.56, 8.97, 37.64, 7.83, 35.70, 28.31),
            (266.65, 9.11, 35.29, 7.86, 33.33, 27.84),
            (266.26, 9.33, 38.21, 8.00, 33.89, 35.55),
        ),
    },
}
