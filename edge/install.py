"""``edge service install | verify``: put edgerange on a robot as a systemd service.

``install`` creates the ``edgerange`` system user (in ``dialout``, ``video`` and ``plugdev``),
a virtual environment at ``PREFIX/venv`` with this package installed, ``/etc/edgerange/config.yaml``
(with the calibration, model and curve files it names by relative path copied alongside), the
unit ``/etc/systemd/system/edge.service`` and the udev rules ``/etc/udev/rules.d/99-edgerange.rules``.
Every path is under ``--root`` (default ``/``), so tests and packagers install into a tree that
can be copied onto the robot as it is: a venv built below a staging root is relocated to name
``PREFIX`` (:func:`edge.install_files.relocate_venv`). Commands go through an injectable runner;
under a ``--root`` other than ``/`` or when not run as root, the user is not created and
systemctl/udevadm are not run (each logged).

Nothing is written before every check passed: the config loads, every file it needs is either
copied with it or already in the tree (a missing one is a ConfigError naming the key and file),
the prefix is a plain absolute path, its network peers are IP addresses, and no symbolic link
lies on the way to a file the install writes (:class:`edge.install_files.Tree`). Files get an
explicit mode and owner: the config and its files 0640 ``root:edgerange`` in a 0750 folder, the
unit and rules 0644.

The unit and the rules are rendered by :mod:`edge.unit`; ``systemd/edge.service`` and
``systemd/99-edgerange.rules`` in the repository are the renders for the default prefix and
config (a test keeps them equal). ``verify`` runs ``systemd-analyze verify`` and, where systemd
can, ``systemd-analyze security --offline=yes`` against :data:`edge.unit.MAX_EXPOSURE`, on a unit
file or, given none, on the installed unit or else the one ``install`` writes by default.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

from edge.errors import ConfigError, EdgeError
from edge.install_files import Owner, Tree, recompile_command, relocate_venv
from edge.unit import (CONFIG_DIR, DEFAULT_PREFIX, GROUPS, MAX_EXPOSURE, USER, exposure, network_peers,
                       render_udev_rules, render_unit, unit_path)

log = logging.getLogger(__name__)

__all__ = ["InstallReport", "add_service_parser", "install_service", "render_udev_rules", "render_unit", "verify_unit"]

UNIT_PATH = "/etc/systemd/system/edge.service"
RULES_PATH = "/etc/udev/rules.d/99-edgerange.rules"
CONFIG_PATH = f"{CONFIG_DIR}/config.yaml"
#: Folders the unit hides from the service (ProtectHome=yes, PrivateTmp=yes).
_HOMES = ("/home", "/root", "/run/user")
_HIDDEN = {**{home: "ProtectHome=yes" for home in _HOMES}, "/tmp": "PrivateTmp=yes", "/var/tmp": "PrivateTmp=yes"}

Runner = Callable[[Sequence[str]], int]


# ----- installing ------------------------------------------------------------------------------
@dataclass
class InstallReport:
    """What an install did: files written, commands run, steps skipped and why, notes on steps
    done, warnings (problems to fix) and what to do next."""

    files: list[Path] = field(default_factory=list)
    commands: list[list[str]] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    next: str = ""


def _subprocess_runner(cmd: Sequence[str]) -> int:
    log.info("running: %s", " ".join(cmd))
    return subprocess.run(list(cmd), check=False).returncode


def _source_tree() -> Optional[Path]:
    """The checkout this package runs from (it has pyproject.toml), else the local folder pip
    installed it from (its ``direct_url.json``, as ``pip install .`` records it), else None."""
    here = Path(__file__).resolve().parents[1]
    if (here / "pyproject.toml").is_file():
        return here
    import json
    from importlib.metadata import PackageNotFoundError, distribution
    from urllib.parse import unquote, urlsplit

    try:
        origin = json.loads(distribution("edgerange").read_text("direct_url.json") or "{}")
    except (PackageNotFoundError, ValueError):
        return None
    url = urlsplit(origin.get("url", "")) if "dir_info" in origin else None
    folder = Path(unquote(url.path)) if url is not None and url.scheme == "file" else None
    return folder if folder is not None and (folder / "pyproject.toml").is_file() else None


def _manual() -> Optional[Path]:
    """This manual (systemd/INSTALL.md, package data as edge/data/INSTALL.md), which the install
    puts at PREFIX/INSTALL.md for the unit's Documentation=; None where it is missing."""
    manual = Path(__file__).resolve().parent / "data" / "INSTALL.md"
    return manual if manual.is_file() else None


