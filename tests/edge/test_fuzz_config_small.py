"""A small, bounded run of benchmarks/fuzz_config.py's mutations through `edge check-config`:
no mutated config may end in a traceback or a hang, and every rejection names the file."""

from __future__ import annotations

import importlib.util
import socket
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _fuzz_module():
    spec = importlib.util.spec_from_file_location("fuzz_config", REPO / "benchmarks" / "fuzz_config.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_mutated_configs_are_accepted_or_rejected_cleanly(tmp_path):
    fuzz = _fuzz_module()
    with socket.socket() as s:  # a port for socket:// links; nothing is sent in this test
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mutants = fuzz.make_mutants(80, seed=7, sink_port=port)
    outcomes = {"accepted": 0, "rejected": 0}
    for i, (name, raw) in enumerate(mutants):
        path = tmp_path / f"m{i:03d}.yaml"
        path.write_bytes(raw)
        rc, err, _, hung = fuzz._check(path)
        assert not hung, f"#{i} {name}: check-config did not return"
        assert not isinstance(rc, BaseException) and "Traceback" not in err, f"#{i} {name}: {err}"
        assert rc in (0, 2), (name, rc, err)
        if rc == 2:
            assert err.startswith(f"{path}"), f"#{i} {name}: {err[:300]}"
            assert all(len(line) < 700 for line in err.splitlines()), f"#{i} {name}"
        outcomes["accepted" if rc == 0 else "rejected"] += 1
    assert outcomes["accepted"] > 0 and outcomes["rejected"] > 40, outcomes
