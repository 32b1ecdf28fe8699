"""Make docs/xray_realism.png: DRRs beside simulated X-rays at each realism level, same poses.

Rows: the real CT (TotalSegmentator example) and phantom subject 0, two poses each. Columns: the DRR
that registration renders (bone-only volume, :func:`warpdrr.render`), then :func:`warpdrr.simulate_xray`
at ``REALISM_LEVELS`` "clean", "noisy" and "full", then one draw of :func:`warpdrr.simulate.sample_realism`
(what the initializer trains on). The X-rays see the whole CT (its HU); the DRR its bone mask.

Run from the project root:  python docs/make_xray_figure.py  (about a minute on one core).
The real CT is read from ../shared/data/pelvis-ct/ (see its README); without it its rows are left out.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from scipy import ndimage

import warpdrr
from warpdrr.io import TOTALSEGMENTATOR_PELVIS, read_image
from warpdrr.outputs import atomic_write, check_output
from warpdrr.simulate import REALISM_LEVELS, sample_realism

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "pelvis-ct"
OUT = ROOT / "docs" / "xray_realism.png"
POSES = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [12.0, -20.0, 6.0, 10.0, -15.0, 20.0]])


def hu_on_grid(ct_path: Path, world_from_volume: np.ndarray, volume: warpdrr.Volume) -> torch.Tensor:
    """The CT's HU resampled (trilinear, air beyond the scan) onto ``volume``'s grid, whose voxel
    frame ``world_from_volume`` maps to RAS mm: a local stand-in until load_ct keeps HU itself."""
    hu, affine = read_image(ct_path)
    d, h, w = volume.shape
    s0, s1, s2 = volume.spacing
    k, i, j = np.meshgrid(np.arange(d), np.arange(h), np.arange(w), indexing="ij")
    xyz = np.stack([(j - (w - 1) / 2) * s2, (i - (h - 1) / 2) * s1, (k - (d - 1) / 2) * s0, np.ones_like(k, float)])
    index = np.linalg.inv(affine) @ world_from_volume @ xyz.reshape(4, -1)
    values = ndimage.map_coordinates(hu.astype(np.float32), index[:3], order=1, mode="constant", cval=-1000.0)
    return torch.from_numpy(values.reshape(d, h, w).astype(np.float32))


def cases() -> list[tuple[str, warpdrr.Volume, warpdrr.Volume]]:
    """(name, bone-only volume for the DRR, volume with the whole CT's HU for the X-rays)."""
    out = []
    ct = DATA / "example_ct.nii.gz"
    if ct.exists():
        bone, world = warpdrr.load_ct(
            ct, labels=DATA / "example_seg_fast_force_split.nii.gz", keep=TOTALSEGMENTATOR_PELVIS, return_affine=True
        )
        whole = warpdrr.Volume(bone.values, bone.spacing, hu=hu_on_grid(ct, world, bone))
        out.append(("real CT", bone, whole))
    out.append(("phantom 0", warpdrr.pelvis_phantom(0), warpdrr.pelvis_phantom(0, soft_tissue=True)))
    return out


def main() -> None:
    check_output(OUT, suffixes=(".png",), overwrite=True, what="figure")
    geometry = warpdrr.Geometry.paper()
    rows = cases()
    columns = ["DRR (bone mask)"] + [f'"{name}"' for name in REALISM_LEVELS] + ["sample_realism draw"]
    n_rows = len(rows) * len(POSES)
    fig, axes = plt.subplots(n_rows, len(columns), figsize=(2.5 * len(columns), 2.6 * n_rows), squeeze=False)
    draw = sample_realism(len(POSES), torch.Generator().manual_seed(3))
    for r0, (name, bone, whole) in enumerate(rows):
        images = [warpdrr.render(bone, POSES, geometry)]
        images += [warpdrr.simulate_xray(whole, POSES, geometry, seed=0, **opts) for opts in REALISM_LEVELS.values()]
        images.append(warpdrr.simulate_xray(whole, POSES, geometry, seed=0, **draw))
        for p in range(len(POSES)):
            row = r0 * len(POSES) + p
            for c, stack in enumerate(images):
                image = stack[p].numpy()
                ax = axes[row, c]
                low, high = np.percentile(image, [0.5, 99.5])
                ax.imshow(image, cmap="gray", vmin=low, vmax=high)
                ax.set_xticks([]), ax.set_yticks([])
                if row == 0:
                    ax.set_title(columns[c], fontsize=9)
                if c == 0:
                    pose = ", ".join(f"{v:g}" for v in POSES[p].tolist())
                    ax.set_ylabel(f"{name}\npose ({pose})", fontsize=8)
    fig.suptitle(
        "warpdrr.simulate_xray against the DRR, Geometry.paper(); each panel windowed to its 0.5-99.5 % range",
        fontsize=10,
    )
    fig.tight_layout()
    atomic_write(OUT, lambda tmp: fig.savefig(tmp, dpi=80, format="png"), overwrite=True)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
