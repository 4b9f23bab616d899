"""Split a real YOLO folder with ``sources.json`` into train and validation by source and
capture run, never by image, into two folders of links (outside the repo).

    python -m detectors.training.split_real --src ../shared/data/realobjects/train \
        --out $CACHE/realobjects_split

Near-identical frames of one video or camera session on both sides of a split would make the
validation figure a memory test, so an image goes to validation with its whole capture group
(:func:`capture_group`): the video or camera session its name comes from, the product a
barcode photo shows, the condition a QR benchmark photo was taken under. The held-out groups
(:data:`VAL_GROUPS`) are a whole source of parcel photos (``fyown_``: one person's phone at
doors and kerbs, day and night), two warehouse capture runs, three QR capture conditions and
about a fifth of the barcode products. Each side gets its own ``sources.json`` (a copy of the
source's), ``images/`` and ``labels/`` of symbolic links, and ``split.json`` (the groups).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
from pathlib import Path
from typing import Optional, Sequence

from detectors.datasets import SOURCES_FILE, DatasetError, _image_files, read_sources_json, source_of

# source prefix -> the capture groups held out for validation ("*": the whole source)
VAL_GROUPS: dict[str, tuple[str, ...]] = {
    "fyown_": ("*",),
    "wbox_": ("IMG_0267", "imo"),
    "boofqr_": ("curved", "glare", "perspective"),
}
# sources split by a hash of the group: this share of the groups goes to validation
HASHED_VAL_SHARE: dict[str, float] = {"off_": 0.2}


def capture_group(stem: str, prefix: str) -> str:
    """The capture run an image belongs to, from its file name after the source ``prefix``:
    ``wbox_IMG_0267_mp4-82`` -> ``IMG_0267`` (one video), ``wbox_imo-4-`` -> ``imo``,
    ``wbox_0012_20211113_124454_0222_0193`` -> ``20211113`` (one camera session),
    ``wbox_1711545695`` -> ``1711545`` (a unix time: one group per 1000 s),
    ``off_0011210009585_1`` -> ``0011210009585`` (one product), ``boofqr_curved043`` ->
    ``curved``; otherwise the name up to its first digit or the whole name."""
    rest = stem[len(prefix):]
    m = re.match(r"(IMG_\d+)_mp4", rest)
    if m:
        return m.group(1)
    m = re.match(r"(\d{7})\d{3}$", rest)  # a unix time: one group per 1000 s
    if m:
        return m.group(1)
    m = re.match(r"\d{4}_(\d{8})_", rest)
    if m:
        return m.group(1)
    m = re.match(r"(\d{8,14})_\d+$", rest)
    if m:
        return m.group(1)
    m = re.match(r"([A-Za-z_]+?)[-_]?\d", rest)
    if m and m.group(1):
        return m.group(1)
    return rest


def _hashed_share(group: str) -> float:
    return int(hashlib.sha256(group.encode()).hexdigest()[:8], 16) / 0xFFFFFFFF


def is_val(prefix: str, group: str) -> bool:
    """Whether a capture group of a source is held out for validation."""
    groups = VAL_GROUPS.get(prefix, ())
    if "*" in groups or group in groups:
        return True
    share = HASHED_VAL_SHARE.get(prefix)
    return share is not None and _hashed_share(group) < share


def split(src: Path, out: Path) -> dict[str, dict[str, int]]:
    """Write ``out/train`` and ``out/val``; returns images per side and source."""
    src = Path(src).resolve()
    sources = read_sources_json(src / SOURCES_FILE)
    counts: dict[str, dict[str, int]] = {"train": {}, "val": {}}
    groups: dict[str, set] = {"train": set(), "val": set()}
    for side in ("train", "val"):
        for sub in ("images", "labels"):
            d = out / side / sub
            d.mkdir(parents=True, exist_ok=True)
            for old in d.iterdir():
                if old.is_symlink():
                    old.unlink()
        (out / side / SOURCES_FILE).write_text((src / SOURCES_FILE).read_text())
    for img in _image_files(src / "images"):
        prefix = source_of(img.stem, sources)
        if prefix is None:
            raise DatasetError(f"{img}: its name starts with none of the prefixes in {src / SOURCES_FILE}")
        group = capture_group(img.stem, prefix)
        side = "val" if is_val(prefix, group) else "train"
        (out / side / "images" / img.name).symlink_to(img)
        label = src / "labels" / f"{img.stem}.txt"
        if label.is_file():
            (out / side / "labels" / label.name).symlink_to(label)
        counts[side][prefix] = counts[side].get(prefix, 0) + 1
        groups[side].add(f"{prefix}{group}")
    for side in ("train", "val"):
        (out / side / "split.json").write_text(json.dumps(
            {"from": str(src), "images_per_source": counts[side], "groups": sorted(groups[side])}, indent=1))
    return counts


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description="split a real YOLO folder by source and capture run")
    ap.add_argument("--src", type=Path, required=True, help="YOLO folder with sources.json")
    ap.add_argument("--out", type=Path, required=True, help="writes OUT/train and OUT/val (links)")
    args = ap.parse_args(argv)
    try:
        counts = split(args.src, args.out)
    except DatasetError as exc:
        print(f"split_real: {exc}", file=sys.stderr)
        return 2
    for side, per in counts.items():
        print(f"{side}: {sum(per.values())} images ({', '.join(f'{k} {v}' for k, v in sorted(per.items()))})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
