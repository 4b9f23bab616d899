"""Torch-free loaders for labelled detection folders.

Two layouts are read:

- **Pascal VOC**: ``DIR/images/*.jpg`` (or .png, .jpeg, .bmp) and ``DIR/annotations/*.xml``
  with ``<object><name>..</name><bndbox><xmin>..`` in pixels.
- **YOLO txt**: ``DIR/images/*`` and ``DIR/labels/*.txt``; one line per object,
  ``class_id xc yc w h`` normalised to the image size (0..1).

Both return a list of :class:`LabelledImage` ``(path, xyxy, class_id)``: ``xyxy`` float32 (N, 4)
in pixels of the original image, ``class_id`` int64 (N,). Malformed files raise
:class:`DatasetError` naming the file and the element or line at fault.
"""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Optional, Sequence, Union

import numpy as np

from edge.errors import EdgeError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
PathLike = Union[str, Path]


class DatasetError(EdgeError):
    """A data set folder or label file is missing or malformed."""

    exit_code = 2


@dataclass(frozen=True, eq=False)
class LabelledImage:
    """One image and its boxes: ``xyxy`` float32 (N,4) pixels, ``class_id`` int64 (N,).
    ``ignore_xyxy`` / ``ignore_class_id``: objects present but not labelled (a YOLO folder's
    ``ignore/*.txt``, written for simulator images: barely seen or tiny objects), which an
    evaluation counts neither as missed nor, when detected, as false positives.
    ``annotated``: the class ids the image's source annotates (a folder's ``sources.json``);
    ``None``: every class. A class the source does not annotate may be in the image unlabelled,
    so training asks nothing of it there and evaluation ignores its detections there.
    ``source``: the ``sources.json`` prefix the image's file name starts with ("" without one)."""

    path: Path
    xyxy: np.ndarray
    class_id: np.ndarray
    ignore_xyxy: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float32))
    ignore_class_id: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    annotated: Optional[frozenset] = None
    source: str = ""

    def __iter__(self):
        return iter((self.path, self.xyxy, self.class_id))

    def __len__(self) -> int:
        return 3


