"""Fuzz the configuration: mutate the shipped configs and check that nothing crashes or hangs, and
that every config ``edge check-config`` accepts is one ``edge run`` runs.

Seeds: config/default.yaml, config/examples/*.yaml and a runnable variant of the default (an
uncached sim:// scene, absolute calibration path). Each mutated config (types, values, structure,
YAML tricks: aliases, tags, dates, deep nesting, non-UTF-8 bytes, ...) is written to a file and
checked in-process with ``edge check-config`` (a Python exception escaping it is a traceback; a
check that takes over 2 s is a hang). A rejected config is also written over the file of a
started service and SIGHUP-reloaded: the service must refuse it and keep its config, raising
nothing. An accepted config then runs ``edge run --frames 2 --json``
in-process; it must exit 0 and print two strict-JSON lines. Links go to ``loop://`` or to a TCP
listener this script opens (a port that is absent here, /dev/ttyUSB9, is a property of the
machine, not of the config: such configs are counted as "needs hardware absent here" and not run).

Usage: python benchmarks/fuzz_config.py [--n 400] [--seed 0] [--max-runs N] [--verbose]
Prints: configs tried, accepted, tracebacks, hangs over 2 s, reloads, runs, accepted-then-failed-at-run.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import logging
import random
import signal
import socket
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from edge import cli  # noqa: E402
from edge.config import load_config  # noqa: E402
from edge.service import Service  # noqa: E402

HANG_S = 2.0
RUN_TIMEOUT_S = 120


# ----- a TCP peer for socket:// links ------------------------------------------------------------
class _Sink:
    """Accepts connections on 127.0.0.1 and discards what arrives."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.port = self.sock.getsockname()[1]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            conn, _ = self.sock.accept()
            threading.Thread(target=self._drain, args=(conn,), daemon=True).start()

    @staticmethod
    def _drain(conn: socket.socket) -> None:
        with conn:
            while conn.recv(65536):
                pass


# ----- seeds and mutations -----------------------------------------------------------------------
def _seeds() -> list[tuple[str, dict]]:
    seeds = []
    for path in [REPO / "config" / "default.yaml", *sorted((REPO / "config" / "examples").glob("*.yaml"))]:
        data = yaml.safe_load(path.read_text())
        data.setdefault("camera", {})
        if isinstance(data["camera"].get("intrinsics"), str):
            data["camera"]["intrinsics"] = str((path.parent / data["camera"]["intrinsics"]).resolve())
        seeds.append((path.name, data))
    runnable = copy.deepcopy(seeds[0][1])
    runnable["source"]["url"] = "sim://warehouse?fps=0&seed=3"
    seeds.append(("runnable", runnable))
    return seeds


def _leaves(node, path=()):
    if isinstance(node, dict):
        if not node:
            yield path
        for k, v in node.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(node, list) and node:
        for i, v in enumerate(node):
            yield from _leaves(v, path + (i,))
    else:
        yield path


def _set(data, path, value):
    node = data
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value


def _delete(data, path):
    node = data
    for p in path[:-1]:
        node = node[p]
    del node[path[-1]]


def _get(data, path):
    node = data
    for p in path:
        node = node[p]
    return node


NUMBERS = [0, -1, 1, 2, 7, 32, 100, 255, 256, 640, 10**6, 2**31, 2**64, 10**20, 0.0, -0.5, 0.5, 0.999, 1.5, 30.0,
           1e-300, 1e300, 9.2e18, 1e19, float("nan"), float("inf"), -float("inf")]
STRINGS = ["", "x", "tomato", "sim://moon", "sim://warehouse?period=nan&fps=inf", "/etc/passwd", "/dev/null",
           "../x.yaml", "2001-13-45", "ÿ€漢字", "a" * 5000, "loop://", "lop://", "socket://127.0.0.1:1",
           "/dev/ttyUSB9", "INFO", "debug", "binary", "text", "known_size", "sphere"]
