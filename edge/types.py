"""The nouns every stage shares: Frame, Detections, RangeResult, Target, TruthObject.

Conventions: pixel boxes are ``xyxy`` (x1, y1, x2, y2) in the original image, in the
pixel-centre convention of :mod:`edge.camera_model` (integer coordinates are pixel centres, so
pixel i spans [i - 0.5, i + 0.5] and a whole W-pixel row spans [-0.5, W - 0.5]); the camera frame
is OpenCV's (x right, y down, z forward); the robot frame is ROS REP-103 (x forward, y left,
z up). SI units everywhere. Unknown is ``None`` (or NaN inside arrays), never 0.

Annotation files (VOC, YOLO txt) and a detector network's input use the pixel-edge convention
instead (0 is the left edge of the first pixel; a row spans [0, W]): :func:`edges_to_centres`
and :func:`centres_to_edges` convert, at the one place each crossing happens (the detector's
letterbox mapping, the evaluator's file reader, the synthetic data writer).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Optional, Sequence

import numpy as np

#: pixel-centre coordinate = pixel-edge coordinate - this
EDGE_TO_CENTRE_PX = 0.5


def edges_to_centres(xyxy: np.ndarray) -> np.ndarray:
    """Boxes (N, 4) in the pixel-edge convention (annotation files, network input) -> the
    pixel-centre convention of Detections and the camera model (new float32 array)."""
    return np.asarray(xyxy, np.float32).reshape(-1, 4) - np.float32(EDGE_TO_CENTRE_PX)


def centres_to_edges(xyxy: np.ndarray) -> np.ndarray:
    """Inverse of :func:`edges_to_centres` (new float32 array)."""
    return np.asarray(xyxy, np.float32).reshape(-1, 4) + np.float32(EDGE_TO_CENTRE_PX)


# Target.flags bits (binary protocol v1).
FLAG_CLAMPED = 0x01  # a coordinate was clamped to int16 millimetres
FLAG_PREDICTED = 0x02  # predicted by a tracker, no detection in this frame
FLAG_METHODS_DISAGREE = 0x04  # fused methods disagreed beyond their sigmas; the most reliable kept, sigma widened


# The synthetic labelling rule (TruthObject.is_labelled): training labels and evaluation share it.
LABEL_MIN_SEEN_FRACTION: float = 0.3
LABEL_MIN_AREA_PX: float = 30.0
LABEL_MIN_SIDE_PX: float = 3.0


@dataclass(frozen=True)
class TruthObject:
    """Ground truth of one simulated object in one frame.

    ``box_xyxy`` is the tight box of the object's full projected outline (through the lens
    distortion), in pixels, ``None`` when the object is not in view. ``visible_fraction`` is the
    share of the outline's pixels in the image not hidden by nearer objects; ``in_frame_fraction``
    the share of the projected outline's area inside the image (1 unless the image border cuts
    it), so their product is the share of the object seen. ``centre_cam_m`` is the object's
    reference point (sphere centre, plate centre, centre of a cuboid's front face) in the camera
    frame; ``contact_cam_m`` the floor point below it (``None`` for objects not on the floor).
    ``shape`` is ``sphere`` (size_m = (d, d, d)), ``plate`` (a flat rectangle, size_m = (w, h, 0))
    or ``cuboid`` (size_m = (w, h, depth)); ``normal_cam`` the outward normal of a plate or a
    cuboid's front face. ``seen_box_xyxy`` is the tight box of the part of the object that is
    seen (not hidden by nearer objects, inside the image): what a detector is trained to find
    and scored against, as photos are annotated; ``None`` when no pixel of it is seen.
    ``object_id`` is the object's index in its scene (the same object in every frame of a
    sequence); ``None`` where nobody numbered it.
    """

    class_name: str
    class_id: int
    shape: str
    size_m: tuple[float, float, float]
    centre_cam_m: tuple[float, float, float]
    centre_robot_m: tuple[float, float, float]
    box_xyxy: Optional[tuple[float, float, float, float]]
    visible_fraction: float = 1.0
    contact_cam_m: Optional[tuple[float, float, float]] = None
    normal_cam: Optional[tuple[float, float, float]] = None
    in_frame_fraction: float = 1.0
    seen_box_xyxy: Optional[tuple[float, float, float, float]] = None
    object_id: Optional[int] = None

    @property
    def label_box_xyxy(self) -> Optional[tuple[float, float, float, float]]:
        """The box a detector is to find: the tight box of the part seen (``seen_box_xyxy``), as
        photos are annotated; ``box_xyxy`` where no seen box was computed."""
        return self.seen_box_xyxy if self.seen_box_xyxy is not None else self.box_xyxy

    @property
    def seen_fraction(self) -> float:
        """Share of the object seen in the image: not hidden by nearer objects, not outside it."""
        return self.visible_fraction * self.in_frame_fraction

    def is_labelled(self, min_seen_fraction: float = LABEL_MIN_SEEN_FRACTION, min_area_px: float = LABEL_MIN_AREA_PX,
                    min_side_px: float = LABEL_MIN_SIDE_PX) -> bool:
        """The synthetic labelling rule: in view, at least ``min_seen_fraction`` of it seen, and
        its (clipped) box at least ``min_area_px`` with both sides at least ``min_side_px``.
        Objects in view that fail it are "ignore" objects (neither to be found nor wrong)."""
        box = self.label_box_xyxy
        if self.box_xyxy is None or box is None:
            return False
        x1, y1, x2, y2 = box
        w, h = x2 - x1, y2 - y1
        return self.seen_fraction >= min_seen_fraction and w * h >= min_area_px and min(w, h) >= min_side_px


def truth_to_gt(
    truths: Iterable[TruthObject],
    names: Sequence[str],
    min_visible_fraction: float = LABEL_MIN_SEEN_FRACTION,
    min_area_px: float = LABEL_MIN_AREA_PX,
    min_side_px: float = LABEL_MIN_SIDE_PX,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split simulator truths into ground truth and ignore boxes.

    An object in view is ground truth when it passes :meth:`TruthObject.is_labelled` (the
    labelling rule of the synthetic training data): at least ``min_visible_fraction`` of it seen
    (``seen_fraction``: neither hidden by nearer objects nor outside the image, so a sliver of
    an object at the border is not one), its box at least ``min_area_px`` with both sides at
    least ``min_side_px``; otherwise it is an ignore box, so detecting it is neither a hit nor a
    false positive. The boxes are ``label_box_xyxy``: the tight box of the part seen, as photos
    are annotated. Objects out of view (``box_xyxy`` None) and of classes not in
    ``names`` (looked up by name) are dropped. Returns ``(gt_xyxy, gt_cls, ignore_xyxy,
    ignore_cls)``.
    """
    index = {str(n): i for i, n in enumerate(names)}
    gt, gc, ig, ic = [], [], [], []
    for t in truths:
        if t.box_xyxy is None or t.class_name not in index:
            continue
        labelled = t.is_labelled(min_visible_fraction, min_area_px, min_side_px)
        (gt if labelled else ig).append(t.label_box_xyxy)
        (gc if labelled else ic).append(index[t.class_name])
    return (np.asarray(gt, np.float32).reshape(-1, 4), np.asarray(gc, np.int64),
            np.asarray(ig, np.float32).reshape(-1, 4), np.asarray(ic, np.int64))


