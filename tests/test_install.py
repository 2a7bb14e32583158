"""The shipped files and an installed wheel working outside the repository.

The install test follows docs/install.md: build the wheel (``pip wheel``) from a
copy of the repository's files as a fresh clone has them, install
it into a fresh virtual environment, write a cell's configuration with ``arrowd --print-config``,
``arrowd --check`` it and run the demo, all in a directory outside the tree.  The fresh venv gets
only the wheel (``pip install --no-deps --no-index``); its dependencies (numpy, scipy, numba,
python-can, canopen, PyYAML) come from this test's own environment through one ``.pth`` line, so
nothing is downloaded and no 300 MB of wheels are copied (``--system-site-packages`` would not do:
the base interpreter has no python-can or canopen).  A ``.pth`` line only appends that directory:
its own ``.pth`` files (the editable install of the tree) are not run, and the test checks that
arrowd, drivers and sim_plant are imported from the fresh venv.
"""

from __future__ import annotations

import importlib
import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from arrowd import shipped

from conftest import ROOT

SHORT_MOVES = """moves:
  - {to: [0.03, 0.01, -0.29, 4], duration: 0.25}
  - {to: [0.00, 0.00, -0.30, 0], duration: 0.25, rest: 0.1}
"""


# ------------------------------------------------------------------ shipped files in the tree
def test_shipped_files_are_the_repositorys_config_and_examples():
    assert shipped.names("config") == sorted(p.name for p in (ROOT / "config").iterdir()
                                             if p.suffix in (".yaml", ".eds"))
    assert shipped.configs() == ["arrow.yaml", "cell-6bus-fd.yaml", "sim-rt.yaml", "sim.yaml", "tune.yaml",
                                 "vcan.yaml"]
    assert shipped.path("sim.yaml").read_text() == (ROOT / "config" / "sim.yaml").read_text()
    assert shipped.path("reference.yaml", "examples").samefile(ROOT / "examples" / "reference.yaml")
    with pytest.raises(FileNotFoundError, match=r"no shipped config file 'nope.yaml' \(shipped: arrow-drive.eds, arrow.yaml"):
        shipped.path("nope.yaml")


def test_drivers_default_eds_is_inside_the_drivers_package():
    from drivers.master import DEFAULT_EDS

    assert Path(DEFAULT_EDS).parent == Path(importlib.import_module("drivers").__file__).parent
    assert Path(DEFAULT_EDS).read_text() == (ROOT / "config" / "arrow-drive.eds").read_text()


def test_resolve_prefers_the_file_next_to_the_config(tmp_path):
    cfg = tmp_path / "cell.yaml"
    assert shipped.resolve("arrow-drive.eds", cfg) == shipped.path("arrow-drive.eds")
    (tmp_path / "arrow-drive.eds").write_text("x")
    assert shipped.resolve("arrow-drive.eds", cfg) == tmp_path / "arrow-drive.eds"
    assert shipped.resolve("sub/arrow-drive.eds", cfg) is None        # a relative path is never shipped
    assert shipped.resolve("nothing.eds", cfg) is None