def _needed_files(raw: dict) -> list[tuple[str, str]]:
    """(key path, path as written) of the files the config names: calibration, stereo
    calibration, model, curve files, and a video file or image folder as the source."""
    def get(*keys):
        node = raw
        for k in keys:
            node = node.get(k) if isinstance(node, dict) else None
        return node

    found = [("camera.intrinsics", get("camera", "intrinsics")),
             ("camera.stereo.calibration", get("camera", "stereo", "calibration")),
             ("detector.model", get("detector", "model"))]
    ranging = raw.get("ranging") if isinstance(raw.get("ranging"), dict) else {}
    found += [(f"ranging.{name}.curve_file", e.get("curve_file")) for name, e in ranging.items() if isinstance(e, dict)]
    for key in ("url", "right_url"):  # a device, an index, a pipeline and a URL are not files
        url = get("source", key)
        if isinstance(url, str) and not ("://" in url or "!" in url or url.isdigit() or url.startswith("/dev/")):
            found.append((f"source.{key}", url))
    return [(key, p) for key, p in found if isinstance(p, str)]


def _hidden_by(path: str) -> Optional[str]:
    return next((f"{top} ({setting})" for top, setting in _HIDDEN.items()
                 if path == top or path.startswith(top + "/")), None)


def _plan_config_files(src: Path, raw: dict, tree: Tree, etc_dir: Path) -> list[tuple[Path, Path]]:
    """(source, destination) of every file the config needs that goes beside it in
    ``/etc/edgerange``. ConfigError naming the key and the file for one the service could not read
    there: outside the config's folder, under ``~``, hidden by the unit, or missing from the tree."""
    copies = []
    for key, written in _needed_files(raw):
        where = f"{src}: {key} {written!r}"
        if written.startswith("~"):
            raise ConfigError(f"{where}: '~' would be the service's HOME (/var/lib/edgerange), not yours; "
                              "give a path relative to the config or an absolute one")
        if os.path.isabs(written):
            absolute = os.path.normpath(written)
            hidden = _hidden_by(absolute)
            if hidden:
                raise ConfigError(f"{where}: the service cannot read files under {hidden}; "
                                  "put the file beside the config and name it by a relative path")
            target = tree.root / absolute.lstrip("/")
            if not (target.is_file() or (key.startswith("source.") and target.is_dir())):
                raise ConfigError(f"{where}: not installed: {target} is not a file; install it there first, "
                                  "or put it beside the config and name it by a relative path")
            continue
        if key.startswith("source."):
            raise ConfigError(f"{where}: a video file or image folder is not installed with the config; "
                              "give its absolute path on the robot")
        rel = os.path.normpath(written)
        if rel.split(os.sep)[0] == "..":
            raise ConfigError(f"{where}: outside the config's folder, so it would not be installed with it "
                              "and the service would not start; put it beside the config (or in a folder below it), "
                              "or give an absolute path that exists on the robot")
        if not (src.parent / rel).is_file():
            raise ConfigError(f"{where}: {src.parent / rel} is not a file")
        copies.append((src.parent / rel, etc_dir / rel))
    return copies


def _kept_config(dest: Path, report: InstallReport) -> dict:
    """The settings of the config an install keeps (the unit's network peers come from it)."""
    import yaml

    try:
        raw = yaml.safe_load(dest.read_text(encoding="utf-8")) or {}
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"{dest}: the config kept there does not read ({str(exc)[:200]}); "
                          "fix it, or replace it with --force") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{dest}: the config kept there is not a mapping; fix it, or replace it with --force")
    mode = dest.stat().st_mode & 0o777
    if mode & 0o022:
        report.warnings.append(f"{dest} is writable by others than its owner (mode {mode:04o}): "
                               f"chmod 0640 {CONFIG_DIR}/config.yaml")
    return raw


