"""`edge service install --root DIR` builds a tree that can be copied onto the robot: the venv
made below DIR names PREFIX (shebangs, activate scripts, pyvenv.cfg, bytecode), never DIR, and
the unit starts the service through the venv's interpreter."""

from __future__ import annotations

import marshal
import subprocess
import sys
from pathlib import Path

from edge.install import install_service


def staging_runner(calls: list):
    """Runs the venv command for real (without pip, for speed) and compileall for real; stands in
    for pip by writing what pip writes: a console script whose shebang is the venv's python as
    built, and a module in site-packages."""
    def run(cmd):
        cmd = list(cmd)
        calls.append(cmd)
        if cmd[1:3] == ["-m", "venv"]:
            return subprocess.run([*cmd, "--without-pip"], check=False).returncode
        if cmd[1:4] == ["-m", "pip", "install"]:
            venv = Path(cmd[0]).parents[1]
            script = venv / "bin" / "edge"
            script.write_text(f"#!{venv}/bin/python\nimport sys\nfrom edge.cli import main\nsys.exit(main())\n")
            script.chmod(0o755)
            site = next((venv / "lib").glob("python3*/site-packages"))
            (site / "edge_probe.py").write_text("def where():\n    return __file__\n")
            return 0
        return subprocess.run(cmd, check=False).returncode
    return run


def test_a_staged_venv_names_the_prefix_and_never_the_staging_folder(tmp_path, monkeypatch):
    from edge import install as inst

    monkeypatch.setattr(inst, "_closed_to_others", lambda path: None)  # whatever folder this Python is in
    root = tmp_path / "stage"
    calls: list = []
    report = install_service(root=root, prefix="/opt/er", runner=staging_runner(calls))
    venv = root / "opt/er/venv"
    staged = str(root).encode()
    leaks = [p for p in root.rglob("*") if p.is_file() and not p.is_symlink() and staged in p.read_bytes()]
    assert leaks == []
    assert (venv / "bin/edge").read_text().splitlines()[0] == "#!/opt/er/venv/bin/python"
    assert 'VIRTUAL_ENV="/opt/er/venv"' in (venv / "bin/activate").read_text()
    # The bytecode names the module where it will be on the robot.
    pyc = next(venv.rglob("__pycache__/edge_probe.*.pyc"))
    code = marshal.loads(pyc.read_bytes()[16:])
    assert code.co_filename.startswith("/opt/er/venv/lib/") and code.co_filename.endswith("/edge_probe.py")
    assert any(c[1:3] == ["-m", "compileall"] for c in calls)
    assert any("relocated to /opt/er/venv" in s for s in report.notes)
    # The service runs the venv's interpreter, which a copied tree keeps (a link to the system Python).
    unit = (root / "etc/systemd/system/edge.service").read_text()
    assert "ExecStart=/opt/er/venv/bin/python -m edge run --config /etc/edgerange/config.yaml\n" in unit
    assert (venv / "bin/python").is_symlink()
    base = Path(sys._base_executable if hasattr(sys, "_base_executable") else sys.executable).resolve()
    assert (venv / "bin/python").resolve() == base


def test_an_installed_copy_reinstalls_from_the_folder_pip_installed_it_from(tmp_path, monkeypatch):
    import json

    from edge import install as inst

    src = tmp_path / "checkout"
    src.mkdir()
    (src / "pyproject.toml").write_text("[project]\nname = 'edgerange'\n")

    class Dist:
        def read_text(self, name):
            return json.dumps({"url": src.as_uri(), "dir_info": {}}) if name == "direct_url.json" else None

    import importlib.metadata

    monkeypatch.setattr(inst, "__file__", str(tmp_path / "site-packages" / "edge" / "install.py"))
    monkeypatch.setattr(importlib.metadata, "distribution", lambda name: Dist())
    assert inst._source_tree() == src


def test_readme_and_install_notes_give_the_same_install_command():
    repo = Path(__file__).resolve().parents[2]

    def commands(path: Path) -> set[str]:
        return {line.split("#")[0].strip() for line in path.read_text().splitlines()
                if line.startswith("sudo ") and " service install" in line}

    readme, notes = commands(repo / "README.md"), commands(repo / "systemd" / "INSTALL.md")
    assert len(readme) == 1 and readme == notes
    assert "nothing is run there" not in (repo / "systemd" / "INSTALL.md").read_text()