#: Values each known key may take, in range and out of it (so mutants are accepted often enough).
KEY_VALUES = {
    ("source", "url"): ["sim://warehouse", "sim://greenhouse?seed=2", "sim://warehouse?fps=0&stereo=0.06",
                        "sim://greenhouse?depth=1&fps=0", "sim://warehouse?motion=agv&fps=0", "sim://greenhouse?cache=1&period=2",
                        "sim://warehouse?fps=-1", "sim://warehouse?seed=-3", "sim://warehouse?cache=1&period=86400",
                        "sim://warehouse?colour=3", "sim://", "oak://", "rtsp://", "0", "/dev/video9", "missing.mp4"],
    ("source", "width"): [320, 1280, 0, -1, 99999, 641, None],
    ("source", "height"): [240, 960, 0, 481, None],
    ("source", "fps"): [1.0, 15, 30.0, 0, 1e19, None],
    ("source", "fourcc"): ["MJPG", "YUYV", "MJ", None],
    ("camera", "mount", "z_m"): [0.0, 0.6, 1.2, -0.1, 100.5, 9.2e18],
    ("camera", "mount", "pitch_deg"): [0.0, 8.0, 45.0, 90.0, 179.0, 181.0, -30.0],
    ("camera", "mount", "x_m"): [0.2, -0.3, 99.0, 9.2e18],
    ("camera", "stereo"): [None, {"rectified": True, "baseline_m": 0.06}, {"rectified": False}, {"baseline_m": -1}],
    ("detector", "confidence"): [0.1, 0.5, 0.99, 1.0, 1.5, -0.1],
    ("detector", "iou"): [0.3, 0.7, 1.0, 2.0],
    ("detector", "imgsz"): [320, [256, 320], [448, 608], [7, 13], [320, 330], [64, 64], 0, [32, 4096], [4096, 4096]],
    ("detector", "names"): [["tomato", "label", "box"], ["box", "label", "tomato"], ["tomato"], [], ["a", "a"],
                            [f"c{i}" for i in range(300)]],
    ("detector", "max_detections"): [1, 10, 1000, 1001, 0],
    ("detector", "threads"): [1, 2, 0, 4096, None],
    ("detector", "layout"): ["v8", "v5", "end2end", "v11", None],
    ("detector", "class_confidence"): [{"tomato": 0.5}, {"tomato": 2.0}, {"nope": 0.5}, {}],
    ("link", "url"): ["loop://", "SINK", "lop://", "socket://localhost", "/dev/ttyUSB9", "spy://loop://"],
    ("link", "baudrate"): [9600, 115200, 921600, 12_000_000, 49, 10**20],
    ("link", "protocol"): ["binary", "text", "mavlink"],
    ("link", "heartbeat_hz"): [0.1, 2.0, 50.0, 100.0, 0.05, 1000.0],
    ("link", "max_targets"): [0, 1, 8, 255, 256],
    ("link", "queue_packets"): [1, 64, 10_000, 0, 10**9],
    ("link", "max_age_s"): [0.1, 5.0, 60.0, 0.0, 1e9],
    ("pipeline", "max_fps"): [0.5, 5.0, 30.0, 1000.0, 1e-300, 0, None],
    ("pipeline", "overlap"): [True, False, "yes"],
    ("pipeline", "tracking"): [{"enabled": False}, {"filter": False}, {"send": "raw"}, {"predict_to_send": True},
                               {"low_confidence": 0.9}, {"max_missed": 0}, {"gate_chi2": 0}],
    ("service", "status_interval_s"): [0.1, 10.0, 86400.0, 0.0, 1e12],
    ("service", "watchdog"): [True, False],
    ("log", "level"): ["debug", "INFO", "WARNING", "ERROR", "VERBOSE"],
    ("ranging", "tomato"): [{"method": "known_size", "shape": "sphere", "width_m": 0.07},
                            {"method": ["known_size", "ground_plane"], "shape": "sphere", "width_m": 0.07},
                            {"method": "stereo"}, {"method": "depth_map"}, {"method": "ground_plane", "max_range_m": 5.0},
                            {"method": "known_size", "width_m": 1e9}, {"method": "pnp", "width_m": 0.1, "height_m": 0.05}],
    ("ranging", "box"): [{"method": "ground_plane"}, {"method": "known_size", "shape": "cuboid", "width_m": 0.4,
                         "height_m": 0.3, "depth_m": 0.3}, {"method": "row_curve"}, None],
}

