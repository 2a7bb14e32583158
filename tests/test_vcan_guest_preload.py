"""tools/vcan_guest.py's preload layer, here (no guest booted): the files an import reads, and the
newc archive the guest's kernel unpacks them from (read back with busybox's cpio)."""

import os
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "tools"))
import vcan_guest  # noqa: E402


def test_python_files_lists_what_an_import_reads_canonical_and_without_the_excluded():
    import numpy

    files = vcan_guest.python_files(sys.executable, ["numpy", "yaml"], then="import fractions",
                                    exclude=(os.path.dirname(numpy.__file__),))
    assert files == sorted(set(files))
    assert all(os.path.isfile(f) and os.path.realpath(f) == f for f in files)
    assert os.path.realpath(sys.executable) in files                   # the interpreter itself
    import fractions
    from importlib.util import cache_from_source

    import yaml

    # an import reads the module's bytecode (the source only for its mtime and size)
    assert os.path.realpath(cache_from_source(yaml.__file__)) in files
    assert os.path.realpath(cache_from_source(fractions.__file__)) in files    # imported by ``then``
    numpy_dir = os.path.realpath(os.path.dirname(numpy.__file__))
    assert not any(f.startswith(numpy_dir + "/") for f in files)       # excluded
    assert not any(f.startswith(("/proc/", "/dev/", "/sys/")) for f in files)


def test_python_files_names_the_import_that_failed():
    with pytest.raises(RuntimeError, match="no_such_module_here"):
        vcan_guest.python_files(sys.executable, ["no_such_module_here"])


@pytest.mark.skipif(not os.path.exists(vcan_guest.BUSYBOX), reason="busybox (busybox-static) not installed")
def test_the_preload_archive_unpacks_to_the_same_files_dirs_first_after_another_archive(tmp_path):
    src = tmp_path / "src"
    (src / "a" / "b").mkdir(parents=True)
    one, two = src / "a" / "one.py", src / "a" / "b" / "two.so"
    one.write_text("x = 1\n")
    two.write_bytes(bytes(range(256)) * 41 + b"odd")                   # not a multiple of 4
    os.utime(one, (1_700_000_000, 1_700_000_000))
    archive = tmp_path / "initrd.cpio"
    with open(archive, "wb") as f:
        f.write(b"\0" * 512)                                           # as after busybox's archive
        size = vcan_guest.write_preload(f, [str(two), str(one)])
    assert size == len(one.read_bytes()) + len(two.read_bytes())
    out = tmp_path / "out"
    out.mkdir()
    listing = subprocess.run([vcan_guest.BUSYBOX, "cpio", "-t"], input=archive.read_bytes()[512:],
                             capture_output=True)
    names = listing.stdout.decode().split()
    assert names.index("preload" + str(src / "a")) < names.index("preload" + str(one))
    assert names.index("preload" + str(src / "a" / "b")) < names.index("preload" + str(two))
    r = subprocess.run([vcan_guest.BUSYBOX, "cpio", "-i", "-d", "-m"], input=archive.read_bytes()[512:],
                       cwd=out, capture_output=True)
    assert r.returncode == 0, r.stderr
    got = out / "preload" / src.relative_to("/")
    assert (got / "a" / "one.py").read_text() == "x = 1\n"
    assert (got / "a" / "b" / "two.so").read_bytes() == two.read_bytes()
    assert int((got / "a" / "one.py").stat().st_mtime) == 1_700_000_000   # whole seconds kept
    shutil.rmtree(out)
