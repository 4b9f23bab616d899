"""`edge service install` against hostile or clumsy input: a prefix that climbs out of --root or
carries a newline into the unit, a config whose mode would be copied, symbolic links in the target
tree, and files the config needs that would not be installed. Each is refused with exit 2 before
anything is written, or written with the mode and owner the service needs."""

from __future__ import annotations

import os
import stat
import types
from pathlib import Path

import pytest
import yaml

from edge.install import install_service, main

REPO = Path(__file__).resolve().parents[2]
DEFAULT = REPO / "config" / "default.yaml"


def files_below(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*")) if path.exists() else []


def robot_config(folder: Path, **changes) -> Path:
    """The default config with ``changes`` (dotted key -> value) written to ``folder/robot.yaml``;
    its camera.intrinsics is ``sim_camera.yaml``, copied beside it (the default names none: the
    simulator brings its own, a real camera needs one)."""
    folder.mkdir(parents=True, exist_ok=True)
    data = yaml.safe_load(DEFAULT.read_text())
    (folder / "sim_camera.yaml").write_bytes((REPO / "config" / "sim_camera.yaml").read_bytes())
    data["camera"]["intrinsics"] = "sim_camera.yaml"
    for dotted, value in changes.items():
        node = data
        *parents, last = dotted.split(".")
        for k in parents:
            node = node.setdefault(k, {})
        node[last] = value
    path = folder / "robot.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def install(root: Path, *args: str) -> int:
    return main(["install", "--root", str(root), "--no-venv", *args])


# ----- the prefix ------------------------------------------------------------------------------
def test_a_prefix_that_climbs_out_of_the_root_is_refused(tmp_path, capsys):
    root = tmp_path / "stage" / "root"
    assert install(root, "--prefix", "/../../escaped") == 2
    assert "--prefix" in capsys.readouterr().err
    assert not (tmp_path / "escaped").exists() and files_below(tmp_path / "stage") == []


@pytest.mark.parametrize("prefix", [
    "/opt/x\nExecStartPre=/bin/sh -c 'id > /tmp/owned'",  # a new line in the unit
    "/opt/x\rExecStartPre=/bin/true",
    "/opt/my edge",  # ExecStart would split here
    "/opt/%h",  # a systemd specifier
    "/opt/$HOME",  # a variable in ExecStart
    "/opt/x;/bin/true",
    "/opt/x\x1b[2J",
    "/opt/./x",
    "/opt//x",
    "/opt/x/",
    "/",
])
def test_a_prefix_that_is_not_a_plain_path_never_reaches_the_unit(tmp_path, capsys, prefix):
    root = tmp_path / "root"
    assert install(root, "--prefix", prefix) == 2
    err = capsys.readouterr().err
    assert "--prefix" in err and "\n" not in err.strip()  # one line, the value shown escaped
    assert files_below(root) == []


# ----- modes and owners ------------------------------------------------------------------------
@pytest.mark.parametrize("source_mode", [0o666, 0o600, 0o644])
def test_config_files_get_mode_0640_in_a_0750_folder_whatever_the_source_mode(tmp_path, source_mode):
    cfg = robot_config(tmp_path / "robot")
    for f in (cfg, tmp_path / "robot" / "sim_camera.yaml"):
        f.chmod(source_mode)
    root = tmp_path / "root"
    assert install(root, "--config", str(cfg)) == 0
    etc = root / "etc/edgerange"
    assert stat.S_IMODE(etc.stat().st_mode) == 0o750
    for name in ("config.yaml", "sim_camera.yaml"):
        assert stat.S_IMODE((etc / name).stat().st_mode) == 0o640, name
    for f in (root / "etc/systemd/system/edge.service", root / "etc/udev/rules.d/99-edgerange.rules"):
        assert stat.S_IMODE(f.stat().st_mode) == 0o644


def test_a_staging_tree_says_which_owner_to_set_on_the_robot(tmp_path, capsys):
    assert install(tmp_path / "root") == 0
    assert "chown -R root:edgerange /etc/edgerange" in capsys.readouterr().out


def live_tree():
    return types.SimpleNamespace(live=True)


def test_on_the_live_system_the_config_belongs_to_root_and_the_service_group(monkeypatch):
    import grp

    from edge import install as inst

    monkeypatch.setattr(os, "geteuid", lambda: 0)
    monkeypatch.setattr(grp, "getgrnam", lambda name: types.SimpleNamespace(gr_gid={"edgerange": 4242}[name]))
    report = inst.InstallReport()
    assert inst._config_owner(live_tree(), report) == (0, 4242) and report.skipped == []


def test_a_missing_service_group_falls_back_to_root_and_says_so(monkeypatch):
    import grp

    from edge import install as inst

    def no_group(name):
        raise KeyError(name)

    monkeypatch.setattr(os, "geteuid", lambda: 0)
    monkeypatch.setattr(grp, "getgrnam", no_group)
    report = inst.InstallReport()
    assert inst._config_owner(live_tree(), report) == (0, 0)
    assert "group edgerange does not exist" in report.skipped[0] and "cannot read" in report.skipped[0]


@pytest.mark.skipif(os.geteuid() != 0, reason="changing a file's owner needs root")
def test_files_are_written_with_the_owner_asked_for(tmp_path):
    from edge.install_files import Tree

    tree = Tree(tmp_path)
    etc = tmp_path / "etc/edgerange"
    tree.mkdir(etc, etc, 0o750, (0, 4242))
    tree.write(etc / "config.yaml", b"x: 1\n", etc, mode=0o640, owner=(0, 4242))
    for p in (etc, etc / "config.yaml"):
        st = p.stat()
        assert (st.st_uid, st.st_gid) == (0, 4242), p


# ----- symbolic links --------------------------------------------------------------------------
def victim(tmp_path: Path) -> Path:
    v = tmp_path / "victim"
    v.write_text("secret\n")
    v.chmod(0o600)
    return v


def test_a_link_where_the_config_goes_is_neither_written_through_nor_chmodded(tmp_path, capsys):
    root, v = tmp_path / "root", victim(tmp_path)
    (root / "etc/edgerange").mkdir(parents=True)
    (root / "etc/edgerange/config.yaml").symlink_to(v)
    assert install(root, "--force") == 2
    assert "symbolic link" in capsys.readouterr().err
    assert v.read_text() == "secret\n" and stat.S_IMODE(v.stat().st_mode) == 0o600
    assert not (root / "etc/systemd").exists()


@pytest.mark.parametrize("link", ["etc", "etc/systemd/system", "etc/edgerange", "opt", "opt/edgerange",
                                  "etc/systemd/system/edge.service", "etc/udev/rules.d/99-edgerange.rules"])
def test_a_link_anywhere_in_a_staging_tree_is_refused(tmp_path, capsys, link):
    root, outside = tmp_path / "root", tmp_path / "outside"
    outside.mkdir()
    (root / link).parent.mkdir(parents=True, exist_ok=True)
    (root / link).symlink_to(outside)
    assert install(root) == 2
    assert f"{root / link}: is a symbolic link" in capsys.readouterr().err
    assert files_below(outside) == []


def test_a_link_in_the_folder_of_a_copied_calibration_is_refused(tmp_path, capsys):
    cfg = robot_config(tmp_path / "robot", **{"camera.intrinsics": "cal/cam.yaml"})
    (tmp_path / "robot/cal").mkdir()
    (tmp_path / "robot/cal/cam.yaml").write_bytes((REPO / "config/sim_camera.yaml").read_bytes())
    root, outside = tmp_path / "root", tmp_path / "outside"
    outside.mkdir()
    (root / "etc/edgerange").mkdir(parents=True)
    (root / "etc/edgerange/cal").symlink_to(outside)
    assert install(root, "--config", str(cfg)) == 2
    assert "etc/edgerange/cal: is a symbolic link" in capsys.readouterr().err
    assert files_below(outside) == []


# ----- files the config needs ------------------------------------------------------------------
def test_a_calibration_outside_the_config_folder_is_an_error_naming_it(tmp_path, capsys):
    (tmp_path / "cal.yaml").write_bytes((REPO / "config/sim_camera.yaml").read_bytes())
    cfg = robot_config(tmp_path / "robot", **{"camera.intrinsics": "../cal.yaml"})
    root = tmp_path / "root"
    assert install(root, "--config", str(cfg)) == 2
    err = capsys.readouterr().err
    assert "camera.intrinsics '../cal.yaml'" in err and "outside the config's folder" in err
    assert files_below(root) == []


def test_an_absolute_file_missing_from_the_tree_is_an_error(tmp_path, capsys):
    model = REPO / "detectors" / "models"
    onnx = next(model.glob("*.onnx"), None)
    if onnx is None:
        pytest.skip("no bundled model")
    cfg = robot_config(tmp_path / "robot", **{"detector.model": str(onnx.resolve())})
    root = tmp_path / "root"
    assert install(root, "--config", str(cfg)) == 2
    assert "detector.model" in capsys.readouterr().err and files_below(root) == []
    # Once the file is in the tree at that path, the install goes through.
    placed = root / str(onnx.resolve()).lstrip("/")
    placed.parent.mkdir(parents=True)
    placed.write_bytes(onnx.read_bytes())
    assert install(root, "--config", str(cfg)) == 0


@pytest.mark.parametrize("top,word", [("~", "HOME"), ("/home", "ProtectHome"), ("/tmp", "PrivateTmp")])
def test_files_the_service_could_not_see_are_errors(tmp_path, capsys, monkeypatch, top, word):
    import shutil

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    folder = tmp_path / "home" if top == "~" else Path(top) / f"edgerange-test-{os.getpid()}-{tmp_path.name}"
    try:
        folder.mkdir(parents=True)
    except OSError:
        pytest.skip(f"cannot make a folder in {top} here")
    try:
        # The file exists where the config points, so the config loads for the user who installs.
        (folder / "cal.yaml").write_bytes((REPO / "config/sim_camera.yaml").read_bytes())
        written = "~/cal.yaml" if top == "~" else str(folder / "cal.yaml")
        cfg = robot_config(tmp_path / "robot", **{"camera.intrinsics": written})
        assert install(tmp_path / "root", "--config", str(cfg)) == 2
        err = capsys.readouterr().err
        assert f"camera.intrinsics {written!r}" in err and word in err
    finally:
        shutil.rmtree(folder)


# ----- network peers ---------------------------------------------------------------------------
def test_a_socket_link_gets_its_address_allowed_in_the_unit(tmp_path):
    cfg = robot_config(tmp_path / "robot", **{"link.url": "socket://192.168.7.20:5760"})
    install_service(config=cfg, root=tmp_path / "root", create_venv=False)
    unit = (tmp_path / "root/etc/systemd/system/edge.service").read_text()
    assert "IPAddressDeny=any\n" in unit and "IPAddressAllow=localhost 192.168.7.20\n" in unit


def test_a_socket_link_by_host_name_is_an_error_before_anything_is_written(tmp_path, capsys):
    cfg = robot_config(tmp_path / "robot", **{"link.url": "socket://mcu.example:5760"})
    assert install(tmp_path / "root", "--config", str(cfg)) == 2
    assert "link.url socket://mcu.example:5760" in capsys.readouterr().err
    assert files_below(tmp_path / "root") == []


def test_a_loopback_link_needs_no_address_beyond_localhost(tmp_path):
    cfg = robot_config(tmp_path / "robot", **{"link.url": "socket://127.0.0.1:5760"})
    install_service(config=cfg, root=tmp_path / "root", create_venv=False)
    assert "IPAddressAllow=localhost\n" in (tmp_path / "root/etc/systemd/system/edge.service").read_text()


def test_a_network_camera_by_address_is_allowed_and_the_error_for_a_name_names_the_config(tmp_path, capsys):
    cfg = robot_config(tmp_path / "robot", **{"source.url": "rtsp://user:pw@[fd00::7]:554/stream"})
    install_service(config=cfg, root=tmp_path / "root", create_venv=False)
    assert "IPAddressAllow=localhost fd00::7\n" in (tmp_path / "root/etc/systemd/system/edge.service").read_text()
    cfg = robot_config(tmp_path / "robot2", **{"source.url": "rtsp://camera.local/stream"})
    assert install(tmp_path / "root2", "--config", str(cfg)) == 2
    assert f"{cfg}: source.url rtsp://camera.local/stream" in capsys.readouterr().err


def test_a_video_file_source_must_be_an_absolute_path_in_the_tree(tmp_path, capsys):
    clip = tmp_path / "robot" / "clips" / "run.mp4"
    clip.parent.mkdir(parents=True)
    clip.write_bytes(b"not really a video")
    cfg = robot_config(tmp_path / "robot", **{"source.url": "clips/run.mp4"})
    root = tmp_path / "root"
    assert install(root, "--config", str(cfg)) == 2
    assert "source.url 'clips/run.mp4'" in capsys.readouterr().err and files_below(root) == []
    cfg = robot_config(tmp_path / "robot", **{"source.url": "/srv/clips/"})
    (root / "srv/clips").mkdir(parents=True)
    assert install(root, "--config", str(cfg)) == 0


def test_a_kept_config_that_others_may_write_is_reported_and_one_that_does_not_read_is_an_error(tmp_path, capsys):
    root = tmp_path / "root"
    assert install(root) == 0
    kept = root / "etc/edgerange/config.yaml"
    kept.chmod(0o666)
    assert install(root) == 0
    cap = capsys.readouterr()  # a warning goes to stderr, not among the steps skipped
    assert "edge service install: warning:" in cap.err and "writable by others than its owner (mode 0666)" in cap.err
    assert "writable by others" not in cap.out
    kept.write_bytes(b"link: {url: [\n\xff")
    assert install(root) == 2
    assert f"{kept}: the config kept there does not read" in capsys.readouterr().err
