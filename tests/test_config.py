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


def test_check_validates_the_soft_plants_section_with_file_line_and_key(tmp_path, capsys):
    """The plant section is the soft plant's (sim_plant.config, through its entry point): --check
    still refuses a wrong value or an unknown key in it, naming the file, the line and the key."""
    from arrowd.daemon import main

    f = tmp_path / "sim.yaml"
    f.write_text(f"include: {ROOT / 'config' / 'sim.yaml'}\nplant:\n  encoder:\n    resoluton_m: 1.0e-7\n")
    assert main(["--config", str(f), "--check"]) == 1
    assert f"{f}:4: plant.encoder.resoluton_m: unknown key" in capsys.readouterr().err
    f.write_text(f"include: {ROOT / 'config' / 'sim.yaml'}\nplant:\n  substeps: 0\n")
    assert main(["--config", str(f), "--check"]) == 1
    assert f"{f}:3: plant.substeps:" in capsys.readouterr().err


def test_without_a_soft_plant_provider_the_plant_section_stays_raw_and_in_process_is_refused(
        monkeypatch, tmp_path, capsys):
    from arrowd import plugins
    from arrowd.config.reader import Section
    from arrowd.daemon import main

    monkeypatch.setattr(plugins, "_entry_points", lambda group: {})    # no sim_plant installed
    cfg = load_config(ROOT / "config" / "sim.yaml")
    assert isinstance(cfg.plant, Section) and cfg.loop.soft_plant == "in_process"
    with pytest.raises(ConfigError, match="loop.soft_plant: in_process: no installed package"):
        plugins.soft_plant_builder(cfg)
    assert main(["--config", str(ROOT / "config" / "sim.yaml"), "--check"]) == 1
    assert "loop.soft_plant: in_process: no installed package provides" in capsys.readouterr().err
    assert main(["--config", str(ROOT / "config" / "arrow.yaml"), "--check"]) == 0   # real drives


# ------------------------------------------------------------------ gaps that used to load silently
@pytest.mark.parametrize("mode, words", [
    ("'0777'", "never be world-writable"), ("'0662'", "never be world-writable"),
    ("'-1'", "from '0000' to '0777'"), ("'1777'", "from '0000' to '0777'"),
    ("'0440'", "read and write"), ("'rw'", "octal mode")])
def test_socket_mode_is_never_world_writable(text, mode, words):
    bad = text + f"\ndaemon:\n  socket_mode: {mode}\n"
    msg = refuse(bad, "daemon.socket_mode", words)
    assert f"cell.yaml:{line_of(bad, 'socket_mode')}:" in msg


def test_socket_mode_owner_and_group_loads(text):
    cfg = config_from_text(text + "\ndaemon:\n  socket_mode: '0640'\n", str(ROOT / "config" / "cell.yaml"))
    assert cfg.daemon.socket_mode == 0o640


def test_home_pose_outside_the_workspace(text):
    bad = text.replace("home_pose: [0.0, 0.0, -0.30, 0.0]", "home_pose: [0.0, 0.0, -0.45, 0.0]")
    msg = refuse(bad, "robot.home_pose", "inside the workspace", "z = -0.45 m is outside the workspace")
    assert f"cell.yaml:{line_of(bad, 'home_pose:')}:" in msg


def test_home_pose_the_arms_cannot_reach(text):
    bad = text.replace("home_pose: [0.0, 0.0, -0.30, 0.0]", "home_pose: [0.0, 0.0, -1.50, 0.0]")
    refuse(bad, "robot.home_pose", "cannot reach its home pose")


def test_drive_force_below_the_controller_limit(text):
    bad = text.replace("max_force_n: 650.0", "max_force_n: 500.0")
    msg = refuse(bad, "drives.defaults.max_force_n", "500 N of q1 is below control.force_limit_n 600 N")
    assert f"cell.yaml:{line_of(bad, 'max_force_n: 500.0')}:" in msg
    bad = text.replace("{name: q4, node_id: 4, bus: arrow0}", "{name: q4, node_id: 4, bus: arrow0, max_force_n: 550}")
    refuse(bad, "drives.axes[3].max_force_n", "550 N of q4")


def test_duplicate_axis_names(text):
    bad = text.replace("{name: q4, node_id: 4", "{name: q2, node_id: 4")
    msg = refuse(bad, "drives.axes[3].name", "'q2' is already used by drives.axes[1]")
    assert f"cell.yaml:{line_of(bad, 'name: q2, node_id: 4')}:" in msg


def test_one_drive_per_chain(text, config_path, tmp_path):
    """Five axes for six chains used to pass --check and fail when the cycle started."""
    from arrowd.daemon import main

    bad = text.replace("    - {name: q6, node_id: 6, bus: arrow0}\n", "")
    refuse(bad, "drives.axes", "5 axes, but the robot has 6 chains")
    f = tmp_path / "five.yaml"
    f.write_text(bad.replace("eds: arrow-drive.eds", f"eds: {config_path.parent / 'arrow-drive.eds'}"))
    assert main(["--config", str(f), "--check"]) == 1


@pytest.mark.parametrize("loop, key, words", [
    ("command_every: 1000000000", "loop.command_every", "at most 50 ms (250 cycles)"),
    ("command_every: 300", "loop.command_every", "60 ms"),
    ("status_every: 1000", "loop.status_every", "at most 100 ms (500 cycles)"),
    ("rate_hz: 1", "loop.rate_hz", "100"),
    ("rate_hz: 50000", "loop.rate_hz", "20000"),
    ("telemetry_rows: 100000000000", "loop.telemetry_rows", "16777216")])
def test_absurd_loop_settings(text, loop, key, words):
    bad = text + f"\nloop:\n  {loop}\n"
    msg = refuse(bad, key, words)
    assert f"cell.yaml:{line_of(bad, loop.split(':')[0] + ':')}:" in msg


def test_estimate_bounds_and_friction_gains_are_checked(text):
    refuse(text.replace("mass_factor: 3.0", "mass_factor: 0.5"),
           "control.estimate_bounds.mass_factor", "above 1.0")
    refuse(text.replace("xi: [50.0, 100.0, 25.0, 60.0, 3000.0, 100.0]", "xi: [1, 2, 3]"),
           "control.extended_l1_friction.xi")
    refuse(text.replace("coulomb_max_n: 25.0", "coulomb_max_n: -1"), "control.estimate_bounds.coulomb_max_n")
