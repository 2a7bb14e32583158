"""The readiness report (arrowd.rtcheck): each check on the files of a ready cell PC, of this VM's
kind of machine and of an untuned PC (tests/fixtures/rtcheck/), the report on this machine, the
command and the daemon's start-up warnings."""

from __future__ import annotations

import configparser
import os
import shutil
import subprocess
import sys

from arrowd.config import load_config
from arrowd.rtcheck.checks import UNIT_SETTINGS, Needs
from arrowd.rtcheck.report import findings, report_text
from arrowd.rtcheck.view import parse_cpu_list, read_view

from conftest import ROOT

FIXTURES = ROOT / "tests" / "fixtures" / "rtcheck"
#: a cell on CPU 2 (the ready PC) or 1, six drives on can0: six RPDOs and the SYNC per cycle
CELL = Needs(5000.0, (2,), 80, True, None, (("can0", 7),))


def by_check(found):
    return {f.check: f for f in found}


def failed(found):
    return sorted(f.check for f in found if f.ok is False)


def test_cpu_lists_and_boot_parameters_parse_as_the_kernel_writes_them():
    assert parse_cpu_list("0-2,5\n") == {0, 1, 2, 5}
    assert parse_cpu_list("domain,managed_irq,2-3") == {2, 3}
    assert parse_cpu_list("1-7:2/4") == {1, 2, 3, 4, 5, 6, 7}
    assert parse_cpu_list("") == frozenset() and parse_cpu_list(None) is None


def test_a_ready_cell_pc_passes_every_check():
    found = findings(CELL, str(FIXTURES / "rt"))
    assert failed(found) == []
    f = by_check(found)
    assert f["kernel"].found.startswith("PREEMPT_RT")
    assert f["cpus"].found == "loop.cpus 2; isolated: 2,3; nohz_full: 2,3"
    assert f["other tasks"].ok and f["smt"].ok and f["frequency"].found == "governor performance on CPU 2"
    assert f["idle"].found == "no idle state on CPU 2 takes over 10 us to leave"   # C6, C8 disabled
    assert f["can0 queue"].ok and f["can0 interrupts"].found == "IRQ 130 on CPU 2"
    assert f["service"].ok and f["rtprio"].ok and f["memlock"].ok
    assert report_text(found).endswith("\nready: every check passed")


def test_this_vms_kind_of_machine_fails_naming_what_it_found_why_and_the_fix():
    needs = Needs.from_config(load_config(ROOT / "config" / "sim-rt.yaml"))
    found = findings(needs, str(FIXTURES / "vm"))
    assert failed(found) == ["cpus", "idle", "kernel", "machine", "other tasks", "service"]
    f = by_check(found)
    assert "PREEMPT_DYNAMIC" in f["kernel"].found and "#1 SMP PREEMPT_DYNAMIC @0" in f["kernel"].found
    assert f["machine"].found == "a virtual machine (/proc/cpuinfo: hypervisor)"
    assert f["cpus"].found == "loop.cpus 1; isolated: none; nohz_full: none"
    assert "isolcpus=1 nohz_full=1" in f["cpus"].fix
    # the other processes, never its own, its children or the kernel's threads
    others = f["other tasks"].found
    assert "process_api (1)" in others and "bash (19107)" in others
    assert "arrowd (20480)" not in others and "ksoftirqd" not in others and "kthreadd" not in others
    assert f["idle"].found.startswith("no cpuidle states (driver none)") and f["idle"].fix == \
        "idle=poll on the kernel command line"
    assert f["rtprio"].found.startswith("CAP_SYS_NICE") and f["frequency"].ok
    assert f["can"].ok is None                         # udp_can: no SocketCAN interface to judge
    for x in found:
        if x.ok is False:
            assert x.found and x.why and x.fix
            assert x.line() == f"FAIL {x.check}: {x.found}; {x.why}; fix: {x.fix}"
    assert report_text(found).endswith("\nnot ready: 6 of 10 checks failed")