TEXT_TRICKS = [
    "zz: 2024-02-30\n",
    "detector:\n  names: !!set {tomato, label, box}\n",
    "detector:\n  confidence: !!float abc\n",
    "detector:\n  max_detections: !!int abc\n",
    "detector:\n  max_detections: " + "9" * 4301 + "\n",
    "x: " + "[" * 1000 + "\n",
    "x: " + "{a: " * 1000 + "\n",
    "detector:\n  model: " + "m" * 100_000 + "\n",
    "detector:\n  names: [2024-02-03, 12:30:00]\n",
    "detector:\n  confidence: !!binary aGVsbG8=\n",
    "detector:\n  confidence: !!python/object:os.system {}\n",
    "detector:\n  confidence: .nan\n",
    "detector:\n  confidence: .inf\n",
    "---\nsource: {}\n---\nlink: {}\n",
    "detector:\n\tconfidence: 0.3\n",
    "source:\n  url: sim://warehouse\nsource:\n  url: sim://greenhouse\n",
    "a: &a [1, 2]\nb: *a\n",
    "detector:\n  confidence: *undefined\n",
    "base: &b {method: known_size, width_m: 0.1}\nranging:\n  label: {<<: *b}\n",
    "ranging:\n  label: {<<: [1, 2]}\n",
    "link: &l {url: loop://}\n",
    "detector:\n  names: &n [tomato, label, box]\n  class_confidence: {*n : 0.3}\n",
    "\ufeffsource: {}\n",
    "detector: {confidence: 0.3, confidence: 0.4}\n",
    "? [a, b]\n: 1\n",
    "detector:\n  names: [" + ", ".join(f"c{i}" for i in range(20_000)) + "]\n",
]


def _alias_bomb(levels: int) -> str:
    lines = ['l0: &l0 "lol"']
    for i in range(1, levels + 1):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]")
    return "\n".join(lines) + f"\ndetector:\n  confidence: *l{levels}\n"


def _mutate_data(rng: random.Random, data: dict, sink_port: int) -> tuple[str, dict]:
    kind = rng.choice(["key_value", "key_value", "key_value", "type", "number", "string", "delete", "unknown_key",
                       "structure", "key_value_twice"])
    leaves = list(_leaves(data))
    if kind in ("key_value", "key_value_twice"):
        for _ in range(2 if kind == "key_value_twice" else 1):
            key = rng.choice(list(KEY_VALUES))
            value = copy.deepcopy(rng.choice(KEY_VALUES[key]))
            if value == "SINK":
                value = f"socket://127.0.0.1:{sink_port}"
            node = data
            for p in key[:-1]:
                if not isinstance(node.get(p), dict):
                    node[p] = {}
                node = node[p]
            node[key[-1]] = value
        return kind, data
    path = rng.choice(leaves)
    if not path:
        return "empty", {}
    if kind == "type":
        _set(data, path, rng.choice([None, True, "text", 3, 2.5, [1, 2], {"a": 1}, [], {}]))
    elif kind == "number":
        _set(data, path, rng.choice(NUMBERS))
    elif kind == "string":
        _set(data, path, rng.choice(STRINGS))
    elif kind == "delete":
        _delete(data, path)
    elif kind == "unknown_key":
        parent = _get(data, path[:-1]) if len(path) > 1 else data
        if isinstance(parent, dict):
            parent[str(path[-1]) + rng.choice(["s", "_", "x"])] = 1
    else:  # structure: wrap a section in a list, nest it, or make it a scalar
        section = rng.choice(list(data))
        data[section] = rng.choice([[data[section]], {"inner": data[section]}, "none", 0, None])
    return kind, data


