"""Third-party links and frame sources install like policy plugins: an entry point names the class, the
config accepts the new kind, open_link / open_camera build it, and an unknown kind is one clear line."""

import sys
import textwrap

import pytest

from follower.config import ConfigError, parse_config
from follower.core.plugins import PluginError
from follower.links import kinds, open_link
from follower.video import camera_class


@pytest.fixture
def installed_plugin(tmp_path, monkeypatch):
    """A package `radiolink` with a link kind `radio`, installed as a distribution on sys.path."""
    (tmp_path / "radiolink.py").write_text(textwrap.dedent("""
        class RadioLink:
            def __init__(self, section, clock):
                self.section, self.clock = section, clock
    """))
    dist = tmp_path / "radiolink-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: radiolink\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[follower.links]\nradio = radiolink:RadioLink\nbroken = radiolink:Missing\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    sys.modules.pop("radiolink", None)


def test_an_installed_link_kind_is_configured_and_opened(installed_plugin):
    assert kinds()["radio"] == "radiolink:RadioLink"
    config = parse_config({"link": {"kind": "radio", "channel": 7}})
    link = open_link(config.link, clock="the clock")
    assert type(link).__name__ == "RadioLink" and link.section.channel == 7 and link.clock == "the clock"


def test_a_plugin_that_cannot_be_imported_is_one_line(installed_plugin):
    config = parse_config({"link": {"kind": "broken"}})
    with pytest.raises(PluginError, match=r"link kind 'broken' \(radiolink:Missing\) cannot be imported"):
        open_link(config.link, clock=None)


def test_unknown_kinds_name_the_known_ones():
    with pytest.raises(ConfigError, match=r"link.kind = 'pigeon': must be one of \['bebop', 'mavlink', 'sim'\]"):
        parse_config({"link": {"kind": "pigeon"}})
    with pytest.raises(PluginError, match="unknown video kind 'webcam'; known: rtsp, sdp"):
        camera_class("webcam")