def _config_owner(tree: Tree, report: InstallReport) -> Owner:
    """root:edgerange for the config files on the live system as root; None (the installer's own)
    with the command to run on the robot otherwise."""
    fix = f"chown -R root:{USER} {CONFIG_DIR} (files 0640, folders 0750)"
    if not tree.live:
        report.skipped.append(f"owner of {CONFIG_DIR}: not set in a staging tree; on the robot run: {fix}")
        return None
    if os.geteuid() != 0:
        report.skipped.append(f"owner of {CONFIG_DIR}: not set (needs root); run: sudo {fix}")
        return None
    import grp

    try:
        return 0, grp.getgrnam(USER).gr_gid
    except KeyError:
        report.skipped.append(f"owner of {CONFIG_DIR}: group {USER} does not exist, so the files stay root:root "
                              f"and the service cannot read them; create the user (leave out --no-user), then run: {fix}")
        return 0, 0


def _create_user(run: Runner, report: InstallReport) -> None:
    import grp
    import pwd

    for g in GROUPS:
        try:
            grp.getgrnam(g)
        except KeyError:
            report.commands.append(["groupadd", "--system", g])
            run(["groupadd", "--system", g])
    try:
        pwd.getpwnam(USER)
    except KeyError:
        cmd = ["useradd", "--system", "--user-group", "--home-dir", "/var/lib/edgerange", "--no-create-home",
               "--shell", "/usr/sbin/nologin", "--comment", "edgerange service", USER]
        report.commands.append(cmd)
        if run(cmd) != 0:
            raise EdgeError(f"useradd {USER} failed; create the user by hand (see systemd/INSTALL.md)")
    cmd = ["usermod", "--append", "--groups", ",".join(GROUPS), USER]
    report.commands.append(cmd)
    run(cmd)


def _run_all(cmds: Sequence[Sequence[str]], run: Runner, report: InstallReport) -> None:
    for cmd in cmds:
        report.commands.append(list(cmd))
        if run(cmd) != 0:
            raise EdgeError(f"`{' '.join(cmd)}` failed; fix the error above (or use --no-venv and install by hand)")


def _base_interpreter() -> str:
    """The interpreter a venv made by this Python links to: the program the service runs."""
    return os.path.realpath(getattr(sys, "_base_executable", sys.executable))


def _closed_to_others(path: str) -> Optional[str]:
    """The first folder on the way to ``path``, or ``path`` itself, that users other than its owner
    and group may not enter or run ("FOLDER (mode 0700)"); None when all may, or where the path
    stops existing."""
    node = Path("/")
    for part in (None, *Path(path).parts[1:]):
        node = node / part if part else node
        try:
            mode = node.stat().st_mode & 0o7777
        except OSError:
            return None
        if not mode & 0o001:
            return f"{node} (mode {mode:04o})"
    return None


def _protect_home(base: str, report: InstallReport) -> str:
    """ProtectHome= for a service whose venv links to the interpreter ``base``: "yes", or
    "read-only" (with a warning) where ProtectHome=yes would hide it. ConfigError where the
    service could not run it at all: a folder on the way closed to others, or a private /tmp."""
    closed = _closed_to_others(base)
    fix = ("make the venv you install from with a Python every user may run, such as the system's "
           "(/usr/bin/python3 -m venv .venv && .venv/bin/pip install .), and install with that venv's edge")
    if closed:
        raise ConfigError(f"the venv's interpreter {base}: the service's user {USER} may not reach it, "
                          f"{closed} is closed to other users, so the service could not start; {fix}")
    hidden = _hidden_by(base)
    if hidden and not hidden.endswith("(ProtectHome=yes)"):
        raise ConfigError(f"the venv's interpreter {base} is under {hidden}: the service has its own, "
                          f"empty one, so it could not start; {fix}")
    if hidden:
        report.warnings.append(
            f"the venv's interpreter {base} is under {hidden.split()[0]}, which ProtectHome=yes hides from the service: "
            "the unit has ProtectHome=read-only instead (the service may read home folders, not write them); "
            "to keep ProtectHome=yes, install from a venv made with a system Python such as /usr/bin/python3")
        return "read-only"
    return "yes"