def _dump(data: dict) -> str:
    return yaml.safe_dump(data, sort_keys=False, allow_unicode=True)


def make_mutants(n: int, seed: int, sink_port: int) -> list[tuple[str, bytes]]:
    rng = random.Random(seed)
    seeds = _seeds()
    out: list[tuple[str, bytes]] = []
    for i in range(n):
        name, base = seeds[rng.randrange(len(seeds))] if i % 3 else seeds[-1]  # a third from the runnable seed
        data = copy.deepcopy(base)
        r = rng.random()
        if r < 0.15:
            trick = rng.choice(TEXT_TRICKS + [_alias_bomb(rng.randint(3, 8))])
            out.append((f"{name}+yaml_trick", (_dump(data) + trick).encode()))
        elif r < 0.2:
            text = _dump(data).encode()
            pos = rng.randrange(len(text))
            raw = text[:pos] + rng.choice([b"\xff", b"\xc3\x28", b"\x00", b"\t", b": ", b"- ", b"&a ", b"*a", b"!!"]) + text[pos:]
            out.append((f"{name}+bytes", raw))
        else:
            kinds = []
            for _ in range(rng.choice([1, 1, 2, 3])):
                kind, data = _mutate_data(rng, data, sink_port)
                kinds.append(kind)
            out.append((f"{name}+{'+'.join(kinds)}", _dump(data).encode()))
    return out


# ----- running -----------------------------------------------------------------------------------
class _Timeout(Exception):
    pass


