"""Truth for the stereo tests: Middlebury scenes (real pairs, ground-truth disparity of the left
view) and boxes laid from that ground truth, deterministically.

- ``flat_boxes``: every ground-truth pixel known and visible in the right view, no disparity
  step between neighbours (a smooth surface of one object); truth = the ground truth's median.
- ``object_boxes``: a near object (a connected region of smoothly varying disparity) fills
  50-85 % of the box, the rest is background at least ``gap_px`` farther; truth = the median of
  the object's own ground-truth pixels in the box.

Occlusion (a left pixel hidden in the right view) is found by forward-warping the ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from tests.data_paths import SHARED_DATA

DATA = SHARED_DATA / "stereo" / "middlebury-2001-2006"
# scene -> (ground-truth file, scale s: true disparity = value / s)
SCENES = {"Tsukuba": ("truedisp.pgm", 16), "Venus": ("disp2.pgm", 8), "Teddy": ("disp2.png", 4), "Cones": ("disp2.png", 4)}
MAX_DISP_PX = 64


@dataclass(frozen=True, eq=False)
class Scene:
    name: str
    left: np.ndarray  # BGR
    right: np.ndarray
    gt_px: np.ndarray  # float32, NaN unknown or occluded in the right view
    step_px: float  # ground-truth quantization


def data_missing() -> Optional[str]:
    if not DATA.is_dir():
        return f"Middlebury data not found at {DATA} (the shared data folder is absent)"
    return None


def load(name: str) -> Scene:
    import cv2

    gt_file, s = SCENES[name]
    left = cv2.imread(str(DATA / name / "imL.png"), cv2.IMREAD_COLOR)
    right = cv2.imread(str(DATA / name / "imR.png"), cv2.IMREAD_COLOR)
    raw = cv2.imread(str(DATA / name / gt_file), cv2.IMREAD_UNCHANGED)
    if left is None or right is None or raw is None:
        raise FileNotFoundError(f"{DATA / name}: imL.png, imR.png or {gt_file} unreadable")
    gt = raw.astype(np.float32) / s
    gt[raw == 0] = np.nan
    gt[occluded(gt)] = np.nan
    return Scene(name, left, right, gt, 1.0 / s)


def occluded(gt: np.ndarray, tol_px: float = 0.75) -> np.ndarray:
    """Left pixels whose right-view position x - d is covered by a nearer (larger-disparity)
    left pixel, or falls outside the right image."""
    h, w = gt.shape
    occ = np.zeros((h, w), bool)
    xs = np.arange(w, dtype=np.float64)
    for y in range(h):
        d = gt[y].astype(np.float64)
        ok = np.isfinite(d)
        xr = xs - np.where(ok, d, 0)
        cover = np.full(w + 2, -np.inf)
        idx = np.clip(np.rint(xr).astype(int), -1, w)
        for dx in (-1, 0, 1):  # splat each pixel over its neighbours
            np.maximum.at(cover, np.clip(idx + dx, -1, w)[ok] + 1, d[ok])
        occ[y] = ok & ((cover[idx + 1] > d + tol_px) | (xr < 0))
    return occ


def segments(gt: np.ndarray, joint_px: float) -> np.ndarray:
    """Labels (int, -1 unknown) of 4-connected regions whose neighbours differ by <= joint_px."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    h, w = gt.shape
    idx = np.arange(h * w).reshape(h, w)
    rows, cols = [], []
    for a, b, da, db in ((idx[:, :-1], idx[:, 1:], gt[:, :-1], gt[:, 1:]), (idx[:-1], idx[1:], gt[:-1], gt[1:])):
        with np.errstate(invalid="ignore"):
            m = np.abs(da - db) <= joint_px
        rows.append(a[m])
        cols.append(b[m])
    r, c = np.concatenate(rows), np.concatenate(cols)
    g = coo_matrix((np.ones(r.size), (r, c)), shape=(h * w, h * w))
    _, lab = connected_components(g, directed=False)
    lab = lab.reshape(h, w)
    lab[~np.isfinite(gt)] = -1
    return lab


