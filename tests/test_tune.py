"""arrow-tune's pieces without a run: the tune section (refused keys name the key), a trial's values
set into a config, the files shipped to a worker, a trial's score, best.yaml."""

from __future__ import annotations

import io
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml

from arrowd.config import ConfigError, load_config, load_config_with
from arrowd.config.reader import load_yaml
from arrowd.config.tune import apply_overrides, value_at
from arrowd.tune import cellfiles
from arrowd.tune.study import StudySpec, score

from conftest import ROOT

TUNE_YAML = ROOT / "config" / "tune.yaml"


def cell(tmp_path: Path, tune: str, name: str = "cell.yaml") -> Path:
    p = tmp_path / name
    p.write_text(f"include: {ROOT / 'config' / 'sim.yaml'}\ntune:\n" + textwrap.indent(
        textwrap.dedent(tune), "  "))
    return p


def test_the_shipped_tune_config_loads_with_its_parameters_and_payload_variation():
    cfg = load_config(TUNE_YAML)
    paths = [p.path for p in cfg.tune.parameters]
    assert paths == ["control.extended_l1_friction.xi[4]", "control.extended_l1_friction.xi[5]",
                     "control.l1.filter_omega_n", "control.l1.lambda"]
    xi4 = cfg.tune.parameters[0]
    assert (xi4.low, xi4.high, xi4.log) == (100.0, 10000.0, True)
    assert cfg.tune.variations == ({"plant.payload.mass_kg": 2.0, "plant.payload.at_s": 10.0},)
    # a config without the section has none
    assert load_config(ROOT / "config" / "sim.yaml").tune is None


@pytest.mark.parametrize("tune, where, message", [
    ("parameters:\n  control.l1.lambdaa: {low: 1, high: 2}\n",
     "tune.parameters.control.l1.lambdaa", "unknown key"),
    ("parameters:\n  control.l1.lambda: {low: 1, high: 2, logg: true}\n",
     "tune.parameters.control.l1.lambda.logg", "unknown key"),
    ("parameters:\n  control.l1.lambda: {low: 1, high: 2}\nvariation: []\n",
     "tune.variation", "unknown key"),
    ("parameters:\n  control.l1.lambda: {low: 3, high: 2}\n",
     "tune.parameters.control.l1.lambda.high", "must be above low"),
    ("parameters:\n  control.l1.lambda: {low: 0, high: 2, log: true}\n",
     "tune.parameters.control.l1.lambda.low", "above 0"),
    ("parameters:\n  control.extended_l1.xi[7]: {low: 1, high: 2}\n",
     "tune.parameters.control.extended_l1.xi[7]", "has 4 elements"),
    ("parameters:\n  control.l1.lambda: {low: 1, high: 2}\n"
     "variations:\n  - {plant.payload.mas_kg: 2.0}\n",
     "tune.variations[0].plant.payload.mas_kg", "unknown key"),
    ("parameters:\n  control.l1.lambda: {low: -5, high: 2}\n",
     "tune.parameters.control.l1.lambda", "must be above 0"),
])
def test_a_wrong_tune_key_is_refused_naming_it(tmp_path, tune, where, message):
    with pytest.raises(ConfigError) as exc:
        load_config(cell(tmp_path, tune))
    assert f": {where}: " in str(exc.value) and message in str(exc.value)
    assert str(tmp_path / "cell.yaml") in str(exc.value)


def test_overrides_set_one_element_or_a_key_and_leave_the_file_alone():
    data = load_yaml(TUNE_YAML)._data
    over = {"control.extended_l1_friction.xi[4]": 500.0, "plant.payload.mass_kg": 2.0}
    new = apply_overrides(data, over)
    assert "tune" not in new and "tune" in data
    assert value_at(new, "control.extended_l1_friction.xi") == [50.0, 100.0, 25.0, 60.0, 500.0, 100.0]
    assert value_at(data, "control.extended_l1_friction.xi[4]") == 3000.0
    cfg = load_config_with(TUNE_YAML, over)
    np.testing.assert_array_equal(cfg.control.friction.xi, [50, 100, 25, 60, 500, 100])
    assert cfg.plant.payload_kg == 2.0
    assert cfg.tune is None
    with pytest.raises(ConfigError, match="control.l1.lambda: must be above 0"):
        load_config_with(TUNE_YAML, {"control.l1.lambda": -1.0})


def test_the_bundle_carries_the_include_chain_and_trajectories_and_loads_elsewhere(tmp_path):
    sub = tmp_path / "cells"
    sub.mkdir()
    base = sub / "base.yaml"
    base.write_text(f"include: {ROOT / 'config' / 'sim.yaml'}\ncontrol: {{l1: {{lambda: 800.0}}}}\n")
    top = sub / "top.yaml"
    top.write_text("include: base.yaml\n")
    traj = tmp_path / "t.csv"
    traj.write_bytes((ROOT / "examples" / "short.csv").read_bytes())
    cfg = load_config(top)
    b = cellfiles.collect(str(top), cfg, [str(traj)])
    names = set(b.files)
    assert {b.config, *b.trajectories} <= names and b.config.endswith("cells/top.yaml")
    assert any(n.endswith("cells/base.yaml") for n in names)
    assert any(n.endswith("arrow-drive.eds") for n in names)
    where = cellfiles.materialize(b)
    assert cellfiles.materialize(b) == where            # once per process
    moved = load_config(where / b.config)
    assert moved.control.l1.lam == 800.0
    assert (where / b.trajectories[0]).read_bytes() == traj.read_bytes()


