"""Ground truth of a rendered view, computed analytically (``edge.types.TruthObject``).

``box_xyxy`` is the tight box of the object's full outline (the tangent-cone silhouette circle of
a sphere, the edges of a plate or a cuboid) projected through the distortion, clipped to the
image; ``visible_fraction`` comes from the raster (own silhouette pixels that are not hidden by
nearer surfaces); ``in_frame_fraction`` is the share of the projected outline's convex hull
inside the image; ``seen_box_xyxy`` (what detectors are trained on and scored against) is
``box_xyxy`` cut back, on each side hidden by a nearer object or the image border, to the
object's pixels in the raster. Which objects are labels and which are ignore boxes is
``edge.types.truth_to_gt``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import cv2
import numpy as np

from edge.camera_model import CameraModel, MountPose
from edge.types import TruthObject
from sim.primitives import Plate, Prim, Sphere, front_face
from sim.rays import project_outline

CLASS_IDS: dict[str, int] = {"tomato": 0, "label": 1, "box": 2}


@dataclass
class SceneObject:
    """An object with ground truth: its class, shape, and the primitive whose geometry it is
    (sphere, plate, cuboid)."""

    class_name: str
    shape: str
    prim: Prim
    on_floor: bool = False


def _clip_box(uv: np.ndarray, size_wh: tuple[int, int]) -> Optional[tuple[float, float, float, float]]:
    w, h = size_wh
    x1, y1 = np.min(uv, axis=0)
    x2, y2 = np.max(uv, axis=0)
    x1, x2 = max(x1, -0.5), min(x2, w - 0.5)
    y1, y2 = max(y1, -0.5), min(y2, h - 0.5)
    if x2 <= x1 or y2 <= y1:
        return None
    return (float(x1), float(y1), float(x2), float(y2))


_SEEN_BOX_SLACK_PX = 0.25


def _seen_box(box: tuple[float, float, float, float], ids: np.ndarray,
              k: int) -> Optional[tuple[float, float, float, float]]:
    """Tight box of the part of object ``k`` that is seen: its pixels in the id raster ``ids``
    (HxW), with the analytic ``box`` (full outline, clipped) kept on every side the object's own
    outline bounds. Pixel centres sample the scene, so an outline edge lies within one pixel
    beyond the outermost pixel it covers: a side of ``box`` no more than 1 px (plus
    ``_SEEN_BOX_SLACK_PX`` for a pixel centre that the sampled outline and the ray tracer place
    on different sides of the edge) beyond the seen pixels is that edge (exact); a side further
    out is hidden there (by a nearer object or the border), and the seen part ends half way to
    the next pixel (+-0.5 px). ``None`` when no pixel is seen."""
    h, w = ids.shape
    x0, y0 = max(0, int(math.floor(box[0] + 0.5))), max(0, int(math.floor(box[1] + 0.5)))
    x1, y1 = min(w, int(math.ceil(box[2] + 0.5))), min(h, int(math.ceil(box[3] + 0.5)))
    if x1 <= x0 or y1 <= y0:
        return None
    mine = ids[y0:y1, x0:x1] == k
    cols = np.flatnonzero(mine.any(axis=0))
    if cols.size == 0:
        return None
    rows = np.flatnonzero(mine.any(axis=1))
    lo_x, hi_x = x0 + cols[0], x0 + cols[-1]
    lo_y, hi_y = y0 + rows[0], y0 + rows[-1]
    tol = 1.0 + _SEEN_BOX_SLACK_PX
    bx1 = box[0] if box[0] >= lo_x - tol else lo_x - 0.5
    by1 = box[1] if box[1] >= lo_y - tol else lo_y - 0.5
    bx2 = box[2] if box[2] <= hi_x + tol else hi_x + 0.5
    by2 = box[3] if box[3] <= hi_y + tol else hi_y + 0.5
    return (float(bx1), float(by1), float(bx2), float(by2))


def _in_frame_fraction(uv: np.ndarray, size_wh: tuple[int, int]) -> float:
    """Share of the convex hull of projected outline points ``uv`` (N, 2) inside the image
    (pixel edges at -0.5 and size - 0.5); 1.0 for a degenerate hull inside it."""
    w, h = size_wh
    hull = cv2.convexHull(np.ascontiguousarray(uv, dtype=np.float32))
    area = float(cv2.contourArea(hull))
    if area <= 1e-9:
        return 1.0 if (uv.min(axis=0) >= -0.5).all() and (uv.max(axis=0) <= (w - 0.5, h - 0.5)).all() else 0.0
    frame = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], np.float32)
    inside, _ = cv2.intersectConvexConvex(hull, frame)
    return float(min(1.0, max(0.0, inside / area)))


def view_truths(objects: Sequence[SceneObject], mount: MountPose, R_cw: np.ndarray, t_cw: np.ndarray,
                camera: CameraModel, origin: np.ndarray, ids: np.ndarray, own: dict,
                near: set) -> tuple[TruthObject, ...]:
    """Ground truth of the ``objects`` seen by ``camera`` at ``origin`` (render frame), the world
    moved into the camera frame by ``(R_cw, t_cw)``: ``ids`` is the raster's object id per pixel,
    ``own`` each object's own silhouette pixel count, ``near`` the objects whose sparse outline
    reaches the image (the others are out of view)."""
    o = origin
    shown = np.bincount(ids[ids >= 0].ravel(), minlength=len(objects))
    n_floor = R_cw @ np.array([0, 0, 1.0])
    pending = []  # (object index, centre, size, normal, outline points relative to o)
    for k, ob in enumerate(objects):
        if k not in near:
            continue  # its outline (with a margin) misses the image
        prim = ob.prim.transformed(R_cw, t_cw)
        if isinstance(prim, Sphere):
            pts = prim.outline(o, 180)
            centre, size, normal = prim.c, (2 * prim.r,) * 3, None
        elif isinstance(prim, Plate):
            pts = prim.outline(o, 32)
            centre, size = prim.c, (2 * prim.half_w, 2 * prim.half_h, 0.0)
            nrm = prim.normal
            normal = tuple(float(v) for v in (nrm if nrm @ (prim.c - o) < 0 else -nrm))
        else:
            pts = prim.outline(o, 24)
            centre, normal, size = front_face(prim, o)
        if len(pts) == 0:
            continue
        rel = pts - o
        if np.all(rel[:, 2] <= 1e-6):
            continue
        pending.append((k, centre, size, normal, rel))
    if not pending:
        return ()
    uv_all = project_outline(camera, np.concatenate([p[4] for p in pending]))
    splits = np.cumsum([len(p[4]) for p in pending])[:-1]
    out = []
    for (k, centre, size, normal, _), uv in zip(pending, np.split(uv_all, splits)):
        box = _clip_box(uv, camera.image_size_wh)
        if box is None:
            continue
        in_frame = _in_frame_fraction(uv, camera.image_size_wh)
        seen_box = _seen_box(box, ids, k)
        ob = objects[k]
        contact = None
        if ob.on_floor:
            # floor point straight below the reference point (along the floor normal)
            h_above = float(n_floor @ (centre - t_cw))  # n·p - n·t_cw = height above floor
            contact = tuple(float(v) for v in (centre - n_floor * h_above - o))
        n_own = own.get(k, 0)
        vis = float(shown[k]) / n_own if n_own else 0.0
        out.append(TruthObject(
            class_name=ob.class_name, class_id=CLASS_IDS[ob.class_name], shape=ob.shape,
            size_m=tuple(float(s) for s in size),
            centre_cam_m=tuple(float(v) for v in centre - o),
            centre_robot_m=tuple(float(v) for v in mount.cam_to_robot(centre)),
            box_xyxy=box, visible_fraction=min(1.0, vis), contact_cam_m=contact,
            normal_cam=normal, in_frame_fraction=in_frame, seen_box_xyxy=seen_box, object_id=k,
        ))
    return tuple(out)
