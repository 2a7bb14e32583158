"""Configuration errors: one test per kind of mistake, each naming the file, the line and the key."""

import re

import numpy as np
import pytest

from arrowd.config import config_from_text, load_config
from arrowd.errors import ConfigError
from conftest import ROOT


@pytest.fixture(scope="module")
def text(config_path):
    return config_path.read_text()


def line_of(text, needle):
    for i, line in enumerate(text.splitlines(), 1):
        if needle in line:
            return i
    raise AssertionError(needle)


def refuse(text, *expected):
    with pytest.raises(ConfigError) as err:
        # a source beside config/arrow.yaml, so relative paths in the file (the EDS) resolve
        config_from_text(text, str(ROOT / "config" / "cell.yaml"))
    msg = str(err.value)
    for piece in expected:
        assert piece in msg, msg
    return msg


def test_shipped_config_loads(config_path):
    cfg = load_config(config_path)
    assert cfg.robot.n_joints == 6
    assert cfg.control.l1.lam == 725.0 and cfg.control.l1.adaptation_gain == 1e6
    assert cfg.control.output_unit_n == 10.0
    np.testing.assert_array_equal(cfg.robot.home_pose, [0, 0, -0.30, 0])


def test_wrong_type_names_key_and_line(text):
    bad = text.replace("lambda: 725.0", "lambda: fast")
    msg = refuse(bad, "control.l1.lambda", "expected a number", "'fast'")
    assert f"cell.yaml:{line_of(bad, 'lambda: fast')}:" in msg.split(" ")[0]


def test_missing_key(text):
    bad = re.sub(r"\n    k: 5765.0[^\n]*", "", text)
    refuse(bad, "control.l1.k: missing required key 'k'")


def test_unknown_key_is_a_typo(text):
    bad = text.replace("kd: 235.0", "kd_gian: 235.0")
    refuse(bad, "control.pd.kd: missing required key 'kd'", "'kd_gian': a typo?")
    bad = text.replace("    kd: 235.0", "    kd: 235.0\n    kd_gian: 1.0")
    refuse(bad, "control.pd.kd_gian", "unknown key", f"cell.yaml:{line_of(bad, 'kd_gian')}")


def test_unknown_section(text):
    refuse(text + "\nrobto:\n  x: 1\n", "robto", "unknown section")


def test_vector_of_wrong_shape(text):
    bad = text.replace("home_pose: [0.0, 0.0, -0.30, 0.0]", "home_pose: [0.0, 0.0, -0.30]")
    refuse(bad, "robot.home_pose", "expected shape (4,)", "got shape (3,)")
    bad = text.replace("attach_m: [ 0.10, -0.10, 0.00]", "attach_m: [[0.10, -0.10, 0.00]]", 1)
    refuse(bad, "robot.chains[0].attach_m", "expected shape (3,)")


def test_non_positive_mass(text):
    bad = text.replace("platform_kg: 9.2", "platform_kg: -9.2")
    refuse(bad, "robot.masses.platform_kg", "must be above 0.0", "got -9.2",
           f"cell.yaml:{line_of(bad, 'platform_kg: -9.2')}")
    bad = text.replace("carriage_kg: 9.7", "carriage_kg: 0")
    refuse(bad, "robot.masses.carriage_kg", "must be above 0.0")


def test_choice_out_of_set(text):
    refuse(text.replace("controller: extended_l1", "controller: l2"), "control.controller", "'l2'", "'pd'")
    refuse(text.replace("rail: left,  arm: simple", "rail: middle,  arm: simple", 1),
           "robot.chains[0].rail", "'middle'")


def test_branch_sign(text):
    refuse(text.replace("branch: +1}", "branch: 2}", 1), "robot.chains[0].branch", "+1 or -1")


def test_range_order(text):
    refuse(text.replace("x_m: [-0.40, 0.40]", "x_m: [0.40, -0.40]"), "robot.workspace.x_m", "low < high")


def test_hurwitz_a_m(text):
    refuse(text.replace("a_m: -235.0", "a_m: 235.0"), "control.l1.a_m", "must be below 0")


def test_yaml_syntax_error_names_the_line(text):
    bad = text.replace("gravity_m_s2: 9.81", "gravity_m_s2: [9.81")
    refuse(bad, "cell.yaml:", "not valid YAML")


def test_duplicate_key(text):
    bad = text.replace("    kd: 235.0", "    kd: 235.0\n    kd: 236.0")
    refuse(bad, "duplicate key 'kd'")


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.yaml")


def test_check_command_validates(config_path, tmp_path):
    from arrowd.daemon import main

    assert main(["--config", str(config_path), "--check"]) == 0
    bad = tmp_path / "bad.yaml"
    bad.write_text(config_path.read_text().replace("simple_arm_kg: 1.4", "simple_arm_kg: heavy"))
    assert main(["--config", str(bad), "--check"]) == 1