def _quiet_cli(argv: list[str]) -> tuple[object, str, str]:
    """``cli.main(argv)``: (exit code or the exception it raised, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc: object = cli.main(argv)
        except _Timeout:
            raise
        except BaseException as exc:  # noqa: BLE001 - an escaping exception is what this counts
            rc = exc
            err.write(traceback.format_exc())
    logging.getLogger().handlers[:] = []  # `edge run` installed its own
    return rc, out.getvalue(), err.getvalue()


def _check(path: Path) -> tuple[object, str, float, bool]:
    box: dict = {}

    def go():
        box["r"] = _quiet_cli(["check-config", str(path)])

    t0 = time.perf_counter()
    t = threading.Thread(target=go, daemon=True)
    t.start()
    t.join(30.0)
    dt = time.perf_counter() - t0
    if t.is_alive():
        return "hang", "", dt, True
    rc, _, err = box["r"]
    return rc, err, dt, False


def _needs_absent_hardware(path: Path) -> bool:
    cfg = load_config(path)
    return not cfg.source.url.startswith("sim://") or cfg.link.url.startswith("/dev/")


def _run(path: Path) -> tuple[bool, str]:
    def alarm(_signum, _frame):
        raise _Timeout()

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(RUN_TIMEOUT_S)
    try:
        rc, out, err = _quiet_cli(["run", "--config", str(path), "--frames", "2", "--json", "--log-level", "ERROR"])
    except _Timeout:
        return False, f"no result within {RUN_TIMEOUT_S} s"
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    if rc != 0:
        return False, f"exit {rc!r}: {err.strip()[-600:]}"
    lines = out.splitlines()
    try:
        parsed = [json.loads(line, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c))) for line in lines]
    except ValueError as exc:
        return False, f"not strict JSON: {exc}"
    if len(parsed) != 2:
        return False, f"{len(parsed)} JSON lines, expected 2"
    return True, ""


class _Reloader:
    """A service built from the runnable seed (not running its loop): each rejected mutant is
    written over its config file and SIGHUP-reloaded; the reload must be refused, the old config
    kept, nothing raised."""

    def __init__(self, tmp: Path) -> None:
        self.path = tmp / "service.yaml"
        self.good = _dump(_seeds()[-1][1]).encode()
        self.path.write_bytes(self.good)
        self.service = Service(self.path, watchdog_s=None)
        self.service.start()
        self.config = self.service.config

    def reload(self, raw: bytes) -> str:
        self.path.write_bytes(raw)
        try:
            with contextlib.redirect_stderr(io.StringIO()):
                ok = self.service.reload()
        except BaseException as exc:  # noqa: BLE001 - what this counts
            return f"raised {type(exc).__name__}: {exc}"
        finally:
            self.path.write_bytes(self.good)
        if ok or self.service.config is not self.config:
            return "accepted a config check-config rejects"
        return ""

    def close(self) -> None:
        self.service.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=400, help="mutated configs to try (default 400)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-runs", type=int, default=None, help="run at most this many distinct accepted configs")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args(argv)

    sink = _Sink()
    mutants = make_mutants(args.n, args.seed, sink.port)
    counts = dict(tried=0, accepted=0, tracebacks=0, hangs=0, runs=0, run_failed=0, hardware=0, duplicates=0)
    check_s: list[float] = []
    problems: list[str] = []
    seen_configs: list = []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fuzz-config-") as tmp:
        logging.getLogger().setLevel(logging.CRITICAL)  # the reloads' rejections are expected
        reloader = _Reloader(Path(tmp))
        counts["reloads"] = counts["reload_failed"] = 0
        for i, (name, raw) in enumerate(mutants):
            path = Path(tmp) / f"m{i:04d}.yaml"
            path.write_bytes(raw)
            counts["tried"] += 1
            rc, err, dt, hung = _check(path)
            check_s.append(dt)
            if hung or dt > HANG_S:
                counts["hangs"] += 1
                problems.append(f"hang {dt:.1f} s: #{i} {name}")
                continue
            if isinstance(rc, BaseException) or "Traceback" in err:
                counts["tracebacks"] += 1
                problems.append(f"traceback: #{i} {name}: {err.strip().splitlines()[-1] if err.strip() else rc!r}")
                continue
            if rc != 0:
                if args.verbose:
                    print(f"#{i} {name}: rejected: {err.strip().splitlines()[0][:160] if err.strip() else rc}")
                counts["reloads"] += 1
                why = reloader.reload(raw)
                if why:
                    counts["reload_failed"] += 1
                    problems.append(f"reload: #{i} {name}: {why}")
                continue
            counts["accepted"] += 1
            if _needs_absent_hardware(path):
                counts["hardware"] += 1
                continue
            cfg = load_config(path)
            if cfg in seen_configs:
                counts["duplicates"] += 1
                continue
            seen_configs.append(cfg)
            if args.max_runs is not None and counts["runs"] >= args.max_runs:
                continue
            counts["runs"] += 1
            ok, why = _run(path)
            if args.verbose:
                print(f"#{i} {name}: accepted, run {'ok' if ok else 'FAILED: ' + why}")
            if not ok:
                counts["run_failed"] += 1
                problems.append(f"accepted then failed at run: #{i} {name}: {why}")
        reloader.close()
    check_s.sort()
    print(f"configs tried:                 {counts['tried']}")
    print(f"accepted by check-config:      {counts['accepted']} "
          f"({counts['hardware']} need hardware absent here, {counts['duplicates']} repeat an earlier config)")
    print(f"tracebacks:                    {counts['tracebacks']}")
    print(f"hangs over {HANG_S:g} s:              {counts['hangs']}")
    print(f"SIGHUP reloads of rejected:    {counts['reloads']}, not refused cleanly: {counts['reload_failed']}")
    print(f"edge run --frames 2:           {counts['runs']} distinct accepted configs run")
    print(f"accepted-then-failed-at-run:   {counts['run_failed']}")
    print(f"check-config time:             median {check_s[len(check_s) // 2] * 1000:.0f} ms, "
          f"max {check_s[-1] * 1000:.0f} ms; total {time.perf_counter() - t_start:.0f} s")
    for p in problems:
        print("  " + p)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