def _spec(tmp_path, variations=()):
    class Tune:
        parameters = ()
    Tune.variations = variations
    return StudySpec(str(TUNE_YAML), Tune, "extended_l1", ("a.yaml", "b.csv"), 3, tmp_path)


def test_a_trial_scores_the_mean_rms_j_and_fails_on_any_run_not_ok(tmp_path):
    spec = _spec(tmp_path, variations=({"plant.payload.mass_kg": 2.0},))
    ok = {"status": "ok", "reason": "", "rms_j_mm": 0.01, "peak_force_n": 100.0}
    runs = [[ok, dict(ok, rms_j_mm=0.03)], [dict(ok, peak_force_n=150.0), ok]]
    assert score(spec, runs) == ("ok", "", [pytest.approx(0.015, rel=1e-12)])
    spec.objectives = ("rms_j", "peak_force")
    assert score(spec, runs) == ("ok", "", [pytest.approx(0.015, rel=1e-12), 150.0])
    runs[1][1] = {"status": "fault", "reason": "fault during homing: homing_failed: timeout"}
    status, reason, values = score(spec, runs)
    assert (status, values) == ("fault", None)
    assert reason == "v1, b.csv: fault during homing: homing_failed: timeout"


def test_best_yaml_sets_whole_vectors_over_the_config_it_includes(tmp_path):
    from arrowd.tune.outputs import write_best_yaml

    cfg = load_config(TUNE_YAML)
    spec = StudySpec(str(TUNE_YAML), cfg.tune, "extended_l1_friction", ("x.yaml",), 1,
                     tmp_path / "out")
    spec.out.mkdir()

    class Trial:
        number = 4
        values = [0.004]
        params = {"control.extended_l1_friction.xi[4]": 1234.5, "control.extended_l1_friction.xi[5]": 55.0,
                  "control.l1.filter_omega_n": 20.0, "control.l1.lambda": 900.0}
    write_best_yaml(spec, Trial, spec.out / "best.yaml")
    data = yaml.safe_load((spec.out / "best.yaml").read_text())
    assert data["control"]["extended_l1_friction"]["xi"] == [50.0, 100.0, 25.0, 60.0, 1234.5, 55.0]
    best = load_config(spec.out / "best.yaml")
    assert best.control.l1.filter_omega_n == 20.0 and best.control.l1.lam == 900.0
    np.testing.assert_array_equal(best.control.friction.xi, [50, 100, 25, 60, 1234.5, 55])


class FakePlants:
    """An executor whose plants answer at once with figures made from the trial's values (the
    study's loop, its sampler and its outputs without a run)."""

    kind, workers = "fake", 2

    def share(self, bundle):
        return bundle

    def submit(self, fn, bundle, overrides, controller):
        x = overrides.get("control.l1.lambda", 725.0)
        w = overrides.get("control.l1.filter_omega_n", 12.0)
        run = {"status": "ok", "reason": "", "rms_j_mm": 0.01 * (1000.0 / x) + 1e-4 * w,
               "rms_t_mm": 0.005, "rms_r_deg": 1e-4, "peak_force_n": 0.1 * x + w,
               "samples": 10, "estimates": {"m_p": 14.0}}
        return type("Done", (), {"result": lambda self: [run]})()


def _fake_study(tmp_path, name, objectives):
    from arrowd.tune import study as st

    cfg = load_config(TUNE_YAML)
    out = tmp_path / name
    out.mkdir()
    spec = st.StudySpec(str(TUNE_YAML), cfg.tune, "extended_l1_friction", ("x.yaml",), 6, out,
                        objectives, seed=11, storage=f"journal:{out / 'journal.log'}")
    study = st.open_study(spec)
    st.optimize(spec, FakePlants(), None, study, st.Progress(6, 0, io.StringIO()))
    return spec, study


def test_two_objectives_give_a_pareto_front_and_the_same_seed_the_same_trials(tmp_path):
    """NSGA-II on Optuna's journal file: the front is not dominated, a seed repeats its trials."""
    pytest.importorskip("matplotlib")
    from arrowd.tune import outputs

    spec, study = _fake_study(tmp_path, "a", ("rms_j", "peak_force"))
    _, again = _fake_study(tmp_path, "b", ("rms_j", "peak_force"))
    assert [t.params for t in study.trials] == [t.params for t in again.trials]
    assert len(study.trials) == 6 and all(len(t.values) == 2 for t in study.trials)
    front = study.best_trials
    assert front and all(not (o.values[0] <= f.values[0] and o.values[1] < f.values[1])
                         for f in front for o in study.trials)
    base = [FakePlants().submit(None, None, {}, "").result() for _ in spec.variations]
    text = outputs.write_all(spec, study, base)
    assert (spec.out / "pareto.png").stat().st_size > 0 and (spec.out / "best.yaml").is_file()
    assert "6 trials told, 0 failed" in text
    table = (spec.out / "trials.csv").read_text().splitlines()
    assert table[0].startswith("trial,status,reason,control.extended_l1_friction.xi[4]")
    assert "objective_peak_force" in table[0] and len(table) == 7
