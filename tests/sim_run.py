"""A config for the `edge run` end-to-end tests: the packaged default with the simulator as the
source, its calibration, a given model and a link URL, written to a YAML file."""

from __future__ import annotations

from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]


def sim_run_config(source_url: str, model: Path, link_url: str) -> dict:
    """config/default.yaml with ``source_url`` (a sim:// URL), the simulated camera's calibration,
    ``model`` and ``link_url``."""
    cfg = yaml.safe_load((REPO / "config" / "default.yaml").read_text())
    cfg["source"]["url"] = source_url
    cfg["camera"]["intrinsics"] = str(REPO / "config" / "sim_camera.yaml")
    cfg["detector"]["model"] = str(model)
    cfg["link"]["url"] = link_url
    return cfg


def write_config(folder: Path, cfg: dict) -> Path:
    path = folder / "robot.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path