def test_a_printed_config_works_alone_with_the_shipped_eds_and_include(tmp_path):
    from arrowd.config import load_config

    for name in ("arrow.yaml", "sim.yaml"):
        p = subprocess.run([sys.executable, "-m", "arrowd", "--print-config", name],
                           capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert p.returncode == 0 and p.stdout == (ROOT / "config" / name).read_text()
        (tmp_path / name).write_text(p.stdout)
    cell = tmp_path / "cell.yaml"
    cell.write_text("include: sim.yaml\n")                       # the local copy, which includes arrow.yaml
    cfg = load_config(cell)
    assert cfg.drives.eds == str(shipped.path("arrow-drive.eds"))   # no EDS next to it: the shipped one
    (tmp_path / "arrow-drive.eds").write_text(shipped.text("arrow-drive.eds"))
    assert load_config(cell).drives.eds == str(tmp_path / "arrow-drive.eds")   # next to the config wins
    (tmp_path / "arrow.yaml").unlink()
    assert load_config(cell).robot is not None                   # include falls back to the shipped one
    cell.write_text("include: nope.yaml\n")
    from arrowd.errors import ConfigError
    with pytest.raises(ConfigError, match=r"cell.yaml:1: include: no such file 'nope.yaml' \(neither next "
                                          r"to this file nor a shipped configuration\)"):
        load_config(cell)


def test_print_config_lists_and_refuses_unknown_names(tmp_path):
    p = subprocess.run([sys.executable, "-m", "arrowd", "--print-config"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0 and "  sim-rt.yaml\n" in p.stdout and "  arrow-drive.eds\n" in p.stdout
    p = subprocess.run([sys.executable, "-m", "arrowd", "--print-config", "cell.yaml"], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 1 and "arrowd: --print-config: no shipped config file 'cell.yaml'" in p.stderr
    p = subprocess.run([sys.executable, "-m", "arrowd"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--config" in p.stderr


# ------------------------------------------------------------------ the wheel, outside the tree
def _dependency_dirs() -> list[str]:
    dirs = []
    for mod in ("numpy", "scipy", "numba", "llvmlite", "yaml", "can", "canopen", "msgpack", "matplotlib"):
        try:
            m = importlib.import_module(mod)
        except ImportError:
            continue
        d = str(Path(m.__file__).resolve().parents[1])
        if d not in dirs:
            dirs.append(d)
    return dirs


def _fresh_copy(dest: Path) -> Path:
    """The repository's files as a fresh clone has them (tracked and new ones, links kept as links),
    so the wheel is built from nothing but them (no build/ left over in the tree)."""
    names = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split("\n")
    for name in filter(None, names):
        src, dst = ROOT / name, dest / name
        if not (src.is_symlink() or src.is_file()):
            continue                                   # deleted in the work tree
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            os.symlink(os.readlink(src), dst)
        else:
            shutil.copy2(src, dst)
    return dest


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(venv python, venv bin, work directory outside the tree) with the wheel of this tree installed."""
    base = tmp_path_factory.mktemp("install")
    wheels = base / "wheels"
    src = _fresh_copy(base / "src")
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(src)],
                       capture_output=True, text=True, timeout=600, env=_env())
    assert p.returncode == 0, p.stdout + p.stderr
    (wheel,) = wheels.glob("arrowd-*.whl")
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120, env=_env())
    py = venv / "bin" / "python"
    p = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps",
                        "--no-index", str(wheel)], capture_output=True, text=True, timeout=600, env=_env())
    assert p.returncode == 0, p.stdout + p.stderr
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True, env=_env()).stdout.strip()
    assert purelib != sysconfig.get_paths()["purelib"]
    Path(purelib, "arrowd-test-dependencies.pth").write_text("\n".join(_dependency_dirs()) + "\n")
    work = base / "cell"
    work.mkdir()
    return py, venv / "bin", work


def _env():
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "JOURNAL_STREAM")}
    env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


def test_the_wheel_carries_the_shipped_files_and_imports_from_the_venv(installed):
    py, bin_, work = installed
    p = subprocess.run([str(py), "-c", "import arrowd, drivers, sim_plant, arrowd.shipped as s; "
                        "from drivers.master import DEFAULT_EDS; "
                        "print(arrowd.__file__, drivers.__file__, sim_plant.__file__, DEFAULT_EDS); "
                        "print(' '.join(s.names('config'))); print(' '.join(s.names('examples'))); "
                        "from arrowd.plugins import CONFIG_SECTION, SOFT_PLANT, provider; "
                        "print(provider(SOFT_PLANT, 'in_process').__module__, "
                        "provider(CONFIG_SECTION, 'plant').__module__)"],
                       capture_output=True, text=True, cwd=work, env=_env(), timeout=120)
    assert p.returncode == 0, p.stderr
    paths, configs, examples, plug_ins = p.stdout.splitlines()
    # the daemon finds the soft plant and its section's parser through the wheel's entry points
    assert plug_ins == "sim_plant.factory sim_plant.config"
    venv = str(py.parent.parent)
    assert all(x.startswith(venv) for x in paths.split()), paths       # not the tree, not its editable install
    assert configs.split() == shipped.names("config")
    assert examples.split() == shipped.names("examples")          # the real cell's parameters too


def test_installed_arrowd_checks_a_printed_config_and_runs_the_demo_outside_the_tree(installed):
    py, bin_, work = installed
    env = _env()
    # docs/install.md's steps: a cell's configuration from the shipped one, then --check
    p = subprocess.run([str(bin_ / "arrowd"), "--print-config", "arrow.yaml"], capture_output=True,
                       text=True, cwd=work, env=env, timeout=120)
    assert p.returncode == 0
    (work / "arrow.yaml").write_text(p.stdout)
    p = subprocess.run([str(bin_ / "arrowd"), "--config", "arrow.yaml", "--check"], capture_output=True,
                       text=True, cwd=work, env=env, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "arrow.yaml: configuration valid" in p.stdout and "arrow0" in p.stdout
    p = subprocess.run([str(py), "-m", "arrowd", "--version"], capture_output=True, text=True, cwd=work,
                       env=env, timeout=120)
    assert p.returncode == 0 and p.stdout.startswith("arrowd ")
    # the demo from the wheel: its own daemon on the shipped sim.yaml, a short file of moves
    (work / "moves.yaml").write_text(SHORT_MOVES)
    p = subprocess.run([str(py), "-m", "arrowd.demo", "--out", "out", "--moves", "moves.yaml"],
                       capture_output=True, text=True, cwd=work, env=env, timeout=900)
    assert p.returncode == 0, p.stdout + p.stderr
    assert re.search(r"config \S+/site-packages/arrowd/shipped/config/sim\.yaml", p.stdout), p.stdout
    assert re.search(r"homing\s+ready at x \+0\.0000 y \+0\.0000 z -0\.3000 m", p.stdout)
    assert re.search(r"RMS_J \(26\) mm\s+\d\.\d{4}\s+\d\.\d{4}", p.stdout)
    assert (work / "out" / "l1.npz").is_file() and (work / "out" / "extended_l1.npz").is_file()
    # arrowctl report outside the tree: the run's config (in the venv) gives the robot
    p = subprocess.run([str(bin_ / "arrowctl"), "report", "out/l1.npz"], capture_output=True, text=True,
                       cwd=work, env=env, timeout=300)
    assert p.returncode == 0 and "RMS_J (26)" in p.stdout, p.stdout + p.stderr
