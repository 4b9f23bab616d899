"""``link.wire_version``: validated, and what the loop's encoder sends."""

from __future__ import annotations

from pathlib import Path

import pytest
import wire_spec

from edge.app import build_encoder
from edge.config import parse_config
from edge.errors import ConfigError


def _config(**link):
    return parse_config({"link": link}, source="c.yaml", base_dir=Path("."), check_files=False)


@pytest.mark.parametrize(
    "value,message",
    [(3, "link.wire_version: 3 is not between 1 and 2"), (0, "link.wire_version: 0 is not between 1 and 2"),
     (True, "link.wire_version: expected an integer, got boolean True"),
     ("2", "link.wire_version: expected an integer, got string '2'"),
     (2.0, "link.wire_version: expected an integer")],
)
def test_bad_values_name_the_key(value, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        _config(wire_version=value)


@pytest.mark.parametrize("link,version", [({}, 2), ({"wire_version": 2}, 2), ({"wire_version": 1}, 1)])
def test_the_encoder_sends_the_configured_version(link, version):
    encoder = build_encoder(_config(**link))
    for packet in (encoder.targets(3, 4, []), encoder.heartbeat(5, 6, 15, 30.0, 10.0, 0)):
        d = wire_spec.decode(packet)
        assert (d["version"], d["body_len"]) == (version, {1: 11, 2: 15}[version] if d["type"] == 1
                                                 else {1: 18, 2: 22}[version])


def test_text_ignores_the_wire_version():
    encoder = build_encoder(_config(protocol="text", wire_version=1))
    assert encoder.heartbeat(13, 500, 15, 29.8, 31, 0) == b"$EDGH,13,500,15,298,31,0*83AE\r\n"
