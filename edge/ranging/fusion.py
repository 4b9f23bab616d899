"""Inverse-variance fusion of several rangers' results for the same box.

Each ok result i with range sigma s_i gets the weight w_i = 1/s_i^2; the fused point is
sum(w_i·xyz_i)/sum(w_i) and its sigma 1/sqrt(sum(w_i)) (the sigmas are treated as isotropic, and
the methods' errors as independent; a result identical to another's, method, point and sigma, as
a member's fallback to another member's method gives, counts once, and in a ``FusedRanger`` a
member's fallback to another member's method supersedes that member's result for the box). All methods report the same reference point of an object
(see each method), so their points can be averaged. Results without a sigma take part only when
no result has one. When none is ok, the status lists each method's reason. ``estimate_many``
hands all boxes of a frame to each member at once (``base.estimate_boxes``).

Before averaging, the results are checked against each other: two of them disagree when they
lie more than ``DISAGREE_SIGMAS`` combined sigmas apart (|p_i - p_j| > k·sqrt(s_i² + s_j²)); one
of them is then wrong (a box on a shelf that ``ground_plane`` ranges as if it stood on the floor,
a road that is not the flat floor, a row curve used outside the row it was fitted on) and their
mean would be wrong too. The target is not dropped: the largest group of results that agree with
each other is kept (among equally large groups the one with the smallest fused sigma: with two
methods, the more reliable one for this geometry), fused by inverse variance, and its sigma is
widened to cover the disagreement, s' = sqrt(s² + (D/2)²) with D the distance to the farthest
result left out (so that, should the left-out one be the right one, it lies at about 2 s'). The
result carries ``FLAG_METHODS_DISAGREE`` and stays ``ok``.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from edge.interfaces import Ranger
from edge.ranging.base import estimate_boxes
from edge.types import FLAG_METHODS_DISAGREE, Frame, RangeResult

METHOD = "fused"
DISAGREE_SIGMAS = 3.0
_MIN_SIGMA_M = 1e-9


def fuse_results(results: Sequence[RangeResult], method: str = METHOD) -> RangeResult:
    """One RangeResult from several: inverse-variance mean of the ok ones (module docstring)."""
    # A member that falls back to another member's method (pnp without a quad ranges by
    # known_size) repeats that member's estimate exactly: it counts once, since counting it twice
    # would halve its variance for nothing.
    ok, seen = [], set()
    for r in results:
        key = (r.method, r.xyz_cam_m, r.sigma_m)
        if r.ok and key not in seen:
            ok.append(r)
            seen.add(key)
    if not ok:
        reasons = {r.status for r in results}
        if len(reasons) == 1:
            return RangeResult.fail(method, reasons.pop())
        return RangeResult.fail(method, ",".join(f"{r.method}:{r.status}" for r in results) or "no_method")
    with_sigma = [r for r in ok if r.sigma_m is not None and np.isfinite(r.sigma_m)]
    if not with_sigma:
        xyz = np.mean([r.xyz_cam_m for r in ok], axis=0)
        return RangeResult(method, "ok", tuple(float(v) for v in xyz), None)
    pts = np.array([r.xyz_cam_m for r in with_sigma], dtype=np.float64)
    sig = np.array([max(float(r.sigma_m), _MIN_SIGMA_M) for r in with_sigma])
    frame_sig = np.array([min(float(r.sigma_frame_m), s) if r.sigma_frame_m is not None and np.isfinite(r.sigma_frame_m)
                          else s for r, s in zip(with_sigma, sig)])
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    agree = dist <= DISAGREE_SIGMAS * np.sqrt(sig[:, None] ** 2 + sig[None] ** 2)
    if agree.all():
        xyz, s = _inverse_variance(pts, sig)
        return RangeResult(method, "ok", tuple(float(v) for v in xyz), s,
                           sigma_frame_m=_frame_part(sig, frame_sig))
    keep = _best_group(agree, sig)
    xyz, s = _inverse_variance(pts[keep], sig[keep])
    left_out = np.setdiff1d(np.arange(len(pts)), keep)
    spread = float(np.max(np.linalg.norm(pts[left_out] - xyz, axis=1)))
    # The disagreement is a property of the object and its geometry, not new in every frame.
    return RangeResult(method, "ok", tuple(float(v) for v in xyz), float(np.hypot(s, spread / 2.0)),
                       flags=FLAG_METHODS_DISAGREE, sigma_frame_m=_frame_part(sig[keep], frame_sig[keep]))


def _inverse_variance(pts: np.ndarray, sig: np.ndarray) -> tuple[np.ndarray, float]:
    w = 1.0 / sig**2
    return (w[:, None] * pts).sum(axis=0) / w.sum(), float(1.0 / np.sqrt(w.sum()))


def _frame_part(sig: np.ndarray, frame_sig: np.ndarray) -> float:
    """The per-frame part of an inverse-variance mean's sigma: sqrt(sum w_i^2 f_i^2) with the
    normalised weights w_i = sigma_i^-2 / sum sigma_j^-2 and f_i each input's per-frame sigma
    (independent per-frame errors)."""
    w = 1.0 / sig**2
    w = w / w.sum()
    return float(np.sqrt(np.sum(w**2 * frame_sig**2)))


def _best_group(agree: np.ndarray, sig: np.ndarray) -> np.ndarray:
    """Indices of the largest set of results that all agree pairwise (``agree`` (n, n) bool);
    among equally large sets the one with the smallest fused sigma. n is the number of methods
    of one entry (a handful), so every subset is tried."""
    n = len(sig)
    best, best_key = np.array([int(np.argmin(sig))]), (1, -float(np.min(sig)))
    for mask in range(1, 1 << n):
        idx = np.array([i for i in range(n) if mask >> i & 1])
        if len(idx) < best_key[0] or not agree[np.ix_(idx, idx)].all():
            continue
        key = (len(idx), -float(1.0 / np.sqrt(np.sum(1.0 / sig[idx] ** 2))))
        if key > best_key:
            best, best_key = idx, key
    return best


class FusedRanger:
    """Runs several rangers on the same box and fuses their ok results by inverse variance."""

    method = METHOD

    def __init__(self, rangers: Sequence[Ranger]) -> None:
        if not rangers:
            raise ValueError("FusedRanger: needs at least one ranger")
        self.rangers = tuple(rangers)
        self._methods = tuple(getattr(r, "method", None) for r in self.rangers)

    def estimate(self, box_xyxy: np.ndarray, frame: Optional[Frame] = None) -> RangeResult:
        return fuse_results(self._superseded_out([r.estimate(box_xyxy, frame) for r in self.rangers]))

    def _superseded_out(self, results: list[RangeResult]) -> list[RangeResult]:
        """The members' results for one box without those a fallback supersedes: a member that
        fell back to another member's method (pnp without corners ranges by known_size, from the
        box, as a turned plate where the box says so) measured the same box edges by that
        method, having seen more; the other member's result is not a second measurement."""
        fell_back = {res.method for res, m in zip(results, self._methods) if res.ok and res.method != m}
        return [res for res, m in zip(results, self._methods) if not (m in fell_back and res.method == m)]

    def estimate_each(self, box_xyxy: np.ndarray, frame: Optional[Frame] = None) -> list[RangeResult]:
        """The members' own results (for logging and evaluation)."""
        return [r.estimate(box_xyxy, frame) for r in self.rangers]

    def estimate_many(self, boxes_xyxy: np.ndarray, frame: Optional[Frame] = None) -> list[RangeResult]:
        """Fused results for all boxes (N, 4) of a frame; each member ranges them all at once."""
        each = [estimate_boxes(r, boxes_xyxy, frame) for r in self.rangers]
        return [fuse_results(self._superseded_out(list(results))) for results in zip(*each)]