@dataclass(frozen=True, eq=False)
class Frame:
    """One captured frame. ``image`` is BGR uint8 HxWx3; ``right`` the right view of a stereo
    pair; ``depth_m`` float32 HxW aligned to ``image``, NaN where unknown; ``truth`` the
    simulator's ground truth (``None`` for real cameras); ``raw`` the frame as the source gave
    it when this one was made from it by the loop's preparation (a rectified stereo pair)."""

    image: np.ndarray
    t_mono_ns: int
    seq: int
    right: Optional[np.ndarray] = None
    depth_m: Optional[np.ndarray] = None
    truth: Optional[tuple[TruthObject, ...]] = None
    source: str = ""
    raw: Optional["Frame"] = None

    @property
    def shape_hw(self) -> tuple[int, int]:
        return int(self.image.shape[0]), int(self.image.shape[1])


def _as_readonly(a: np.ndarray, dtype, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.array(a, dtype=dtype, copy=True)
    if arr.ndim == 1 + len(shape_tail) and arr.shape[1:] == shape_tail:
        pass
    elif arr.size == 0:
        arr = arr.reshape((0,) + shape_tail)
    else:
        raise ValueError(
            f"Detections.{name}: expected shape (N{''.join(', ' + str(s) for s in shape_tail)}), "
            f"got {tuple(np.shape(a))}"
        )
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class Detections:
    """Parallel arrays of N detections: ``xyxy`` (N, 4) float32 pixels of the original image
    (pixel-centre convention, see the module docstring), ``confidence`` (N,) float32,
    ``class_id`` (N,) int32; ``names`` maps class_id to name."""

    xyxy: np.ndarray
    confidence: np.ndarray
    class_id: np.ndarray
    names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        xyxy = _as_readonly(self.xyxy, np.float32, (4,), "xyxy")
        conf = _as_readonly(self.confidence, np.float32, (), "confidence")
        cls = _as_readonly(self.class_id, np.int32, (), "class_id")
        n = xyxy.shape[0]
        if conf.shape[0] != n or cls.shape[0] != n:
            raise ValueError(
                f"Detections: expected {n} confidences and class ids to match xyxy (N={n}), "
                f"got {conf.shape[0]} and {cls.shape[0]}"
            )
        object.__setattr__(self, "xyxy", xyxy)
        object.__setattr__(self, "confidence", conf)
        object.__setattr__(self, "class_id", cls)
        object.__setattr__(self, "names", tuple(self.names))

    @classmethod
    def empty(cls, names: tuple[str, ...] = ()) -> "Detections":
        return cls(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int32), names)

    def __len__(self) -> int:
        return int(self.xyxy.shape[0])

    def __getitem__(self, index) -> "Detections":
        """Boolean mask, integer array or slice; always returns Detections."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        return Detections(self.xyxy[index], self.confidence[index], self.class_id[index], self.names)

    def class_name(self, i: int) -> str:
        cid = int(self.class_id[i])
        return self.names[cid] if 0 <= cid < len(self.names) else str(cid)


@dataclass(frozen=True)
class RangeResult:
    """What one ranging method says about one box: an XYZ in the camera frame with the 1-sigma
    uncertainty of its range, or ``status`` naming why it could not (``xyz_cam_m`` None).
    ``flags``: Target.flags bits the result carries to the wire (``FLAG_METHODS_DISAGREE``).
    ``sigma_frame_m`` is the part of ``sigma_m`` whose errors are new in every frame (pixel
    noise, vibration), as opposed to those that stay with an object (its size against the
    class's, the floor's slope under it), which a filter over frames cannot average away;
    ``None``: not split (all of ``sigma_m`` is taken as new in every frame)."""

    method: str
    status: str = "ok"
    xyz_cam_m: Optional[tuple[float, float, float]] = None
    sigma_m: Optional[float] = None
    flags: int = 0
    sigma_frame_m: Optional[float] = None

    @property
    def ok(self) -> bool:
        return self.status == "ok" and self.xyz_cam_m is not None

    @property
    def range_m(self) -> Optional[float]:
        if self.xyz_cam_m is None:
            return None
        return float(np.linalg.norm(self.xyz_cam_m))

    @classmethod
    def fail(cls, method: str, status: str) -> "RangeResult":
        return cls(method=method, status=status)


@dataclass(frozen=True)
class Target:
    """One ranged object, ready for the wire. ``range_m`` is measured from the camera's optical
    centre; ``sigma_m`` is its 1-sigma uncertainty (``sigma_frame_m``: its per-frame part, see
    :class:`RangeResult`). Unknown values are ``None``."""

    class_name: str
    class_id: int
    confidence: float
    box_xyxy: tuple[float, float, float, float]
    xyz_cam_m: Optional[tuple[float, float, float]] = None
    xyz_robot_m: Optional[tuple[float, float, float]] = None
    range_m: Optional[float] = None
    sigma_m: Optional[float] = None
    method: str = "none"
    status: str = "ok"
    track_id: int = 0
    flags: int = 0
    sigma_frame_m: Optional[float] = None
