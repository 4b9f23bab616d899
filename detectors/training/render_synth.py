"""Pre-render synthetic training images from the simulator to a YOLO folder (outside the repo).

    python -m detectors.training.render_synth --out $CACHE/synth --seeds 0 3000
    python -m detectors.training.render_synth --out $CACHE/synth_heldout --seeds 1000000 1000300

Seeds ``>= 1_000_000`` are reserved for held-out evaluation and never used in training.
Images are written as JPEG (quality 90) at the simulator's size, boxes as YOLO txt
(``labels/``), the objects in view that the labelling rule leaves out as YOLO txt too
(``ignore/``: evaluation neither misses nor penalises them), and image sizes in ``sizes.txt`` so
loading needs no decode. The simulator's boxes are in pixel centres (``edge.camera_model``); the
files get them in pixel edges, as every YOLO/VOC annotation (``edge.types.centres_to_edges``).
Folders rendered before that conversion (``synth_v3``, ``synth_heldout_v4``) hold boxes half a
pixel up and left of their objects.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from detectors.datasets import write_yolo_txt
from edge.types import centres_to_edges

log = logging.getLogger(__name__)

HELDOUT_SEED_START = 1_000_000


def render(out: Path, seed_from: int, seed_to: int, size_wh: tuple[int, int] = (640, 480),
           allow_heldout: bool = False) -> int:
    """Render seeds ``[seed_from, seed_to)``; existing files are kept (resumable). Returns count."""
    from sim import training_sample_with_ignore

    if not allow_heldout and seed_to > HELDOUT_SEED_START:
        raise ValueError(f"seeds >= {HELDOUT_SEED_START} are held out for evaluation; pass --heldout")
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    (out / "ignore").mkdir(parents=True, exist_ok=True)
    sizes_path = out / "sizes.txt"
    done = {}
    if sizes_path.is_file():
        for line in sizes_path.read_text().splitlines():
            stem, w, h = line.split()
            done[stem] = (int(w), int(h))
    n = 0
    with sizes_path.open("a") as sizes:
        for seed in range(seed_from, seed_to):
            stem = f"{seed:07d}"
            if (stem in done and (out / "images" / f"{stem}.jpg").is_file()
                    and (out / "ignore" / f"{stem}.txt").is_file()):
                continue
            image, xyxy, cls, ig_xyxy, ig_cls = training_sample_with_ignore(seed, size_wh=size_wh)
            h, w = image.shape[:2]
            cv2.imwrite(str(out / "images" / f"{stem}.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 90])
            write_yolo_txt(out / "labels" / f"{stem}.txt", centres_to_edges(xyxy),
                           np.asarray(cls), (w, h))
            write_yolo_txt(out / "ignore" / f"{stem}.txt", centres_to_edges(ig_xyxy),
                           np.asarray(ig_cls), (w, h))
            if stem not in done:
                sizes.write(f"{stem} {w} {h}\n")
            sizes.flush()
            n += 1
            if n % 100 == 0:
                log.info("rendered %d (seed %d)", n, seed)
    return n


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description="pre-render simulator images for training")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs=2, metavar=("FROM", "TO"), required=True)
    ap.add_argument("--heldout", action="store_true", help="allow seeds >= 1_000_000 (evaluation only)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    n = render(args.out, args.seeds[0], args.seeds[1], allow_heldout=args.heldout)
    print(f"rendered {n} images into {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
