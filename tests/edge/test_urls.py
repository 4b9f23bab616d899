"""edge.urls: the one parser of URL options, and its messages naming the URL and the option."""

from __future__ import annotations

import pytest

from edge.errors import CameraError
from edge.urls import parse_url, split_query, url_scheme


@pytest.mark.parametrize("url, scheme, target, options", [
    ("sim://warehouse?seed=3&fps=0", "sim", "warehouse", {"seed": "3", "fps": "0"}),
    ("SIM://warehouse/?seed=1&seed=2", "sim", "warehouse/", {"seed": "2"}),
    ("oak://14442C10?fps=30&preset=", "oak", "14442C10", {"fps": "30", "preset": ""}),
    ("/dev/video0?sbs=1", None, "/dev/video0", {"sbs": "1"}),
    ("/data/frames", None, "/data/frames", {}),
    ("v4l2src ! video/x-raw,width=640 ! appsink", None, "v4l2src ! video/x-raw,width=640 ! appsink", {}),
])
def test_parse_url(url, scheme, target, options):
    parsed = parse_url(url)
    assert (parsed.scheme, parsed.target, parsed.options.values) == (scheme, target, options)
    assert url_scheme(url) == scheme


def test_repeated_values_are_kept_in_order():
    assert parse_url("sim://greenhouse?seeds=0-2&seeds=5").options.all("seeds") == ("0-2", "5")
    assert split_query("/folder?a=1?loop=1") == ("/folder?a=1", "loop=1")


def test_typed_getters():
    q = parse_url("sim://w?fps=2.5&seed=4&depth=&loop=0").options
    assert q.number("fps") == 2.5 and q.integer("seed") == 4 and q.number("period", 10.0) == 10.0
    assert q.flag("depth", True, empty=False) is False and q.flag("loop", True) is False


def test_unknown_option_names_the_url_the_option_and_the_accepted_ones():
    q = parse_url("sim://warehouse?colour=3&seed=1", error=CameraError).options
    with pytest.raises(CameraError, match=r"^sim://warehouse\?colour=3&seed=1: unknown option\(s\) colour "
                                          r"for a scene; accepted: fps, seed$"):
        q.check(("seed", "fps"), "a scene")


@pytest.mark.parametrize("url, getter, expected", [
    ("sim://w?fps=abc", "number", "a number"),
    ("sim://w?fps=", "number", "a number"),  # blank is an error unless `empty` is given
    ("sim://w?fps=1.5", "integer", "an integer"),
])
def test_bad_values_name_the_url_and_the_option(url, getter, expected):
    q = parse_url(url, error=CameraError).options
    with pytest.raises(CameraError, match=rf"^{url.replace('?', '[?]')}: bad option value fps='[^']*': expected {expected}$"):
        getattr(q, getter)("fps")
