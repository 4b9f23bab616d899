"""The repository reads as a manual, not a lab notebook: no history markers ("session 5", "no
longer", "previously", ...), no papers cited by their seed file number, no machine paths in
docs, code, configs, package data (the bundled model's metadata included) or tests; and the docs
name the scene the embedded default really runs."""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve().relative_to(ROOT).as_posix()

TEXT_SUFFIXES = {".py", ".md", ".yaml", ".yml", ".toml", ".json", ".c", ".h", ".service", ".rules", ".txt", ".cfg", ".ini", ".sh", ""}

#: History markers: what an earlier version did, when or in which working session something was
#: done. Code and docs say what the code does and why.
HISTORY = [
    re.compile(r"\bsessions? \d+", re.I),
    re.compile(r"\b(?:this|that|an? earlier|the previous|previous|earlier|last|next) session\b", re.I),
    re.compile(r"\bpreviously\b", re.I),
    re.compile(r"\bno longer\b", re.I),
    re.compile(r"\bearlier version", re.I),
    re.compile(r"\bused to be\b", re.I),
    re.compile(r"\bformerly\b", re.I),
    re.compile(r"\banymore\b", re.I),
    re.compile(r"\bat the time of writing\b", re.I),
    re.compile(r"\bwas [\w-]+ before\b", re.I),
    re.compile(r"\bthe old (?:[\w.+%-]+ ){0,3}(?:floor|bias|model|file|code|version|value|default)\b", re.I),
    # the papers are cited by title and authors (docs/ranging.md, References), not by seed file
    re.compile(r"\bseeds? 0\d\d\b", re.I),
]

#: Machine paths. Tests may use a temporary folder (``/tmp/...`` in a fixture or a URL under
#: test); docs, code and package data may not name any.
MACHINE_PATHS = [re.compile(r"/work/"), re.compile(r"/home/[a-z]"), re.compile(r"/Users/[A-Za-z]")]
TMP = re.compile(r"/tmp/")

#: (path, text on the line) pairs that match a pattern without being history.
ALLOWED = {
    # "the last residual was measured before the last step": the order of two computations.
    ("edge/ranging/base.py", "was measured before the (tiny) last step"),
}


def _files() -> list[str]:
    """The repository's files (git's index: what is committed or staged, not a user's scratch
    files in the checkout), or every file under it outside git."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached"],
            cwd=ROOT, capture_output=True, text=True, check=True,
        ).stdout.split("\n")
        files = [f for f in out if f and (ROOT / f).is_file()]
    except (OSError, subprocess.CalledProcessError):
        skip = {".git", ".venv", "__pycache__", "build", "dist", ".pytest_cache"}
        files = [p.relative_to(ROOT).as_posix() for p in ROOT.rglob("*") if p.is_file() and not skip & set(p.parts)]
    return sorted(files)


def _scan(path: str, lines) -> list[str]:
    hits = []
    in_tests = path.startswith("tests/") and path.endswith(".py")
    for n, line in enumerate(lines, 1):
        if any(path == p and text in line for p, text in ALLOWED):
            continue
        bad = [rx.pattern for rx in HISTORY + MACHINE_PATHS if rx.search(line)]
        if TMP.search(line) and not in_tests:
            bad.append(TMP.pattern)
        hits += [f"{path}:{n}: {pat!r}: {line.strip()[:120]}" for pat in bad]
    return hits


def test_no_history_markers_or_machine_paths_in_text_files():
    hits = []
    for f in _files():
        p = ROOT / f
        if f == THIS or p.suffix.lower() not in TEXT_SUFFIXES:
            continue
        try:
            text = p.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        hits += _scan(f, text.splitlines())
    assert not hits, "history markers or machine paths (say what the code does and why):\n" + "\n".join(hits)


def test_no_history_markers_or_machine_paths_in_model_metadata():
    onnx = pytest.importorskip("onnx")
    models = [f for f in _files() if f.endswith(".onnx")]
    assert models, "no ONNX file found (the bundled model is package data)"
    hits = []
    for f in models:
        m = onnx.load(str(ROOT / f), load_external_data=False)
        lines = [f"{p.key} = {p.value}" for p in m.metadata_props] + [m.doc_string]
        hits += _scan(f, lines)
    assert not hits, "\n".join(hits)


def test_the_scanner_finds_what_it_is_for():
    """The patterns catch the markers they exist for, and leave ordinary text alone."""
    bad = [
        "int8 model of sessions 5 and 6", "as runs before session 4 did", "this was previously done",
        "the key is no longer read", "as in seed 002's eq. 7", "see /work/main/cache", "its window was 5 before",
        "the old 0.1 px floor gave 49 %",
    ]
    for line in bad:
        assert _scan("docs/x.md", [line]), line
    assert _scan("docs/x.md", ["written to /tmp/x.png"]) and not _scan("tests/x_test.py", ["f = '/tmp/x.txt'"])
    good = ["session.run of the model", "one camera session of the data set", "--seeds 1000000 1000200", "the seed can be off",
            "a bad one is rejected, the old one keeps running"]
    for line in good:
        assert not _scan("docs/x.md", [line]), line


def _default_scene() -> str:
    import yaml

    url = yaml.safe_load((ROOT / "config" / "default.yaml").read_text())["source"]["url"]
    m = re.match(r"sim://(\w+)", url)
    assert m, f"the embedded default's source.url {url!r} is not a sim:// scene"
    return url


def test_docs_name_the_scene_the_embedded_default_runs():
    url = _default_scene()
    scene = url.split("://")[1].split("?")[0]
    other = {"greenhouse": "warehouse", "warehouse": "greenhouse"}[scene]
    header = (ROOT / "config" / "default.yaml").read_text().split("\nsource:")[0]
    assert f"simulated {scene}" in header and f"simulated {other}" not in header
    intro = (ROOT / "docs" / "config.md").read_text().split("\n\n")[1]
    assert f"simulated {scene}" in intro and f"simulated {other}" not in intro
    # The README's `edge run --json` example is a line the embedded default prints.
    readme = (ROOT / "README.md").read_text()
    example = re.search(r"```json\n(.*?)```", readme, re.S).group(1)
    assert f'"source": "{url}"' in example
    assert ast.literal_eval(example.split('"source": ')[1].split(",")[0]) == url
