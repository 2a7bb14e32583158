"""docs/configuration.md is what tools/config_reference.py generates from the parsers (``make docs``),
and the generator sees what the parsers read."""

from __future__ import annotations

import importlib.util
import sys

import pytest

from conftest import ROOT


@pytest.fixture(scope="module")
def gen():
    spec = importlib.util.spec_from_file_location("config_reference", ROOT / "tools" / "config_reference.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("config_reference", mod)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def keys(gen):
    """What the parsers read of the shipped files, the example and the probes (once per module)."""
    return gen.collect()[0]


def test_the_configuration_reference_is_generated_from_the_parsers(gen, keys):
    page = (ROOT / "docs/configuration.md").read_text()
    assert page == gen.render(keys), "docs/configuration.md differs from what the parsers give: run `make docs`"


def test_the_recorder_sees_keys_with_their_defaults_bounds_and_descriptions(gen, keys):
    rate = keys["loop.rate_hz"]
    assert rate.kind == "float" and rate.defaults == ["5000"] and rate.bounds == {"minval": 100.0,
                                                                                  "maxval": 20000.0}
    assert keys["control.controller"].choices is not None
    assert "extended_l1_friction" in keys["control.controller"].choices
    assert keys["robot.masses.platform_kg"].defaults == ["required"]
    assert keys["drives.defaults.identity.vendor_id"].guarded          # read only when present
    assert "drives.axes[].dcf" in keys and "plant.faults[].metres" in keys   # example file and probes
    doc = gen.Descriptions(gen._doc_files()).find(keys["loop.spin_us"])      # spin_s=sec.float("spin_us")
    assert doc is not None and "spin" in doc.comment
    assert gen._unit("feedback_timeout_us") == "µs" and gen._unit("n_s_per_m") == "N s/m"


def test_a_key_no_parser_reads_is_not_on_the_page(gen, keys):
    """The page holds what the parsers read, and nothing kept by hand: a key gone from the
    recording (a parser that stops reading it) is gone from the page."""
    assert "homing.range_m" in keys
    text = gen.render({k: v for k, v in keys.items() if k != "homing.range_m"})
    assert "`range_m`" not in text and "`backoff_m`" in text