def _create_venv(tree: Tree, prefix: str, run: Runner, report: InstallReport, wheel: Optional[Path]) -> None:
    venv = tree.path(prefix, "--prefix") / "venv"
    source = _source_tree()
    what = str(wheel) if wheel is not None else (str(source) if source else None)
    if what is None:
        from importlib.metadata import version

        what = f"edgerange=={version('edgerange')}"
    _run_all([[sys.executable, "-m", "venv", str(venv)],
              [str(venv / "bin" / "python"), "-m", "pip", "install", "--upgrade", what]], run, report)
    if not tree.live:
        final = f"{prefix}/venv"
        moved = relocate_venv(venv, final)
        _run_all([recompile_command(venv, tree.root)], run, report)
        report.notes.append(f"venv {final}: built in the staging tree and relocated to {final} ({len(moved)} "
                            f"files rewritten); the robot needs the same Python at {_base_interpreter()}")


def _next_steps(tree: Tree, enable: bool) -> str:
    """What is left to do after an install: the commands it could not run, and starting the service."""
    logs = "logs: journalctl -u edge -f"
    start = "sudo systemctl enable --now edge.service"
    if tree.live and os.geteuid() == 0:
        return f"systemctl status edge; {logs}" if enable else f"{start}; {logs}"
    reload = "sudo systemctl daemon-reload && sudo udevadm control --reload-rules && sudo udevadm trigger"
    if tree.live:
        return f"{reload} && {start}; {logs}"
    return (f"on the robot: sudo cp -a {tree.root}/. / (or unpack a tarball of it), create the user {USER} and set "
            f"the owners (the skipped steps above), then {reload} && {start}")


def install_service(
    *,
    prefix: str = DEFAULT_PREFIX,
    config: Optional[Path] = None,
    root: Path = Path("/"),
    create_user: bool = True,
    create_venv: bool = True,
    wheel: Optional[Path] = None,
    enable: bool = False,
    force: bool = False,
    runner: Optional[Runner] = None,
) -> InstallReport:
    """Install the service under ``root``; see the module docstring. Raises EdgeError."""
    import yaml

    from edge.config import default_config_path, load_config

    unit_path(prefix, "--prefix")
    run = runner or _subprocess_runner
    tree = Tree(Path(root))
    report = InstallReport()
    src = Path(config) if config is not None else default_config_path()
    if not src.is_file():
        raise ConfigError(f"--config {src}: file not found")
    # Refuse a broken config now (ConfigError, exit 2), not at the first start. In a staging tree
    # (--root) the files the config names by absolute path are the robot's, not this machine's:
    # the plan below checks them in the tree.
    load_config(src, check_files=tree.live)
    raw = yaml.safe_load(src.read_text(encoding="utf-8")) or {}
    # Every check before the first write: paths in the tree, the files the config needs, the unit.
    prefix_dir, etc_dir = tree.path(prefix, "--prefix"), tree.path(CONFIG_DIR, "config folder")
    dest, unit, rules = etc_dir / "config.yaml", tree.path(UNIT_PATH, "unit"), tree.path(RULES_PATH, "rules")
    for path, owned in ((prefix_dir / "venv", prefix_dir), (dest, etc_dir), (unit, unit), (rules, rules)):
        tree.check(path, owned)
    keep = dest.exists() and not force
    if keep:
        report.skipped.append(f"{dest} exists (kept; --force replaces it)")
        raw = _kept_config(dest, report)
        copies = []
    else:
        copies = _plan_config_files(src, raw, tree, etc_dir)
        for _, target in copies:
            tree.check(target, etc_dir)
    protect_home = _protect_home(_base_interpreter(), report) if create_venv else "yes"
    manual = _manual()
    try:
        unit_text = render_unit(prefix, CONFIG_PATH, network_peers(raw), protect_home=protect_home,
                                manual=manual is not None)
    except ConfigError as exc:
        raise ConfigError(f"{dest if keep else src}: {exc}") from None

    if create_user and not tree.live:
        report.skipped.append(f"user {USER}: not created under --root {root} (create it on the robot)")
    elif create_user and os.geteuid() != 0:
        report.skipped.append(f"user {USER}: not created (needs root; run with sudo)")
    elif create_user:
        _create_user(run, report)
    root_owner: Owner = (0, 0) if tree.live and os.geteuid() == 0 else None
    config_owner = _config_owner(tree, report) if not keep else None
    tree.mkdir(prefix_dir, prefix_dir, 0o755, root_owner)
    if create_venv:
        _create_venv(tree, prefix, run, report, wheel)
    else:
        report.skipped.append(f"venv {prefix}/venv: not created (--no-venv)")
    if not keep:
        tree.mkdir(etc_dir, etc_dir, 0o750, config_owner)
        for source, target in [*copies, (src, dest)]:
            tree.mkdir(target.parent, etc_dir, 0o750, config_owner)
            tree.write(target, source.read_bytes(), etc_dir, mode=0o640, owner=config_owner)
            report.files.append(target)
    for path, text in ((unit, unit_text), (rules, render_udev_rules())):
        tree.mkdir(path.parent, path)
        tree.write(path, text.encode(), path, mode=0o644, owner=root_owner)
        report.files.append(path)
    if manual is not None:
        tree.write(prefix_dir / "INSTALL.md", manual.read_bytes(), prefix_dir, mode=0o644, owner=root_owner)
        report.files.append(prefix_dir / "INSTALL.md")
    follow = [["systemctl", "daemon-reload"], ["udevadm", "control", "--reload-rules"], ["udevadm", "trigger"]]
    if enable:
        follow.append(["systemctl", "enable", "--now", "edge.service"])
    if tree.live and os.geteuid() == 0:
        for cmd in follow:
            report.commands.append(cmd)
            run(cmd)
    else:
        report.skipped += [f"not run here: {' '.join(c)}" for c in follow]
    report.next = _next_steps(tree, enable)
    log.info("installed: config %s, unit %s", dest, unit)
    return report


