"""The "Read it" paragraph of bench/table1.py's results, generated from the numbers of a run.

Every verdict here is computed (counts of comparisons where a claim of the paper holds, p-values,
ratios to the paper's cells); the only fixed text is the wording and the list of known setup
differences, each filled in with the run's actual settings.
"""

from __future__ import annotations

import math

from .table1_paper import PAPER, PAPER_COLUMNS

__all__ = ["read_it", "claim_counts"]

SIGNIFICANCE = 1e-4


def _label(estimator: str) -> str:
    from .table1 import ESTIMATOR_LABELS

    return ESTIMATOR_LABELS.get(estimator, estimator)


def _start(start: str) -> str:
    from .table1 import LABELS

    return LABELS[start]


def _verdict(k: int, m: int) -> str:
    if m == 0:
        return "cannot be judged (no comparison ran)"
    if k == m:
        return f"holds ({k} of {m})"
    if k == 0:
        return f"does not hold (0 of {m})"
    return f"holds in {k} of {m} only"


def _pstr(p: float) -> str:
    return "n/a" if not math.isfinite(p) else f"{p:.1g}"


def claim_counts(runs: dict, tests: list[dict], source: str) -> dict:
    """Counts of the paper's claims over (range, estimator, proposed start) of one source.

    Returns dict claim -> (k, m, [failing labels]) for "errors", "iterations", "significant",
    "significant05", "z_hardest" (registration rows), "z_hardest_paper" (the paper's same rows),
    "beats_initializer".
    """
    out = {key: [0, 0, []] for key in ("errors", "iterations", "significant", "significant05", "z_hardest",
                                       "z_hardest_paper", "beats_initializer")}

    def tally(key, ok, label):
        out[key][1] += 1
        if ok:
            out[key][0] += 1
        else:
            out[key][2].append(label)

    for t in tests:
        if t["source"] != source or t["estimator"] == "initializer":
            continue
        label = f"{_label(t['estimator'])} {_start(t['start'])} {t['range']}"
        rot, trans = t["rot_rmse"], t["trans_rmse"]
        tally("errors", rot["mean_diff"] > 0 and trans["mean_diff"] > 0, label)
        tally("iterations", t["iterations"]["mean_diff"] > 0, label)
        ps = (rot["p"], trans["p"])
        tally("significant", all(math.isfinite(p) and p < SIGNIFICANCE for p in ps), label)
        tally("significant05", all(math.isfinite(p) and p < 0.05 for p in ps), label)
        init = runs.get((source, t["range"], "initializer", t["start"]))
        reg = runs[(source, t["range"], t["estimator"], t["start"])]
        if init is not None:
            si, sr = init.summary(), reg.summary()
            tally("beats_initializer", sr["rot_rmse"] < si["rot_rmse"] and sr["trans_rmse"] < si["trans_rmse"], label)
    for (src, pose_range, estimator, start), run in runs.items():
        if src != source or estimator == "initializer":
            continue
        s = run.summary()
        label = f"{_label(estimator)} {_start(start)} {pose_range}"
        tally("z_hardest", s["z_mae"] > s["xy_mae"], label)
        paper = PAPER.get(pose_range, {}).get(estimator, {}).get(start)
        if paper is not None:
            p = dict(zip(PAPER_COLUMNS, paper))
            tally("z_hardest_paper", p["z_mae"] > p["xy_mae"], label)
    return {k: tuple(v) for k, v in out.items()}


def _failing(items: list[str], limit: int = 6) -> str:
    if not items:
        return ""
    more = f" and {len(items) - limit} more" if len(items) > limit else ""
    return " (not: " + "; ".join(items[:limit]) + more + ")"


def _headline(runs: dict, tests: list[dict], source: str, ranges, estimators) -> list[str]:
    """One sentence per (range, estimator): Original vs Proposed,1 (or the first proposed start)."""
    out = []
    for pose_range in ranges:
        for estimator in estimators:
            base = runs.get((source, pose_range, estimator, "original"))
            t = next((t for t in tests if t["source"] == source and t["range"] == pose_range
                      and t["estimator"] == estimator), None)
            if base is None or t is None:
                continue
            run = runs[(source, pose_range, estimator, t["start"])]
            b, r = base.summary(), run.summary()
            pb = PAPER.get(pose_range, {}).get(estimator, {})
            paper = ""
            if "original" in pb and t["start"] in pb:
                po, pp = dict(zip(PAPER_COLUMNS, pb["original"])), dict(zip(PAPER_COLUMNS, pb[t["start"]]))
                paper = (f" (paper: {po['rot_rmse']:.2f} -> {pp['rot_rmse']:.2f} deg, {po['trans_rmse']:.2f} -> "
                         f"{pp['trans_rmse']:.2f} mm, {po['iterations']:.0f} -> {pp['iterations']:.0f} iterations)")
            out.append(
                f"{_label(estimator)}, {pose_range} range, Original -> {_start(t['start'])}: rotation RMSE "
                f"{b['rot_rmse']:.2f} -> {r['rot_rmse']:.2f} deg, translation RMSE {b['trans_rmse']:.2f} -> "
                f"{r['trans_rmse']:.2f} mm, mean iterations {b['iterations']:.0f} -> {r['iterations']:.0f}, "
                f"success {b['success_rate']:.0%} -> {r['success_rate']:.0%}{paper}; one-tailed paired p = "
                f"{_pstr(t['rot_rmse']['p'])} (rotation), {_pstr(t['trans_rmse']['p'])} (translation), "
                f"n = {t['rot_rmse']['n']}.")
    return out


