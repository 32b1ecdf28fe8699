"""Figures of bench/table1.py: Figure 2 (box plots of paired RMSE differences with one-tailed t-tests)
and Figure 3 (target, start and result DRRs with difference maps). matplotlib, Agg backend."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

import warpdrr  # noqa: E402

__all__ = ["figure2", "figure3", "pick_cases"]

SIGNIFICANCE = 1e-4


def _names():
    from .table1 import ESTIMATOR_LABELS, LABELS, RANGE_TITLES, SOURCES

    return ESTIMATOR_LABELS, LABELS, RANGE_TITLES, SOURCES


def figure2(runs: dict, tests: list[dict], sources, ranges, estimators, path: Path, dpi: int = 100) -> dict | None:
    """Per-case RMSE difference Original minus Proposed (rotation deg, translation mm), one panel per
    (source, range) and quantity, one box per (estimator, proposed start); * where the one-tailed
    paired t-test gives p < 1e-4. Returns {"path", "caption"} or None when no Proposed start ran."""
    est_labels, labels, range_titles, source_titles = _names()
    rows = []
    for source in sources:
        for pose_range in ranges:
            items = [t for t in tests if t["source"] == source and t["range"] == pose_range
                     and t["estimator"] in estimators]
            if items:
                rows.append((source, pose_range, items))
    if not rows:
        return None
    height = max(2.2, 0.45 * max(len(items) for _, _, items in rows) + 1.2)
    fig, axes = plt.subplots(len(rows), 2, figsize=(12, height * len(rows)), squeeze=False)
    for r, (source, pose_range, items) in enumerate(rows):
        for c, (key, unit, name) in enumerate((("rot_rmse", "deg", "rotation"), ("trans_rmse", "mm", "translation"))):
            ax = axes[r, c]
            data, names, marks = [], [], []
            for t in items:
                base = runs[(source, pose_range, t["estimator"], "original")].errors[key]
                prop = runs[(source, pose_range, t["estimator"], t["start"])].errors[key]
                data.append((base - prop).numpy())
                names.append(f"{est_labels.get(t['estimator'], t['estimator'])}\n(Orig. - {labels[t['start']]})")
                marks.append(t[key]["p"])
            # Top-down in the order of the table (Proposed,1 first).
            data, names, marks = data[::-1], names[::-1], marks[::-1]
            ax.boxplot(data, orientation="horizontal", widths=0.6, showfliers=True,
                       flierprops={"markersize": 2, "alpha": 0.4}, medianprops={"color": "black"})
            ax.set_yticks(range(1, len(names) + 1), names, fontsize=8)
            ax.axvline(0.0, color="red", linewidth=1.2)
            lo, hi = ax.get_xlim()
            for i, p in enumerate(marks, start=1):
                text = "n/a" if not math.isfinite(p) else (f"* p={p:.1e}" if p < SIGNIFICANCE else f"p={p:.2g}")
                ax.text(hi, i, " " + text, va="center", ha="left", fontsize=8,
                        fontweight="bold" if math.isfinite(p) and p < SIGNIFICANCE else "normal")
            ax.set_xlabel(f"{name} RMSE difference, Original - Proposed ({unit}); > 0: learned start better", fontsize=8)
            short = "Gao range" if pose_range == "gao" else "extended range"
            ax.set_title(f"{short}, {source_titles[source]}: {name}", fontsize=9)
            ax.tick_params(axis="x", labelsize=8)
    fig.tight_layout()
    fig.subplots_adjust(right=0.9)
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    caption = ("Figure 2 (like the paper's): per-case RMSE difference Original minus Proposed on the same targets "
               "(rotation in degrees, translation in mm); the red line is zero, boxes right of it mean the learned "
               f"start ended closer. * marks a one-tailed paired t-test (scipy ttest_rel, alternative='greater') "
               f"with p < {SIGNIFICANCE:g}, as the paper's figure.")
    return {"path": path, "caption": caption}


def pick_cases(original_mtre: torch.Tensor, proposed_mtre: torch.Tensor, threshold: float = 10.0) -> list[tuple[int, str]]:
    """Two case indices for Figure 3 and why each was chosen: (1) among cases where Original fails
    and Proposed succeeds (mTRE vs ``threshold`` mm), the one with the largest mTRE reduction (any
    case if none qualifies), (2) the case whose reduction is the median (a typical case)."""
    d = original_mtre - proposed_mtre
    n = d.shape[0]
    flips = ((original_mtre >= threshold) & (proposed_mtre < threshold)).nonzero().flatten()
    if flips.numel():
        first = int(flips[d[flips].argmax()])
        why = "largest mTRE reduction among the cases where Original fails and Proposed succeeds"
    else:
        first = int(d.argmax())
        why = "largest mTRE reduction (no case where Original fails and Proposed succeeds)"
    picks = [(first, why)]
    if n > 1:
        order = d.argsort()
        rest = [int(i) for i in order if int(i) != first]
        picks.append((rest[(len(rest) - 1) // 2], "median mTRE reduction (a typical case)"))
    return picks


def figure3(runs: dict, cases_by: dict, geometry, estimator: str, ranges, device, path: Path,
            dpi: int = 100) -> dict | None:
    """Target, start and result DRRs and their differences from the target (moving minus target, red
    positive, blue negative) for two phantom cases, Original and the first Proposed start, in the
    first range. Returns {"path", "caption"} or None when no Proposed start ran."""
    est_labels, labels, _, _ = _names()
    pose_range = ranges[0]
    proposed = next((s for (src, r, e, s) in runs if src == "phantom" and r == pose_range and e == estimator
                     and s != "original"), None)
    if proposed is None:
        return None
    cases = cases_by[("phantom", pose_range)]
    orig = runs[("phantom", pose_range, estimator, "original")]
    prop = runs[("phantom", pose_range, estimator, proposed)]
    picks = pick_cases(orig.errors["mtre"], prop.errors["mtre"])
    n_rows = 2 * len(picks)
    fig, axes = plt.subplots(n_rows, 5, figsize=(13, 2.8 * n_rows), squeeze=False, layout="constrained")
    heads = ["target", "start (theta0)", "start - target", "registration result", "result - target"]
    whys = []
    for p, (i, why) in enumerate(picks):
        key = cases.case_volume[i]
        volume = cases.volumes[key]
        target = cases.targets[i].float().cpu()
        with torch.no_grad():
            imgs = {}
            for run in (orig, prop):
                poses = torch.stack([run.init[i], run.pose[i]]).to(device)
                imgs[run.start] = warpdrr.render(volume, poses, geometry).float().cpu()
        diffs = [imgs[s][k] - target for s in imgs for k in (0, 1)]
        vlim = max(float(d.abs().max()) for d in diffs) or 1.0
        vmax = max(float(target.max()), max(float(im.max()) for im in imgs.values()))
        whys.append(f"case {i} ({key}): {why}")
        for q, run in enumerate((orig, prop)):
            row = 2 * p + q
            start_img, result_img = imgs[run.start]
            panels = [(target, "gray"), (start_img, "gray"), (start_img - target, "bwr"),
                      (result_img, "gray"), (result_img - target, "bwr")]
            for c, (img, cmap) in enumerate(panels):
                ax = axes[row, c]
                if cmap == "bwr":
                    im = ax.imshow(img.numpy(), cmap=cmap, vmin=-vlim, vmax=vlim)
                else:
                    im = ax.imshow(img.numpy(), cmap=cmap, vmin=0, vmax=vmax)
                ax.set_xticks([]), ax.set_yticks([])
                if row == 0:
                    ax.set_title(heads[c], fontsize=9)
                if c == 4:  # one difference scale per case, shared by its two rows
                    fig.colorbar(im, ax=axes[row, :].tolist(), fraction=0.02, pad=0.01, label="moving - target")
            s_mtre = float(runs[("phantom", pose_range, "initializer", run.start)].errors["mtre"][i])
            r_mtre = float(run.errors["mtre"][i])
            axes[row, 0].set_ylabel(f"case {i} ({key})\n{labels[run.start]}", fontsize=8)
            axes[row, 1].set_xlabel(f"mTRE {s_mtre:.1f} mm", fontsize=8)
            axes[row, 3].set_xlabel(f"mTRE {r_mtre:.1f} mm, {int(run.iterations[i])} iterations", fontsize=8)
    fig.suptitle(f"{est_labels.get(estimator, estimator)}, {pose_range} range: Original vs {labels[proposed]} start "
                 "(difference maps: moving minus target, red positive, blue negative)", fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    caption = (f"Figure 3 (like the paper's): {est_labels.get(estimator, estimator)} registration in the {pose_range} "
               f"range from the Original and {labels[proposed]} starts; columns: target DRR, start DRR, start minus "
               "target, result DRR, result minus target (red positive, blue negative, one colour scale per case). "
               "Cases: " + "; ".join(whys) + ".")
    return {"path": path, "caption": caption}
