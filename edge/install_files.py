"""Writing the files of ``edge service install`` into a target tree, safely.

:class:`Tree` maps the absolute paths of an install onto ``--root`` and writes files with an
explicit mode and owner, atomically (a temporary file renamed into place), never through a
symbolic link: a link on the way to a file the install writes is refused, so neither the write
nor the chmod can reach outside the tree or a file the link points at. Below a staging root every
component is checked; on the live system (root ``/``) the folders the install owns (the prefix,
``/etc/edgerange``) and the files it writes are, while the system's own folders above them
(``/etc``, ``/opt``) are trusted as the administrator made them.

:func:`relocate_venv` rewrites a virtual environment built below a staging root so that it names
its final path (shebangs, activate scripts, ``pyvenv.cfg``); the bytecode is recompiled by the
caller with ``compileall -s ROOT -p /`` (:func:`recompile_command`).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Optional, Sequence

from edge.errors import ConfigError, EdgeError
from edge.unit import unit_path

__all__ = ["Owner", "Tree", "recompile_command", "relocate_venv"]

#: (uid, gid) to give a file, or None to keep the installing process's.
Owner = Optional[tuple[int, int]]


class Tree:
    """The target tree of an install: ``root`` (resolved) with the install's absolute paths below it."""

    def __init__(self, root: Path):
        self.root = Path(root).resolve()
        self.live = self.root == Path("/")

    def path(self, absolute: str, what: str) -> Path:
        """``absolute`` (validated as a unit path) below the root."""
        return self.root / unit_path(absolute, what).lstrip("/")

    def check(self, path: Path, owned: Path) -> None:
        """ConfigError when a component of ``path`` below the root is a symbolic link or a
        non-folder where a folder must be. Components from ``owned`` down are always checked;
        those above it only below a staging root."""
        rel = path.relative_to(self.root)
        first_owned = len(owned.relative_to(self.root).parts)
        node = self.root
        for i, part in enumerate(rel.parts):
            node = node / part
            if self.live and i + 1 < first_owned:
                continue
            if node.is_symlink():
                raise ConfigError(f"{node}: is a symbolic link; edge service install does not write through links "
                                  f"(remove it, or install into a tree without links)")
            if i + 1 < len(rel.parts) and node.exists() and not node.is_dir():
                raise ConfigError(f"{node}: exists and is not a folder")

    def mkdir(self, path: Path, owned: Path, mode: int = 0o755, owner: Owner = None) -> None:
        """Make ``path`` and its missing parents. Folders from ``owned`` down get ``mode`` and
        ``owner`` (``path`` too when it exists already); those above it that it makes get 0755."""
        self.check(path, owned)
        def is_owned(p: Path) -> bool:
            return p == owned or owned in p.parents

        missing = [p for p in [path, *path.parents] if not p.exists()]
        for p in reversed(missing):
            _guard(p, lambda p=p: os.mkdir(p, 0o700))
            self._set_mode(p, mode if is_owned(p) else 0o755, owner if is_owned(p) else None, directory=True)
        if not missing and is_owned(path):
            self._set_mode(path, mode, owner, directory=True)

    def write(self, path: Path, data: bytes, owned: Path, *, mode: int, owner: Owner = None) -> None:
        """Write ``data`` to ``path`` (its folder exists: :meth:`mkdir`) with ``mode`` and
        ``owner``, replacing a regular file there."""
        self.check(path, owned)
        if path.is_dir():
            raise ConfigError(f"{path}: is a folder; remove it or choose another --root")
        fd, tmp = _guard(path.parent, lambda: tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent))
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fchmod(f.fileno(), mode)
                if owner is not None:
                    os.fchown(f.fileno(), *owner)
                os.fsync(f.fileno())
            _guard(path, lambda: os.replace(tmp, path))
        except BaseException:
            if os.path.lexists(tmp):
                os.unlink(tmp)
            raise

    @staticmethod
    def _set_mode(path: Path, mode: int, owner: Owner, *, directory: bool) -> None:
        flags = os.O_RDONLY | os.O_NOFOLLOW | (os.O_DIRECTORY if directory else 0)
        fd = _guard(path, lambda: os.open(path, flags))
        try:
            os.fchmod(fd, mode)
            if owner is not None:
                os.fchown(fd, *owner)
        finally:
            os.close(fd)


def _guard(path: Path, op):
    """``op()``, with an OSError turned into an EdgeError naming ``path``."""
    try:
        return op()
    except OSError as exc:
        hint = "; run as root (sudo), or install into a tree with --root DIR" if isinstance(exc, PermissionError) else ""
        raise EdgeError(f"{path}: {exc.strerror or exc}{hint}") from None


def relocate_venv(venv: Path, final: str) -> list[Path]:
    """Make the virtual environment built at ``venv`` name ``final`` (its path on the robot)
    instead: every regular file in ``venv/bin`` and ``pyvenv.cfg`` that holds ``venv``'s path
    gets ``final`` in its place. Links are left alone. Returns the files rewritten."""
    old, new = str(venv).encode(), final.encode()
    candidates = [venv / "pyvenv.cfg"]
    if (venv / "bin").is_dir() and not (venv / "bin").is_symlink():
        candidates += sorted((venv / "bin").iterdir())
    changed = []
    for f in candidates:
        if f.is_symlink() or not f.is_file():
            continue
        data = f.read_bytes()
        if old not in data:
            continue
        mode = f.stat().st_mode & 0o7777
        tmp = f.with_name(f".{f.name}.relocate")
        tmp.write_bytes(data.replace(old, new))
        os.chmod(tmp, mode)
        os.replace(tmp, f)
        changed.append(f)
    return changed


def recompile_command(venv: Path, root: Path) -> Sequence[str]:
    """``compileall`` of the venv's library so that the bytecode names the final paths (``ROOT/x``
    becomes ``/x``) rather than the staging ones."""
    return [str(venv / "bin" / "python"), "-m", "compileall", "-q", "-f", "-j", "0",
            "-s", str(root), "-p", "/", str(venv / "lib")]