# ----- verifying -----------------------------------------------------------------------------
def _read_unit(unit: Path) -> str:
    if not unit.exists():
        raise ConfigError(f"{unit}: no such file (give the path of a unit file, or no path to verify the installed unit)")
    if not unit.is_file():
        raise ConfigError(f"{unit}: not a file (give the path of a unit file, or no path to verify the installed unit)")
    try:
        return unit.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{unit}: cannot be read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{unit}: not a unit file (not UTF-8 text)") from None


def _under(root: Path, absolute: str) -> Path:
    return root / absolute.lstrip("/")


def verify_unit(unit: Path, *, runner: Optional[Callable[..., subprocess.CompletedProcess]] = None) -> tuple[int, str]:
    """``systemd-analyze verify`` of ``unit`` in a scratch root holding the host's unit folders
    and a stand-in for the ExecStart program, so a unit can be checked before it is installed.
    Returns (exit code, output): a clean unit gives ``(0, "")``; unknown keys and bad values are
    only warnings (exit 0 with output). ConfigError naming ``unit`` when it is not a readable text
    file; FileNotFoundError when systemd-analyze is missing."""
    text = _read_unit(Path(unit))
    tool = shutil.which("systemd-analyze")
    if tool is None:
        raise FileNotFoundError("systemd-analyze not found (apt-get install systemd)")
    exes = [line.split("=", 1)[1].lstrip("-@:+!").split()[0] for line in text.splitlines()
            if line.startswith("Exec") and "=" in line and line.split("=", 1)[1].strip()]
    run = runner or subprocess.run
    with tempfile.TemporaryDirectory(prefix="edge-verify-") as tmp:
        scratch = Path(tmp)
        for d in ("/usr/lib/systemd/system", "/lib/systemd/system", "/etc/systemd/system"):
            if Path(d).is_dir() and not Path(d).is_symlink():
                shutil.copytree(d, _under(scratch, d), symlinks=True, dirs_exist_ok=True,
                                ignore=lambda _d, names: [n for n in names if n == Path(unit).name])
        for exe in exes:  # stand-ins for the programs the unit runs (ExecStart=, ExecReload=, ...)
            if exe.startswith("/"):
                stub = _under(scratch, exe)
                stub.parent.mkdir(parents=True, exist_ok=True)
                stub.write_text("#!/bin/sh\n")
                stub.chmod(0o755)
        dest = _under(scratch, f"/etc/systemd/system/{Path(unit).name}")
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(text, encoding="utf-8")
        proc = run([tool, "verify", f"--root={scratch}", f"/etc/systemd/system/{Path(unit).name}"],
                   capture_output=True, text=True, check=False)
    out = ((proc.stdout or "") + (proc.stderr or "")).replace(str(scratch), "")
    return proc.returncode, out.strip()


