"""Make docs/drr_gallery.png: DRRs of four phantom subjects and the real CT at three poses.

Public API only. Run from the project root:  python docs/make_gallery.py  (about a minute on one core).
The real CT is read from ../shared/data/pelvis-ct/ (see its README); without it the row is left out.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

import warpdrr

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "pelvis-ct"
POSES = torch.tensor([[0.0, 0, 0, 0, 0, 0], [15.0, -20.0, 0, 0, 0, 0], [-10.0, 25.0, 10.0, 0, 0, 0]])
SUBJECTS = (0, 7, 20, 23)


def main() -> None:
    geometry = warpdrr.Geometry.paper()
    rows = [(f"phantom subject {s}", warpdrr.pelvis_phantom(s)) for s in SUBJECTS]
    ct = DATA / "example_ct.nii.gz"
    if ct.exists():
        volume = warpdrr.load_ct(ct, labels=DATA / "example_seg_fast_force_split.nii.gz",
                                 keep=(25, 26, 27, 75, 76, 77, 78))
        rows.append(("real CT (TotalSegmentator example), bone mask", volume))
    fig, axes = plt.subplots(len(POSES), len(rows), figsize=(3.2 * len(rows), 3.4 * len(POSES)), squeeze=False)
    for c, (name, volume) in enumerate(rows):
        images = warpdrr.render(volume, POSES, geometry)
        for r, image in enumerate(images):
            ax = axes[r, c]
            ax.imshow(image.numpy(), cmap="gray", vmin=0)
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(name, fontsize=9)
            if c == 0:
                rx, ry, rz = POSES[r, :3].tolist()
                ax.set_ylabel(f"rx {rx:g}, ry {ry:g}, rz {rz:g} deg", fontsize=9)
    fig.suptitle("warpdrr DRRs, Geometry.paper() (128 x 128, 2.176 mm pixels, sdd 1020, sid 800 mm); "
                 "patient's right on the image's left", fontsize=10)
    fig.tight_layout()
    out = ROOT / "docs" / "drr_gallery.png"
    fig.savefig(out, dpi=80)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