def test_an_untuned_pc_fails_each_setting_it_lacks():
    needs = Needs(5000.0, (1,), 80, True, None, (("can0", 7),))
    found = findings(needs, str(FIXTURES / "pc"))
    f = by_check(found)
    assert failed(found) == ["can0 interrupts", "can0 queue", "cpus", "frequency", "idle", "kernel",
                             "memlock", "other tasks", "rtprio", "service", "smt"]
    assert f["machine"].ok
    assert "dynamic preemption voluntary" in f["kernel"].found
    assert f["smt"].found == "CPU 1's sibling 3 runs other tasks"
    assert f["frequency"].found == "frequency governor CPU 1 powersave"
    assert f["idle"].found == "idle states C6 85 us, C10 890 us (exit latency) enabled on CPU 1"
    assert f["rtprio"].found == "RLIMIT_RTPRIO 0 < loop.priority 80 and no CAP_SYS_NICE"
    assert f["memlock"].found == "RLIMIT_MEMLOCK 8388608 bytes and no CAP_IPC_LOCK"
    assert f["can0 queue"].fix == "ip link set can0 txqueuelen 128"
    assert f["can0 interrupts"].found == "IRQ 131 on CPU 0,1,2,3"
    assert f["can0 interrupts"].fix.startswith("echo 1 > /proc/irq/131/smp_affinity_list")
    assert f["service"].found == ("/etc/systemd/system/arrowd.service lacks LimitMEMLOCK=infinity, "
                                  "AmbientCapabilities=CAP_SYS_NICE CAP_IPC_LOCK")
    # the daemon's PM QoS request keeps the CPUs out of the deep states: that passes
    held = Needs(5000.0, (1,), 80, True, 0, (("can0", 7),))
    assert by_check(findings(held, str(FIXTURES / "pc")))["idle"].ok
    # no CPU named at all: the cycle may run anywhere
    anywhere = by_check(findings(Needs(5000.0, (), 80, True, None), str(FIXTURES / "pc")))
    assert anywhere["cpus"].ok is False and anywhere["cpus"].found.startswith("loop.cpus is empty")
    assert "smt" not in anywhere and "other tasks" not in anywhere


def test_an_interface_that_is_missing_is_named():
    f = by_check(findings(Needs(5000.0, (1,), 80, True, None, (("can7", 3),)), str(FIXTURES / "vm")))
    assert f["can7"].ok is False and f["can7"].found == "no such network interface"


def test_the_needs_of_a_configuration_name_its_socketcan_buses_and_their_frames():
    needs = Needs.from_config(load_config(ROOT / "config" / "cell-6bus-fd.yaml"))
    assert needs.can == tuple((f"can{k}", 2) for k in range(6))      # one drive each: RPDO + SYNC
    assert needs.period_us == 200.0 and needs.priority == 80 and needs.lock_memory


def test_the_units_settings_are_those_of_the_shipped_unit():
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str
    cp.read(ROOT / "systemd" / "arrowd.service")
    for key, words in UNIT_SETTINGS.items():
        assert cp["Service"][key].split() == list(words)


def test_the_report_on_this_machine_names_what_is_true_here():
    needs = Needs.from_config(load_config(ROOT / "config" / "sim-rt.yaml"))
    f = by_check(findings(needs))
    uname_v = subprocess.run(["uname", "-v"], capture_output=True, text=True, check=True).stdout.strip()
    assert uname_v in f["kernel"].found
    assert f["kernel"].ok == ("PREEMPT_RT" in uname_v or
                              read_view().kernel_realtime == "1")
    isolated = parse_cpu_list(open("/sys/devices/system/cpu/isolated").read())
    if 1 not in isolated:                     # this VM: nothing isolated
        shown = ",".join(map(str, sorted(isolated))) or "none"
        assert f["cpus"].ok is False and f["cpus"].found.startswith(f"loop.cpus 1; isolated: {shown};")
    hypervisor = "hypervisor" in open("/proc/cpuinfo").read().split()
    assert f["machine"].ok == (not hypervisor)
    if not os.environ.get("INVOCATION_ID") and read_view().unit_path is None:
        assert f["service"].ok is False and f["service"].found.startswith("not started by systemd")


