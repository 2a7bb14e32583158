"""The Foxglove/Lichtblick layout shipped in docs/ shows only channels the live view has, and
docs/live.md lists every channel."""

from __future__ import annotations

import json
import re

from arrowd.live.channels import TOPICS

from conftest import ROOT

LAYOUT = ROOT / "docs" / "arrowd-layout.json"


def test_the_layout_names_only_live_channels_and_has_the_panels():
    layout = json.loads(LAYOUT.read_text())
    kinds = {k.split("!")[0] for k in layout["configById"]}
    assert {"3D", "Plot", "RawMessages", "Log"} <= kinds
    named = set(re.findall(r'"(/[a-z_/]+)', LAYOUT.read_text()))
    assert named and {t.split(".")[0] for t in named} <= set(TOPICS)
    page = (ROOT / "docs/live.md").read_text()
    assert all(f"`{t}`" in page for t in TOPICS) and "docs/arrowd-layout.json" in page