def _deviations(runs: dict, source: str, limit: int = 3) -> list[tuple[float, str]]:
    """The cells (paper columns) furthest from the paper's, by |log(ours / paper)|."""
    cells = []
    for (src, pose_range, estimator, start), run in runs.items():
        paper = PAPER.get(pose_range, {}).get(estimator, {}).get(start)
        if src != source or paper is None:
            continue
        s = run.summary()
        for key, p in zip(PAPER_COLUMNS, paper):
            ours = s.get(key)
            if p is None or ours is None or not (ours > 0 and p > 0):
                continue
            cells.append((abs(math.log(ours / p)),
                          f"{_label(estimator)} ({_start(start)}) {pose_range} {key.replace('_', ' ')}: "
                          f"{ours:.2f} vs {p:.2f}"))
    return sorted(cells, reverse=True)[:limit]


def read_it(runs: dict, tests: list[dict], sources, ranges, estimators, starts, models: dict, args) -> str:
    """The generated paragraph(s); see the module docstring."""
    from warpdrr import POSE_RANGES
    from warpdrr.register import DEFAULT_LEARNING_RATES

    if not estimators:
        return "No estimator ran, so none of the paper's registration claims can be judged."
    parts = []
    if not tests:
        why = ("only the Original start was requested" if list(starts) == ["original"]
               else "no usable initializer checkpoint was found for the requested learned starts (see the notes)")
        parts.append(f"Only the Original start ran ({why}), so none of the paper's claims about learned starts "
                     "can be judged here.")
    for source in (sources if tests else []):
        c = claim_counts(runs, tests, source)
        where = "On the test phantoms" if source == "phantom" else "On the real CT (initializer trained on phantoms)"
        text = " ".join(_headline(runs, tests, source, ranges, estimators))
        text += (
            f" {where}, the claim that the learned start reduces both rotation and translation RMSE "
            f"{_verdict(*c['errors'][:2])}{_failing(c['errors'][2])}; that it reduces the mean number of iterations "
            f"{_verdict(*c['iterations'][:2])}{_failing(c['iterations'][2])}; that both reductions are significant "
            f"at the paper's p < {SIGNIFICANCE:g} {_verdict(*c['significant'][:2])}{_failing(c['significant'][2])} "
            f"(at p < 0.05: {c['significant05'][0]} of {c['significant05'][1]}). "
            f"That z (depth) stays the hardest translation, z-MAE above xy-MAE, {_verdict(*c['z_hardest'][:2])} "
            f"over the registration rows{_failing(c['z_hardest'][2])}"
        )
        if c["z_hardest_paper"][1]:
            text += f"; in the paper's own same rows it holds in {c['z_hardest_paper'][0]} of {c['z_hardest_paper'][1]}"
        text += (f". Registration from a learned start ends closer than the initializer's theta0 alone in "
                 f"{c['beats_initializer'][0]} of {c['beats_initializer'][1]} comparisons (the paper: in all).")
        parts.append(text)

    # Where the numbers differ from the paper's, and the setup differences that can explain it.
    diff = []
    zero = runs.get(("phantom", ranges[0], "initializer", "original"))
    if zero is not None:
        half = POSE_RANGES[ranges[0]][0]
        p = PAPER[ranges[0]]["initializer"]["original"][3]
        ours = zero.summary()["rot_mae"]
        diff.append(
            f"The Initializer (Original) row depends only on the pose sampler: our rotation MAE "
            f"{ours:.2f} deg in the {ranges[0]} range against {half / 2:g} expected for uniform sampling and "
            f"the paper's {p:.2f}, so the paper's Original starts were on average "
            f"{'farther from' if p > ours else 'closer to'} the truth than ours (the authors' generator drew "
            "integer magnitudes away from zero, see NOTES).")
    dev = _deviations(runs, "phantom")
    if dev:
        diff.append("The cells furthest from the paper's (ours vs paper): " + "; ".join(d for _, d in dev) + ".")
    from .table1 import AUTHORS_LR

    lr = DEFAULT_LEARNING_RATES["sgd"]
    n_cases = args.cases
    trained = sorted({(m.metadata.get("epochs"), m.metadata.get("samples")) for m in models.values()
                      if m.metadata.get("epochs") is not None}, key=str)
    diff.append(
        "Known setup differences: the test volumes are procedural phantoms (bone only), not the paper's five "
        "NMDID CTs"
        + (", and the real CT is one TotalSegmentator example with a hip implant, seen by initializers trained "
           "on phantoms" if "real_ct" in sources else "")
        + "; our DRRs follow the "
        "paper's text geometry (sid 800 mm), not the authors' code (620 mm, 2.92 mm pixels); registration uses "
        f"lr_rot {lr[0]} rad ({lr[0] / AUTHORS_LR[0]:.3g}x the authors') and lr_trans {lr[1]} mm "
        f"({lr[1] / AUTHORS_LR[1]:.3g}x the authors') with the 'increment' rotation "
        "parameterisation instead of the authors' angle-axis; "
        f"{n_cases} phantom cases per range against the paper's 2,200"
        + (f"; the initializers were trained for {', '.join(f'{e} epochs of {s} DRRs' for e, s in trained)} "
           "against the paper's 1000 epochs of 8,800" if trained else "")
        + (f"; a {args.detector}x{args.detector} detector and {args.shape}^3 volumes instead of 128"
           if (args.detector, args.shape) != (128, 128) else "")
        + (f"; at most {args.max_iters} iterations instead of 300" if args.max_iters != 300 else "")
        + ".")
    parts.append(" ".join(diff))
    return "\n\n".join(parts)