def test_arrowd_rt_check_prints_the_report_and_exits_1_when_a_check_fails():
    r = subprocess.run([sys.executable, "-m", "arrowd.daemon", "--rt-check", "--config",
                        str(ROOT / "config" / "sim-rt.yaml")], capture_output=True, text=True, timeout=120)
    lines = r.stdout.splitlines()
    fails = [x for x in lines if x.startswith("FAIL ")]
    assert lines[0].startswith(("ok   kernel: ", "FAIL kernel: "))
    assert lines[-1] == ("ready: every check passed" if not fails else
                         f"not ready: {len(fails)} of {sum(not x.startswith('note') for x in lines[:-1])} "
                         "checks failed")
    assert r.returncode == (1 if fails else 0)


#: the daemon's start-up with a Supervisor that stops there: which configurations warn
STARTUP = """
import sys
import arrowd.daemon as d
import arrowd.supervisor
from arrowd.config import load_config
calls = []
d.warn_unready = lambda cfg: calls.append(cfg.loop.pacing) or []
class Stop:
    def __init__(self, path, socket):
        self.cfg = load_config(path)
    def start(self):
        raise RuntimeError("stopped before the cycle (test)")
    def stop(self):
        pass
arrowd.supervisor.Supervisor = Stop
rc = d.main(["--config", sys.argv[1]])
print(rc, calls)
"""


def test_the_daemon_warns_at_start_up_with_real_time_pacing_only():
    out = {}
    for name in ("sim-rt.yaml", "sim.yaml"):
        r = subprocess.run([sys.executable, "-c", STARTUP, str(ROOT / "config" / name)],
                           capture_output=True, text=True, timeout=120)
        out[name] = r.stdout.strip()
    assert out == {"sim-rt.yaml": "1 ['realtime']", "sim.yaml": "1 []"}


def test_the_start_up_warnings_are_one_line_per_failed_check(caplog):
    from arrowd.rtcheck.report import warn_unready

    cfg = load_config(ROOT / "config" / "sim-rt.yaml")
    with caplog.at_level("WARNING", logger="arrowd.rtcheck"):
        problems = warn_unready(cfg)
    lines = [r.getMessage() for r in caplog.records if r.name == "arrowd.rtcheck"]
    assert lines == [f"not ready for real time: {p.line()[5:]}" for p in problems]
    assert all(r.levelname == "WARNING" for r in caplog.records if r.name == "arrowd.rtcheck")


def test_the_service_is_judged_by_its_installed_unit_whether_systemd_started_it_or_not(tmp_path):
    tree = tmp_path / "pc"
    shutil.copytree(FIXTURES / "pc", tree)
    (tree / "proc/self/environ").write_text("INVOCATION_ID=0123456789abcdef\0HOME=/\0")
    f = by_check(findings(CELL, str(tree)))["service"]
    assert f.ok is False and "lacks LimitMEMLOCK=infinity" in f.found       # started, without the rights
    (tree / "etc/systemd/system/arrowd.service.d").mkdir()
    (tree / "etc/systemd/system/arrowd.service.d/rt.conf").write_text(
        "[Service]\nLimitMEMLOCK=infinity\nAmbientCapabilities=CAP_IPC_LOCK\n")
    f = by_check(findings(CELL, str(tree)))["service"]                       # a drop-in completes it
    assert f.ok and f.found.endswith("started by systemd (invocation 01234567)")
    shutil.rmtree(tree / "etc")
    assert by_check(findings(CELL, str(tree)))["service"].found == "started by systemd (invocation 01234567)"
