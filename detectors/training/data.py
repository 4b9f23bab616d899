"""Training data: images cached in RAM (resized once), a weighted real/synthetic pool, batches.

Every image is decoded once and stored with its longest side equal to the training size, so
epochs cost only augmentation. A sample is a 4-image mosaic (with probability ``mosaic_p``) or
one letterboxed image, optionally with a stack of real carton faces pasted on
(:func:`augment.paste_wall`), then random scale/translate, HSV, camera effects and a horizontal
flip.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, Sequence

import cv2
import numpy as np

from detectors.datasets import DatasetError, LabelledImage
from detectors.training import augment as A

if TYPE_CHECKING:  # torch is imported where a batch is made: the rest serves without it (tests, tools)
    import torch

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class CachedImage:
    image: np.ndarray   # BGR uint8, longest side = training size
    xyxy: np.ndarray    # float32 (N,4) pixels of ``image``
    cls: np.ndarray     # int64 (N,); negative: an ignore box (see ignore_class)
    source: str         # "real" or "synth"


def ignore_class(cls: np.ndarray) -> np.ndarray:
    """Class ids of ignore boxes as they ride along with the labelled ones: ``-1 - class``
    (tomato -1, label -2, box -3), so every augmentation moves, crops and drops them alike."""
    return -1 - np.asarray(cls, np.int64)


def unannotated_classes(item: LabelledImage, num_classes: int) -> list[int]:
    """Class ids the item's source does not annotate (``LabelledImage.annotated``), in order."""
    if item.annotated is None:
        return []
    return [c for c in range(num_classes) if c not in item.annotated]


