"""CSV run files that open anywhere: the header row on line 1 (numpy and pandas read the file as
written), the metadata in the ``FILE.csv.json`` sidecar, and the layout before the sidecar
(``# key: json`` lines above the header, tests/fixtures/run-before-sidecar.csv) still read by
``load_run`` and ``arrowctl report``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from arrowd.cli import main as arrowctl_main
from arrowd.cli.calls import CommandFailed
from arrowd.cli.run import fetch_record
from arrowd.telemetry import DEFAULT_LAYOUT as L, TelemetryRing, TelemetryWriter, load_run, save_run
from arrowd.telemetry.formats import sidecar_path

OLD_LAYOUT = Path(__file__).parent / "fixtures" / "run-before-sidecar.csv"


@pytest.fixture
def rows():
    rng = np.random.default_rng(3)
    data = rng.normal(size=(25, L.width))
    data[:, L["t"]] = (np.arange(25) * 2e-4)[:, None]
    data[3, L["q"]] = np.nan                      # a NaN cell reads back as NaN everywhere
    return data


def test_numpy_reads_a_csv_recording_as_written(tmp_path, rows):
    path = save_run(tmp_path / "run.csv", rows, L, {"controller": "pd"})
    table = np.genfromtxt(path, names=True, delimiter=",")
    assert table.dtype.names == L.columns
    assert table.shape == (25,)
    for name in ("t", "q1", "qd6", "est_coulomb", "cycle"):
        np.testing.assert_array_equal(table[name], rows[:, L.index[name]])
    meta = json.loads(sidecar_path(path).read_text())
    assert (meta["format"], meta["rows"], meta["controller"]) == ("arrowd-run", 25, "pd")
    assert meta["groups"]["q"] == [1, 7]


def test_pandas_reads_a_csv_recording_as_written(tmp_path, rows):
    pd = pytest.importorskip("pandas")
    path = save_run(tmp_path / "run.csv", rows, L)
    frame = pd.read_csv(path)
    assert tuple(frame.columns) == L.columns
    np.testing.assert_array_equal(frame.to_numpy(), rows)


def test_a_recording_writes_its_sidecar_and_never_replaces_one(tmp_path):
    with TelemetryRing.create(L, capacity=64) as ring:
        w = TelemetryWriter(ring, L)
        w.start(tmp_path / "rec.csv", {"controller": "l1"})
        for i in range(10):
            ring.write(np.full(L.width, float(i)))
        res = w.stop(fault={"kind": "following_error"})
        assert (res.rows, res.error) == (10, None)
        lines = (tmp_path / "rec.csv").read_text().splitlines()
        assert lines[0] == L.header and len(lines) == 11
        meta = json.loads((tmp_path / "rec.csv.json").read_text())
        assert meta["fault"] == {"kind": "following_error"} and meta["controller"] == "l1"
        assert meta["rows"] == 10 and meta["dropped_rows"] == 0
        assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.csv", "rec.csv.json"]
        # a sidecar already there (another run's) refuses the recording before anything is made
        (tmp_path / "next.csv.json").write_text("{}")
        with pytest.raises(FileExistsError, match=r"next\.csv\.json exists"):
            w.start(tmp_path / "next.csv")
        assert not w.recording and not (tmp_path / "next.csv").exists()


def test_a_csv_that_cannot_be_published_takes_its_sidecar_with_it(tmp_path, rows):
    (tmp_path / "taken.csv").write_text("someone else's\n")
    with pytest.raises(FileExistsError):
        save_run(tmp_path / "taken.csv", rows, L, overwrite=False)
    assert (tmp_path / "taken.csv").read_text() == "someone else's\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken.csv"]


def test_a_csv_without_its_sidecar_still_loads(tmp_path, rows):
    path = save_run(tmp_path / "run.csv", rows, L)
    sidecar_path(path).unlink()
    run = load_run(path)
    assert run.meta == {} and run.columns == L.columns
    np.testing.assert_array_equal(run["q"], rows[:, L["q"]])       # the groups from the names
    (tmp_path / "bad.csv").write_text(L.header + "\n")
    (tmp_path / "bad.csv.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"bad\.csv\.json: not the metadata of a run file"):
        load_run(tmp_path / "bad.csv")


def test_the_layout_before_the_sidecar_still_loads():
    assert OLD_LAYOUT.read_text().startswith('# format: "arrowd-run"\n')
    run = load_run(OLD_LAYOUT)
    assert run.meta["format"] == "arrowd-run" and run.meta["rows"] == 20
    assert run.meta["controller"] == "extended_l1" and run.meta["fault"] is None
    assert run.columns == L.columns and run.data.shape == (20, L.width)
    np.testing.assert_allclose(run["q"], run["qd"] - 1e-5, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(run["cycle"], np.arange(20) * 25)


@pytest.mark.parametrize("layout", ["sidecar", "before the sidecar"])
def test_report_reads_both_layouts(tmp_path, capsys, model, layout):
    path = OLD_LAYOUT
    if layout == "sidecar":
        old = load_run(OLD_LAYOUT)
        kept = {k: v for k, v in old.meta.items() if k not in ("format", "version", "rows", "groups")}
        path = save_run(tmp_path / "run.csv", old.data, L, kept)
        assert path.read_text().startswith("t,q1,")
    assert arrowctl_main(["--json", "report", str(path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rms_j_mm"] == pytest.approx(math.sqrt(6) * 0.01, rel=1e-6)    # 0.01 mm per joint
    assert (out["rows"], out["controller"], out["dropped_rows"]) == (20, "extended_l1", 0)
    assert out["estimates_final"] == pytest.approx(dict(zip(("m_as", "m_ap", "m_p", "I_p"),
                                                             model.theta_true)))


def test_run_record_copies_the_sidecar_with_the_csv(tmp_path, rows):
    theirs = save_run(tmp_path / "daemon" / "r.csv", rows, L, {"controller": "pd"})
    out = tmp_path / "mine" / "r.csv"
    result = {"record": str(theirs)}
    fetch_record(result, {"last_record": {"path": str(theirs)}}, out)
    assert out.read_bytes() == theirs.read_bytes()
    assert sidecar_path(out).read_bytes() == sidecar_path(theirs).read_bytes()
    assert result == {"record": str(out), "daemon_record": str(theirs)}
    assert sorted(p.name for p in out.parent.iterdir()) == ["r.csv", "r.csv.json"]
    np.testing.assert_array_equal(load_run(out).data, rows)
    with pytest.raises(CommandFailed, match="was not recorded"):
        fetch_record({"record": str(theirs)}, {"last_record": {"path": "other.csv"}}, out)
