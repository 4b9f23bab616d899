"""EDGERANGE_DATA points the tests at the real data from anywhere."""

from __future__ import annotations

from pathlib import Path

from tests.data_paths import REPO, shared_data_dir


def test_edgerange_data_names_the_data_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("EDGERANGE_DATA", str(tmp_path / "elsewhere"))
    assert shared_data_dir() == (tmp_path / "elsewhere").resolve()


def test_without_edgerange_data_it_is_shared_data_beside_the_repo(monkeypatch):
    monkeypatch.delenv("EDGERANGE_DATA", raising=False)
    assert shared_data_dir() == REPO.parent / "shared" / "data"
    assert (REPO / "pyproject.toml").is_file() and isinstance(shared_data_dir(), Path)