def cache_images(items: Sequence[LabelledImage], size: int, source: str,
                 with_ignore: bool = True, num_classes: int = 3) -> list[CachedImage]:
    """Decode and resize every image once. With ``with_ignore``, an item's ignore boxes are
    appended to its boxes with :func:`ignore_class` ids (the loss asks nothing of them).
    Every class the item's source does not annotate (:func:`unannotated_classes`) gets one ignore
    box over the whole image, whatever ``with_ignore`` says: such a class may be in the photo
    unlabelled (a shipping label on a parcel photo), so it must not be learnt as background."""
    out = []
    for it in items:
        img = cv2.imread(str(it.path), cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError(f"{it.path}: cannot decode image")
        xyxy, cls = np.asarray(it.xyxy, np.float32).reshape(-1, 4), np.asarray(it.class_id, np.int64)
        if with_ignore and len(it.ignore_xyxy):
            xyxy = np.concatenate([xyxy, np.asarray(it.ignore_xyxy, np.float32).reshape(-1, 4)])
            cls = np.concatenate([cls, ignore_class(it.ignore_class_id)])
        missing = unannotated_classes(it, num_classes)
        if missing:
            h, w = img.shape[:2]
            xyxy = np.concatenate([xyxy, np.tile(np.array([[0, 0, w, h]], np.float32), (len(missing), 1))])
            cls = np.concatenate([cls, ignore_class(np.array(missing))])
        im, b = A.resize_longest(img, xyxy, size)
        out.append(CachedImage(im, b, cls, source))
    return out


class TrainPool:
    """Real and synthetic cached images; an epoch is ``len(real) * real_repeat + synth_per_epoch``
    primary images; mosaic partners are drawn with the same real/synthetic mix."""

    def __init__(self, real: Sequence[CachedImage], synth: Sequence[CachedImage], size: int,
                 real_repeat: int = 1, synth_per_epoch: int = 0, aug: A.AugmentConfig = A.AugmentConfig(),
                 paste_crops: Sequence[A.Crop] = (), paste_class: int = 2, paste_p: float = 0.0):
        if not real and not synth:
            raise DatasetError("training pool is empty: no real and no synthetic images")
        self.real, self.synth = list(real), list(synth)
        self.size = size
        self.real_repeat = real_repeat
        self.synth_per_epoch = min(synth_per_epoch, len(self.synth)) if self.synth else 0
        self.aug = aug
        self.paste_crops, self.paste_class, self.paste_p = list(paste_crops), paste_class, paste_p

    def epoch_indices(self, rng: np.random.Generator) -> list[tuple[str, int]]:
        idx = [("real", i) for _ in range(self.real_repeat) for i in range(len(self.real))]
        if self.synth_per_epoch:
            idx += [("synth", int(i)) for i in rng.choice(len(self.synth), self.synth_per_epoch, replace=False)]
        order = rng.permutation(len(idx))
        return [idx[i] for i in order]

    def _get(self, key: tuple[str, int]) -> CachedImage:
        return (self.real if key[0] == "real" else self.synth)[key[1]]

    def _random_partner(self, rng: np.random.Generator) -> CachedImage:
        n_real = len(self.real) * self.real_repeat
        p_real = n_real / max(1, n_real + self.synth_per_epoch)
        if self.real and (not self.synth or rng.random() < p_real):
            return self.real[int(rng.integers(len(self.real)))]
        return self.synth[int(rng.integers(len(self.synth)))]

    def sample(self, key: tuple[str, int], rng: np.random.Generator, mosaic: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One augmented ``size x size`` BGR image with its boxes and classes."""
        s, cfg = self.size, self.aug
        first = self._get(key)
        if mosaic:
            parts = [first] + [self._random_partner(rng) for _ in range(3)]
            img, b, c = A.mosaic4([p.image for p in parts], [p.xyxy for p in parts], [p.cls for p in parts], s, rng)
        else:
            img, r, (px, py) = A.letterbox(first.image, (s, s))
            b = first.xyxy * r + np.array([px, py, px, py], np.float32)
            c = first.cls
        if self.paste_crops and rng.random() < self.paste_p:
            img, b, c = A.paste_wall(img, b, c, self.paste_crops, self.paste_class, rng)
        img, b, c = A.random_affine(img, b, c, s, cfg, rng)
        img = A.augment_hsv(img, cfg, rng)
        img = A.camera_effects(img, cfg.camera_p, rng)
        if rng.random() < cfg.fliplr:
            img, b = A.fliplr(img, b)
        return img, b, c


def paste_crops_of(images: Sequence[CachedImage], class_id: int, min_side_px: float = 16.0) -> list[A.Crop]:
    """Every labelled ``class_id`` face of the cached images (each image once, however often it
    is listed) that :func:`augment.object_crops` takes, with the ignore regions it carries, for
    :func:`augment.paste_wall`."""
    seen, out = set(), []
    for im in images:
        if id(im) in seen:
            continue
        seen.add(id(im))
        out += A.object_crops(im.image, im.xyxy, im.cls, class_id, min_side_px)
    return out


def to_tensor_batch(samples: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[torch.Tensor, torch.Tensor]:
    """BGR uint8 images -> float RGB 0..1 ``[B,3,H,W]``; targets ``[T,6]`` (img, cls, x1, y1, x2, y2)."""
    import torch

    imgs = np.stack([s[0][:, :, ::-1] for s in samples]).transpose(0, 3, 1, 2)
    x = torch.from_numpy(np.ascontiguousarray(imgs)).float().div_(255.0)
    rows = [np.concatenate([np.full((len(c), 1), i, np.float32), c[:, None].astype(np.float32), b], 1)
            for i, (_, b, c) in enumerate(samples) if len(c)]
    t = torch.from_numpy(np.concatenate(rows)) if rows else torch.zeros(0, 6)
    return x, t


def iterate_batches(pool: TrainPool, batch_size: int, rng: np.random.Generator, mosaic: bool) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """One epoch of batches (the last partial batch is dropped when it has fewer than 2 images)."""
    keys = pool.epoch_indices(rng)
    for start in range(0, len(keys), batch_size):
        chunk = keys[start:start + batch_size]
        if len(chunk) < 2:
            break
        yield to_tensor_batch([pool.sample(k, rng, mosaic) for k in chunk])


def read_sizes_file(folder: Path) -> dict[str, tuple[int, int]] | None:
    p = Path(folder) / "sizes.txt"
    if not p.is_file():
        return None
    out = {}
    for line in p.read_text().splitlines():
        stem, w, h = line.split()
        out[stem] = (int(w), int(h))
    return out