# ----- CLI -------------------------------------------------------------------------------------
def _cmd_install(args) -> int:
    report = install_service(
        prefix=args.prefix, config=Path(args.config) if args.config else None, root=Path(args.root),
        create_user=not args.no_user, create_venv=not args.no_venv, wheel=Path(args.wheel) if args.wheel else None,
        enable=args.enable, force=args.force,
    )
    for f in report.files:
        print(f"wrote {f}")
    for note in report.notes:  # about a step that was done
        print(f"note: {note}")
    for s in report.skipped:
        print(f"skipped: {s}")
    for w in report.warnings:  # a problem to fix, not a step left out: it goes to stderr
        print(f"edge service install: warning: {w}", file=sys.stderr)
    print(f"next: {report.next}")
    return 0


def _cmd_verify(args) -> int:
    with tempfile.TemporaryDirectory(prefix="edge-unit-") as tmp:
        if args.unit is not None:
            unit = Path(args.unit)
            _read_unit(unit)
        elif Path(UNIT_PATH).is_file():
            unit = Path(UNIT_PATH)
            print(f"verifying the installed unit {unit}")
        else:
            unit = Path(tmp) / "edge.service"
            unit.write_text(render_unit(), encoding="utf-8")
            print(f"verifying the unit `edge service install` writes for {DEFAULT_PREFIX} "
                  f"(none is installed at {UNIT_PATH})")
        return _verify(unit, "edge.service (generated)" if unit.parent == Path(tmp) else str(unit), args)


def _verify(unit: Path, name: str, args) -> int:
    try:
        rc, out = verify_unit(unit)
    except FileNotFoundError as exc:
        print(f"edge service verify: {exc}; skipped", file=sys.stderr)
        return 0 if args.skip_missing else 1
    if out:
        print(out, file=sys.stderr)
    clean = rc == 0 and not out  # systemd-analyze only warns (exit 0) about unknown keys and bad values
    if clean and args.max_exposure is not None:
        try:
            score, report = exposure(unit)
        except RuntimeError as exc:  # a systemd without --offline: verified, not scored
            print(f"edge service verify: {exc}; exposure not checked", file=sys.stderr)
        else:
            print(f"{name}: exposure {score:.1f} (at most {args.max_exposure:.1f})")
            if score > args.max_exposure:
                print(report, file=sys.stderr)
                clean = False
    print(f"{name}: {'OK' if clean else 'FAILED'}")
    return 0 if clean else 1


def add_service_parser(subparsers) -> argparse.ArgumentParser:
    """``edge service install|verify`` on the CLI's subparsers."""
    sp = subparsers.add_parser("service", help="install or check the systemd service")
    sub = sp.add_subparsers(dest="service_command", required=True, metavar="ACTION")
    i = sub.add_parser("install", help="user, venv, /etc/edgerange/config.yaml, unit and udev rules")
    i.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"install folder (default {DEFAULT_PREFIX})")
    i.add_argument("--config", help="config to install as /etc/edgerange/config.yaml (default: the embedded default)")
    i.add_argument("--root", default="/", help="install into this tree instead of / (packaging, tests)")
    i.add_argument("--no-user", action="store_true", help=f"do not create the {USER} user")
    i.add_argument("--no-venv", action="store_true", help="do not create PREFIX/venv")
    i.add_argument("--wheel", help="install this wheel into the venv (default: this source tree)")
    i.add_argument("--enable", action="store_true", help="systemctl enable --now edge.service afterwards")
    i.add_argument("--force", action="store_true", help="replace an existing /etc/edgerange/config.yaml")
    i.set_defaults(func=_cmd_install)
    v = sub.add_parser("verify", help="systemd-analyze verify a unit file, or the installed unit")
    v.add_argument("unit", nargs="?", help=f"the unit file (default: {UNIT_PATH} where it is installed, "
                                           "else the unit `edge service install` writes)")
    v.add_argument("--skip-missing", action="store_true", help="exit 0 when systemd-analyze is not installed")
    v.add_argument("--max-exposure", type=float, default=MAX_EXPOSURE,
                   help="fail when `systemd-analyze security --offline=yes` rates the unit above this "
                        f"(default {MAX_EXPOSURE})")
    v.set_defaults(func=_cmd_verify)
    return sp


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m edge.install install|verify ...``: the same as ``edge service ...``."""
    p = argparse.ArgumentParser(prog="python -m edge.install")
    add_service_parser(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(["service", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args) or 0)
    except EdgeError as exc:
        print(f"edge: error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
