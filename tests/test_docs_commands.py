"""The commands the manual shows are real: every ``edge ...``, ``python -m detectors...`` and
``python benchmarks/....py`` line in the docs' code blocks names a command that exists, and every
``--option`` on it is one that command's ``--help`` lists."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ["README.md", "docs/models.md", "docs/calibration.md", "detectors/models/MODEL.md"]


def _commands(doc: str) -> list[tuple[str, tuple[str, ...], tuple[str, ...]]]:
    """(doc, command words, options) for each command line in the doc's fenced code blocks."""
    text = (ROOT / doc).read_text()
    out = []
    for block in re.findall(r"```[a-z]*\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].strip()
            for part in re.split(r"&&|;", line):
                words = part.split()
                if not words:
                    continue
                if words[0] == "edge" and len(words) > 1:
                    cmd = ("edge",) + tuple(w for w in words[1:3] if not w.startswith("-") and re.fullmatch(r"[a-z-]+", w))
                    cmd = cmd[:3] if cmd[1:2] == ("calibrate",) or cmd[1:2] == ("service",) else cmd[:2]
                elif words[:2] == ["python", "-m"] and words[2].startswith(("detectors.", "research.")):
                    cmd = tuple(words[:3])
                elif words[0] == "python" and len(words) > 1 and words[1].startswith("benchmarks/"):
                    cmd = tuple(words[:2])
                else:
                    continue
                opts = tuple(sorted({w.split("=")[0] for w in words if w.startswith("--")}))
                out.append((doc, cmd, opts))
    return out


CASES = [c for doc in DOCS for c in _commands(doc)]


@lru_cache(maxsize=None)
def _help(cmd: tuple[str, ...]) -> str:
    argv = [sys.executable, "-m", "edge", *cmd[1:]] if cmd[0] == "edge" else [sys.executable, *cmd[1:]]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run(argv + ["--help"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    if res.returncode != 0 and "No module named 'torch'" in res.stderr:
        pytest.skip(f"{' '.join(cmd)} needs torch (the [train] extra)")
    assert res.returncode == 0, f"{' '.join(cmd)} --help failed:\n{res.stderr[-2000:]}"
    return res.stdout


def test_the_docs_show_commands():
    docs = {doc for doc, _, _ in CASES}
    assert {"docs/models.md", "detectors/models/MODEL.md", "docs/calibration.md"} <= docs
    assert any(cmd[:2] == ("python", "-m") and cmd[2] == "detectors.training.quantize" for _, cmd, _ in CASES)


@pytest.mark.parametrize("doc, cmd, opts", CASES, ids=[f"{d}:{' '.join(c)}" for d, c, _ in CASES])
def test_documented_command_and_options_exist(doc, cmd, opts):
    helptext = _help(cmd)
    missing = [o for o in opts if not re.search(re.escape(o) + r"\b", helptext)]
    assert not missing, f"{doc}: `{' '.join(cmd)}` has no option {missing}"