@dataclass(frozen=True)
class TruthBox:
    box_xyxy: tuple[float, float, float, float]
    truth_px: float
    fill: float  # share of the box the object covers (1 for flat boxes)


def _px(box) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = box
    return int(x0), int(y0), int(x1), int(y1)


def flat_boxes(scene: Scene, n: int, seed: int, min_x: int = MAX_DISP_PX + 8) -> list[TruthBox]:
    rng = np.random.default_rng(seed)
    h, w = scene.gt_px.shape
    gt = scene.gt_px
    out: list[TruthBox] = []
    for _ in range(4000):
        if len(out) >= n:
            break
        bw, bh = int(rng.integers(16, 61)), int(rng.integers(16, 61))
        x0 = int(rng.integers(min_x, w - bw - 4))
        y0 = int(rng.integers(4, h - bh - 4))
        g = gt[y0:y0 + bh, x0:x0 + bw]
        if not np.all(np.isfinite(g)):
            continue
        steps = max(np.max(np.abs(np.diff(g, axis=0))), np.max(np.abs(np.diff(g, axis=1))))
        if steps > max(0.5, 2 * scene.step_px) or g.max() - g.min() > 4.0:
            continue
        out.append(TruthBox((x0 - 0.5, y0 - 0.5, x0 + bw - 0.5, y0 + bh - 0.5), float(np.median(g)), 1.0))
    return out


def object_boxes(scene: Scene, n: int, seed: int, gap_px: float = 2.0, min_x: int = MAX_DISP_PX + 8) -> list[TruthBox]:
    rng = np.random.default_rng(seed)
    gt = scene.gt_px
    h, w = gt.shape
    lab = segments(gt, joint_px=max(0.6, 2.5 * scene.step_px))
    out: list[TruthBox] = []
    for _ in range(20000):
        if len(out) >= n:
            break
        bw, bh = int(rng.integers(20, 81)), int(rng.integers(20, 81))
        x0 = int(rng.integers(min_x, w - bw - 4))
        y0 = int(rng.integers(4, h - bh - 4))
        g = gt[y0:y0 + bh, x0:x0 + bw]
        L = lab[y0:y0 + bh, x0:x0 + bw]
        known = np.isfinite(g)
        if known.mean() < 0.9:
            continue
        ids, counts = np.unique(L[L >= 0], return_counts=True)
        # the object: the nearest segment holding 50-85 % of the box
        best = None
        for i, c in zip(ids, counts):
            frac = c / g.size
            if 0.5 <= frac <= 0.85:
                med = float(np.median(g[L == i]))
                if best is None or med > best[1]:
                    best = (i, med, frac)
        if best is None:
            continue
        i, med, frac = best
        rest = g[(L != i) & known]
        if rest.size < 0.1 * g.size:
            continue
        if np.mean(rest > med - gap_px) > 0.05:  # the rest must be background behind the object
            continue
        out.append(TruthBox((x0 - 0.5, y0 - 0.5, x0 + bw - 0.5, y0 + bh - 0.5), med, float(frac)))
    return out


def full_frame_sgbm(scene: Scene, block_size: int, max_disp_px: int = MAX_DISP_PX) -> np.ndarray:
    """The baseline: OpenCV SGBM (3-way) over the whole grey frame with the same block size,
    penalties, speckle filter and SGBM's own left-right check; float32 px, NaN invalid."""
    import cv2

    area = block_size * block_size
    sg = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=max_disp_px, blockSize=block_size, P1=8 * area, P2=32 * area,
        disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=60, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    gl = cv2.cvtColor(scene.left, cv2.COLOR_BGR2GRAY)
    gr = cv2.cvtColor(scene.right, cv2.COLOR_BGR2GRAY)
    raw = sg.compute(gl, gr)
    d = raw.astype(np.float32) / 16.0
    d[raw < 0] = np.nan
    return d


def box_median(disp: np.ndarray, box) -> float:
    x0, y0, x1, y1 = (int(round(v + 0.5)) for v in box)
    v = disp[y0:y1, x0:x1]
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else float("nan")