def _image_files(images_dir: Path) -> list[Path]:
    if not images_dir.is_dir():
        raise DatasetError(f"{images_dir}: images folder not found")
    files = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise DatasetError(f"{images_dir}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
    return files


def _paired_files(folder: PathLike, sub: str, suffix: str, layout: str) -> list[tuple[Path, Path]]:
    """(image, label file) pairs by file stem; the label file may not exist."""
    folder = Path(folder)
    if not (folder / sub).is_dir():
        raise DatasetError(f"{folder}: no {sub}/ folder ({layout} layout expected)")
    return [(img, folder / sub / (img.stem + suffix)) for img in _image_files(folder / "images")]


def _class_lookup(class_names: Optional[Union[Sequence[str], Mapping[str, int]]]) -> Optional[dict]:
    if class_names is None:
        return None
    if isinstance(class_names, Mapping):
        return {str(k): int(v) for k, v in class_names.items()}
    return {str(name): i for i, name in enumerate(class_names)}


def _xml_number(obj: ET.Element, tag: str, where: str) -> float:
    node = obj.find(tag)
    if node is None or node.text is None or not node.text.strip():
        raise DatasetError(f"{where}: missing <{tag}>")
    try:
        return float(node.text.strip())
    except ValueError:
        raise DatasetError(f"{where}: <{tag}> is {node.text.strip()!r}, not a number") from None


def read_voc_xml(
    xml_path: PathLike,
    class_names: Optional[Union[Sequence[str], Mapping[str, int]]] = None,
    image_size_wh: Optional[tuple[int, int]] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Parse one VOC annotation file into ``(xyxy float32 (N,4), class_id int64 (N,))``.

    ``class_names`` maps names to ids (a sequence: index = id); ``None`` accepts any name as id 0
    only when all names are equal, otherwise it is required. Unknown names are errors. Boxes are
    checked against ``image_size_wh`` (or the file's ``<size>``) with a 1-pixel tolerance and
    clipped to the image.
    """
    xml_path = Path(xml_path)
    try:
        root = ET.parse(xml_path).getroot()
    except ET.ParseError as exc:
        raise DatasetError(f"{xml_path}: not valid XML ({exc})") from exc
    except OSError as exc:
        raise DatasetError(f"{xml_path}: cannot read ({exc})") from exc
    lookup = _class_lookup(class_names)
    size_wh = image_size_wh
    size = root.find("size")
    if size_wh is None and size is not None:
        w = _xml_number(size, "width", f"{xml_path}: <size>")
        h = _xml_number(size, "height", f"{xml_path}: <size>")
        size_wh = (int(w), int(h)) if w > 0 and h > 0 else None
    boxes, ids, seen_names = [], [], set()
    for k, obj in enumerate(root.findall("object")):
        where = f"{xml_path}: <object> #{k + 1}"
        name_node = obj.find("name")
        if name_node is None or not (name_node.text or "").strip():
            raise DatasetError(f"{where}: missing <name>")
        name = name_node.text.strip()
        if lookup is None:
            seen_names.add(name)
            if len(seen_names) > 1:
                raise DatasetError(
                    f"{where}: several class names ({sorted(seen_names)}); pass class_names")
            cid = 0
        elif name not in lookup:
            raise DatasetError(f"{where}: class {name!r} is not one of {sorted(lookup)}")
        else:
            cid = lookup[name]
        bnd = obj.find("bndbox")
        if bnd is None:
            raise DatasetError(f"{where} ({name}): missing <bndbox>")
        x1, y1, x2, y2 = (_xml_number(bnd, t, f"{where} <bndbox>")
                          for t in ("xmin", "ymin", "xmax", "ymax"))
        if not (x2 > x1 and y2 > y1):
            raise DatasetError(f"{where} <bndbox>: empty box xmin={x1} ymin={y1} xmax={x2} ymax={y2}")
        if size_wh is not None:
            w, h = size_wh
            if x1 < -1 or y1 < -1 or x2 > w + 1 or y2 > h + 1:
                raise DatasetError(
                    f"{where} <bndbox>: ({x1}, {y1}, {x2}, {y2}) is outside the {w}x{h} image")
            x1, x2 = max(x1, 0.0), min(x2, float(w))
            y1, y2 = max(y1, 0.0), min(y2, float(h))
        boxes.append((x1, y1, x2, y2))
        ids.append(cid)
    return (np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(ids, np.int64))


def load_voc_folder(
    folder: PathLike,
    class_names: Optional[Union[Sequence[str], Mapping[str, int]]] = None,
) -> list[LabelledImage]:
    """Read ``folder/images`` + ``folder/annotations/*.xml`` (matched by file stem).

    An image without an XML file is an error (a VOC folder must annotate every image; an image
    with no objects has an XML without ``<object>``).
    """
    out = []
    for img, xml_path in _paired_files(folder, "annotations", ".xml", "Pascal VOC"):
        if not xml_path.is_file():
            raise DatasetError(f"{img}: no annotation file {xml_path}")
        xyxy, cls = read_voc_xml(xml_path, class_names)
        out.append(LabelledImage(img, xyxy, cls))
    return out


def read_yolo_txt(
    txt_path: PathLike, image_size_wh: tuple[int, int], num_classes: Optional[int] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Parse one YOLO label file (``cls xc yc w h`` normalised) into pixel ``xyxy`` and ids."""
    txt_path = Path(txt_path)
    w_px, h_px = image_size_wh
    boxes, ids = [], []
    try:
        lines = txt_path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{txt_path}: cannot read ({exc})") from exc
    for n, line in enumerate(lines, start=1):
        parts = line.split()
        if not parts:
            continue
        where = f"{txt_path}:{n}"
        if len(parts) != 5:
            raise DatasetError(f"{where}: expected 5 fields 'class xc yc w h', got {len(parts)}: {line!r}")
        try:
            cid = int(parts[0])
        except ValueError:
            raise DatasetError(f"{where}: class id {parts[0]!r} is not an integer") from None
        try:
            xc, yc, bw, bh = (float(v) for v in parts[1:])
        except ValueError:
            raise DatasetError(f"{where}: box values {parts[1:]} are not all numbers") from None
        if cid < 0 or (num_classes is not None and cid >= num_classes):
            raise DatasetError(f"{where}: class id {cid} outside 0..{(num_classes or 1) - 1}")
        if not all(np.isfinite((xc, yc, bw, bh))) or bw <= 0 or bh <= 0:
            raise DatasetError(f"{where}: box w/h must be > 0 and finite, got {parts[1:]}")
        if min(xc - bw / 2, yc - bh / 2) < -0.01 or max(xc + bw / 2, yc + bh / 2) > 1.01:
            raise DatasetError(f"{where}: box {parts[1:]} is outside 0..1 (coordinates are normalised)")
        x1 = max(xc - bw / 2, 0.0) * w_px
        y1 = max(yc - bh / 2, 0.0) * h_px
        x2 = min(xc + bw / 2, 1.0) * w_px
        y2 = min(yc + bh / 2, 1.0) * h_px
        boxes.append((x1, y1, x2, y2))
        ids.append(cid)
    return (np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(ids, np.int64))


def _image_size_wh(path: Path) -> tuple[int, int]:
    import cv2  # local: keeps this module importable for XML-only use

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{path}: cannot decode image")
    return int(img.shape[1]), int(img.shape[0])


SOURCES_FILE = "sources.json"
DEFAULT_CLASS_NAMES = ("tomato", "label", "box")


def read_sources_json(
    path: PathLike, class_names: Optional[Sequence[str]] = None,
) -> dict[str, frozenset]:
    """Read a ``sources.json``: ``{file-name prefix: [class names the source annotates]}`` ->
    ``{prefix: frozenset of class ids}`` (ids by position in ``class_names``, default
    tomato, label, box). Errors name the file and the entry."""
    import json

    path = Path(path)
    names = list(class_names) if class_names is not None else list(DEFAULT_CLASS_NAMES)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise DatasetError(f"{path}: cannot read as JSON ({str(exc)[:200]})") from None
    if not isinstance(raw, dict):
        raise DatasetError(f"{path}: expected an object {{prefix: [class names]}}")
    if not raw:
        raise DatasetError(f"{path}: no prefixes; expected {{prefix: [class names]}}")
    out = {}
    for prefix, classes in raw.items():
        where = f"{path}: {prefix!r}"
        if not prefix:
            raise DatasetError(f"{where}: an empty prefix would match every image")
        if not isinstance(classes, list) or not all(isinstance(c, str) for c in classes):
            raise DatasetError(f"{where}: expected a list of class names, got {str(classes)[:100]}")
        if not classes:
            raise DatasetError(f"{where}: lists no classes (a source annotates at least one)")
        unknown = [c for c in classes if c not in names]
        if unknown:
            raise DatasetError(f"{where}: class {unknown[0]!r} is not one of {names}")
        out[prefix] = frozenset(names.index(c) for c in classes)
    return out


def source_of(stem: str, sources: Mapping[str, frozenset]) -> Optional[str]:
    """The longest ``sources`` prefix ``stem`` starts with (None: no match): with ``b`` and
    ``bc_`` both listed, ``bc_1`` is ``bc_``'s."""
    hits = [p for p in sources if stem.startswith(p)]
    return max(hits, key=len) if hits else None


def load_yolo_folder(
    folder: PathLike, num_classes: Optional[int] = None, image_sizes_wh: Optional[Mapping[str, tuple[int, int]]] = None,
    class_names: Optional[Sequence[str]] = None,
) -> list[LabelledImage]:
    """Read ``folder/images`` + ``folder/labels/*.txt``; a missing txt means no objects (the
    YOLO convention for background images), and how many images have none is logged as a
    warning, naming the first (a label folder written under other names than its images' would
    otherwise evaluate as a data set without objects).
    When ``folder/ignore/`` exists, its ``*.txt`` (same format; missing: none) are the images'
    ignore boxes. When ``folder/sources.json`` exists (:func:`read_sources_json`), every image
    gets the classes its source annotates (``annotated``; an image whose name matches no prefix
    is an error) and a label of a class its source does not annotate is an error too.

    Image sizes are read from the images (or given per file stem in ``image_sizes_wh``).
    """
    out, problems = [], []
    folder = Path(folder)
    ignore_dir = folder / "ignore"
    ignore_dir = ignore_dir if ignore_dir.is_dir() else None
    sources = read_sources_json(folder / SOURCES_FILE, class_names) if (folder / SOURCES_FILE).exists() else None
    unlabelled = []
    for img, txt in _paired_files(folder, "labels", ".txt", "YOLO txt"):
        if not txt.is_file():
            unlabelled.append(txt)
        try:
            out.append(_yolo_image(folder, img, txt, ignore_dir, sources, num_classes, image_sizes_wh, class_names))
        except DatasetError as exc:  # every bad file of the folder in one report, not one a run
            problems.append(str(exc))
    if problems:
        more = len(problems) - _MAX_PROBLEMS
        raise DatasetError("\n".join(problems[:_MAX_PROBLEMS]) + (f"\n... and {more} more" if more > 0 else ""))
    if unlabelled and len(unlabelled) == len(out):
        log.warning("%s: none of its %d images has a label file (%s missing, for one): all are read as images "
                    "without objects", folder, len(out), unlabelled[0])
    elif unlabelled:
        log.warning("%s: %d of %d images have no label file (%s missing, for one), read as images without "
                    "objects", folder, len(unlabelled), len(out), unlabelled[0])
    return out


_MAX_PROBLEMS = 20  # bad label files listed at most in one report


def _yolo_image(folder: Path, img: Path, txt: Path, ignore_dir: Optional[Path], sources, num_classes,
                image_sizes_wh, class_names: Optional[Sequence[str]] = None) -> LabelledImage:
    """One image of :func:`load_yolo_folder` with its labels, ignore boxes and source."""
    annotated, source = None, ""
    if sources is not None:
        source = source_of(img.stem, sources)
        if source is None:
            raise DatasetError(f"{img}: its name starts with none of the prefixes in "
                               f"{folder / SOURCES_FILE} ({', '.join(sorted(sources))})")
        annotated = sources[source]
    ign_txt = ignore_dir / f"{img.stem}.txt" if ignore_dir is not None else None
    has_ignore = ign_txt is not None and ign_txt.is_file()
    if not txt.is_file() and not has_ignore:
        return LabelledImage(img, np.zeros((0, 4), np.float32), np.zeros(0, np.int64),
                             annotated=annotated, source=source)
    size = image_sizes_wh[img.stem] if image_sizes_wh and img.stem in image_sizes_wh else _image_size_wh(img)
    empty = (np.zeros((0, 4), np.float32), np.zeros(0, np.int64))
    boxes = read_yolo_txt(txt, size, num_classes) if txt.is_file() else empty
    ignored = read_yolo_txt(ign_txt, size, num_classes) if has_ignore else empty
    if annotated is not None:
        stray = sorted(set(boxes[1].tolist()) - annotated)
        if stray:
            raise DatasetError(f"{txt}: class id {stray[0]} is not one that source {source!r} annotates in "
                               f"{folder / SOURCES_FILE}{_named(stray[0], annotated, class_names)}")
    return LabelledImage(img, *boxes, *ignored, annotated=annotated, source=source)


def _named(class_id: int, annotated, class_names: Optional[Sequence[str]]) -> str:
    """What the stray class id of a label file stands for: the ids must follow the class order the
    folder is read with (a model's, for evaluation), not another data set's."""
    names = list(class_names if class_names is not None else DEFAULT_CLASS_NAMES)
    if not 0 <= class_id < len(names):
        return ""
    wanted = ", ".join(f"{names[i]!r} ({i})" for i in sorted(annotated) if i < len(names))
    return (f": in the class order {', '.join(names)} it is {names[class_id]!r}, and the source annotates "
            f"{wanted}; the label files' class ids must follow that order")


def load_folder(
    folder: PathLike, class_names: Optional[Sequence[str]] = None,
) -> list[LabelledImage]:
    """Detect the layout (``annotations/`` = VOC, ``labels/`` = YOLO) and load the folder."""
    folder = Path(folder)
    if (folder / "annotations").is_dir():
        return load_voc_folder(folder, class_names)
    if (folder / "labels").is_dir():
        return load_yolo_folder(folder, len(class_names) if class_names is not None else None,
                                class_names=class_names)
    raise DatasetError(f"{folder}: neither annotations/ (VOC) nor labels/ (YOLO) found")


def write_yolo_txt(txt_path: PathLike, xyxy: np.ndarray, class_id: np.ndarray, image_size_wh: tuple[int, int]) -> None:
    """Write boxes in YOLO txt format (normalised ``cls xc yc w h``)."""
    w_px, h_px = image_size_wh
    lines = []
    for (x1, y1, x2, y2), c in zip(np.asarray(xyxy, np.float64), np.asarray(class_id)):
        lines.append(f"{int(c)} {(x1 + x2) / 2 / w_px:.6f} {(y1 + y2) / 2 / h_px:.6f} "
                     f"{(x2 - x1) / w_px:.6f} {(y2 - y1) / h_px:.6f}")
    Path(txt_path).write_text("".join(line + "\n" for line in lines))
