"""Extra TPDO objects: objects a drive's TPDO maps that the cycle does not consume (0x6061 modes of
operation display, 0x1001 error register, a vendor's value), typed from the EDS, decoded by the
codec's kernels into one preallocated array, carried into the telemetry row (``drive_objects``:
``<drive>_<EDS name>``) and the status block; a configuration without them keeps the old row.
Through the daemon, with status and recordings: tests/test_pdo_extras_daemon.py.
"""

from __future__ import annotations

import math
import random
import struct
import time

import numpy as np
import pytest
from test_batchio import Rig, frame

from arrowd.config.bus import network_settings
from arrowd.errors import ConfigError
from arrowd.supervisor.handlers import drive_object_values
from arrowd.telemetry import DEFAULT_LAYOUT, TelemetryLayout, drive_object_groups
from drivers.settings import DriveSettings, PdoSettings, column_name, extra_columns

from cyclehelp import run_until, sim_config, telemetry_cycle
from oracles.drivers_cyclic import ReferenceCodec

#: one extra of every type the codec decodes, on three classic TPDOs (index, struct code, name)
TYPED = [(0x2001, "b", "Int8 value"), (0x2002, "B", "UInt8 value"), (0x2003, "h", "Int16 value"),
         (0x2004, "H", "UInt16 value"), (0x2005, "?", "Flag"), (0x2006, "i", "Int32 value"),
         (0x2007, "I", "UInt32 value"), (0x2008, "f", "Motor temperature (deg C)")]
GROUPS = [TYPED[:5], TYPED[5:7], TYPED[7:]]


def _pdo(number, objects):
    return PdoSettings(number, tuple(i for i, _, _ in objects),
                       extras=tuple((i, "B" if c == "?" else c, n) for i, c, n in objects))


DRIVE = DriveSettings(name="q1", node_id=1, bus="b0",
                      tpdos=(PdoSettings(1, (0x6041, 0x6064)),) + tuple(_pdo(k + 2, g) for k, g in enumerate(GROUPS)))

EDGES = {"b": [-128, 127, 0, -1], "B": [0, 255, 1], "?": [0, 1], "h": [-32768, 32767, -1],
         "H": [0, 65535], "i": [-2**31, 2**31 - 1, -1], "I": [0, 2**32 - 1, 2**31],
         "f": [0.0, -0.0, 1.5, -3.25e-3, 3.4028234663852886e38, 1.401298464324817e-45,
               float("inf"), float("-inf"), float("nan"), 23.5]}


def _value(rng, code):
    if rng.random() < 0.3:
        return rng.choice(EDGES[code])
    if code == "f":
        return struct.unpack("<f", rng.getrandbits(32).to_bytes(4, "little"))[0]
    bits = struct.calcsize(code) * 8
    lo = -(1 << bits - 1) if code in "bhi" else 0
    return rng.randrange(2) if code == "?" else rng.randrange(lo, lo + (1 << bits))


def _same(a, b):
    return (math.isnan(a) and math.isnan(b)) or (a == b and math.copysign(1, a) == math.copysign(1, b))


@pytest.mark.parametrize("batched", [False, True])
def test_the_kernels_decode_every_extra_type_as_the_reference_does(batched):
    """Signed and unsigned 8/16/32 bits, BOOLEAN and REAL32 (signed zero, subnormal, inf, NaN):
    the codec's extras array (both paths) against the struct decode of tests/oracles/drivers_cyclic."""
    rng = random.Random(29)
    rig = Rig(drives=(DRIVE,), fds=(False,), batched=batched)
    ref = ReferenceCodec((DRIVE,), [0], (False,))
    columns = extra_columns((DRIVE,))
    assert [c[4] for c in columns] == [f"q1_{column_name(n)}" for _, _, n in TYPED]
    assert columns[7][4] == "q1_motor_temperature_deg_c"
    xs = rig.codec.feedback.extras
    assert xs.shape == (8,) and np.isnan(xs).all()            # nothing arrived yet
    try:
        for k in range(120):
            rig.codec.drain()
            rig.codec.send_sync()
            ref.drain()
            ref.sync()
            frames = [frame(0x181, struct.pack("<Hi", 0x27, k))]
            for n, g in enumerate(GROUPS):
                frames.append(frame(0x181 + 0x100 * (n + 1),
                                    struct.pack("<" + "".join(c for _, c, _ in g), *(_value(rng, c) for _, c, _ in g))))
            for f in frames:
                rig.peers[0].send(f)
                ref.queues[0].append(f)
            rig.codec.collect(time.monotonic())
            ref.collect()
            expected = [ref.extras[0, i] for i, _, _ in TYPED]
            assert all(_same(a, b) for a, b in zip(xs.tolist(), expected, strict=True)), (k, xs, expected)
        assert xs.dtype == np.float64
    finally:
        rig.close()


def test_a_short_tpdo_leaves_the_extras_as_they_were():
    rig = Rig(drives=(DRIVE,), fds=(False,))
    try:
        rig.codec.send_sync()
        rig.peers[0].send(frame(0x381, struct.pack("<iI", -5, 7)))
        rig.peers[0].send(frame(0x481, b"\x00\x00"))          # 2 of REAL32's 4 bytes: bad
        rig.codec.collect(time.monotonic())
        assert rig.codec.feedback.extras[5:7].tolist() == [-5.0, 7.0]
        assert np.isnan(rig.codec.feedback.extras[7]) and rig.codec.bad_frames == 1
    finally:
        rig.close()


# ------------------------------------------------------------------ configuration
EXTRAS_YAML = ("drives:\n  defaults:\n    tpdos: [{number: 1, objects: [0x6041, 0x6064]}, "
               "{number: 2, objects: [0x60FD, 0x6061, 0x1001, 0x603F]}]\n")


def test_a_tpdo_maps_eds_objects_typed_and_named_from_the_eds():
    cfg = sim_config(EXTRAS_YAML)
    d = cfg.drives.drives[0]
    assert d.tpdos[1].extras == ((0x6061, "b", "Modes of operation display"), (0x1001, "B", "Error register"),
                                 (0x603F, "H", "Error code"))
    assert d.tpdos[1].size == 8
    assert drive_object_groups(cfg) == [("drive_objects", [f"q{k}_{o}" for k in range(1, 7) for o in
                                                           ("modes_of_operation_display", "error_register", "error_code")])]
    lay = TelemetryLayout(6, drive_object_groups(cfg))
    assert lay.columns[:len(DEFAULT_LAYOUT.columns) - 3] == DEFAULT_LAYOUT.columns[:-3]
    assert lay.columns[-3:] == DEFAULT_LAYOUT.columns[-3:]
    assert lay.width == DEFAULT_LAYOUT.width + 18


def test_a_configuration_without_extras_keeps_the_old_columns():
    cfg = sim_config()
    assert drive_object_groups(cfg) == [] and all(d.extra_objects == () for d in cfg.drives.drives)
    assert TelemetryLayout(6, drive_object_groups(cfg)).columns == DEFAULT_LAYOUT.columns


def test_extras_the_eds_cannot_carry_are_one_line_each():
    cfg = sim_config("drives:\n  defaults:\n    tpdos: [{number: 1, objects: [0x6041, 0x6064]}, "
                     "{number: 2, objects: [0x2345, 0x1008]}]\n")
    assert drive_object_groups(cfg) == []                 # untyped: none carried
    with pytest.raises(ConfigError) as err:
        network_settings(cfg)                             # the daemon's and --check's validation
    lines = str(err.value).splitlines()
    assert len(lines) == 12, lines                        # two per drive
    assert lines[0].endswith("node 1: TPDO 2 maps 0x2345, which is not in the drive's EDS"), lines[0]
    assert "node 1: TPDO 2 maps 0x1008 (Manufacturer device name), which the EDS does not mark " \
           "PDO-mappable" in lines[1], lines[1]


def test_status_values_are_integers_or_floats_under_the_eds_names():
    cols = extra_columns((DRIVE,))
    values = [-3.0, 200.0, 5.0, 6.0, 1.0, -7.0, 8.0, 21.5]
    out = drive_object_values(cols, values)
    assert out == {"q1": {"Int8 value": -3, "UInt8 value": 200, "Int16 value": 5, "UInt16 value": 6,
                          "Flag": 1, "Int32 value": -7, "UInt32 value": 8, "Motor temperature (deg C)": 21.5}}
    assert type(out["q1"]["Int8 value"]) is int and type(out["q1"]["Motor temperature (deg C)"]) is float
    assert drive_object_values(cols, [float("nan")] * 8)["q1"]["Flag"] is None


# ------------------------------------------------------------------ through the cycle
@pytest.fixture(scope="module")
def extras_cycle():
    """The cycle over CAN on the soft plant with 0x6061, 0x1001 and 0x603F mapped, writing telemetry."""
    cyc, _, ring, layout = telemetry_cycle(sim_config(EXTRAS_YAML), capacity=4096)
    yield cyc, ring, layout
    cyc.shutdown()
    ring.close()


def test_the_row_and_the_status_block_carry_the_extras_every_cycle(extras_cycle):
    cyc, ring, layout = extras_cycle
    run_until(cyc, lambda c: c.state == "disabled", 10)
    ring.skip()
    for _ in range(50):
        cyc.step()
    rows, _, lost = ring.read()
    assert lost == 0 and rows.shape == (50, layout.width)
    g = rows[:, layout["drive_objects"]]
    assert (g[:, 0::3] == 10).all()                     # 0x6061: CST, as arrowd configured 0x6060
    assert (g[:, 1::3] == 0).all() and (g[:, 2::3] == 0).all()   # 0x1001, 0x603F: no error
    assert layout.column("q3_modes_of_operation_display") - layout["drive_objects"].start == 6
    snap = cyc.status.snapshot()
    assert snap["extras"] == [10.0, 0.0, 0.0] * 6
    assert drive_object_values(extra_columns(cyc.cfg.drives.drives), snap["extras"])["q2"] == {
        "Modes of operation display": 10, "Error register": 0, "Error code": 0}
    # the whole row is the numpy oracle's (tests/oracles/publish.py) but its timing
    from oracles import publish as oracle

    got = rows[-1].copy()
    got[[layout.column("compute_us"), layout.column("latency_us")]] = np.nan
    np.testing.assert_array_equal(got, oracle.row(cyc))
    # a drive fault on q3: its error code and register arrive with the next TPDOs
    cyc.hw.plant.drives[2].inject_emcy(0x4310)
    run_until(cyc, lambda c: c.state == "fault", 200)
    ring.skip()
    for _ in range(3):
        cyc.step()
    last = ring.read()[0][-1]
    assert last[layout.column("q3_error_code")] == 0x4310
    assert last[layout.column("q3_error_register")] == 0x09          # temperature | generic
    assert last[layout.column("q1_error_code")] == 0 and last[layout.column("q1_error_register")] == 0
    snap = cyc.status.snapshot()
    assert drive_object_values(extra_columns(cyc.cfg.drives.drives), snap["extras"])["q3"]["Error code"] == 0x4310


def test_an_extra_of_a_type_no_pdo_decodes_and_a_frame_too_long_are_lines_of_the_check():
    import canopen

    from drivers.master import DEFAULT_EDS
    from drivers.netcheck import drive_problems
    from drivers.settings import BusSettings, NetworkSettings

    od = canopen.import_od(DEFAULT_EDS)
    od[0x1008].pdo_mappable = True                     # VISIBLE_STRING, mappable here
    tpdo = PdoSettings(1, (0x6041, 0x6064, 0x6061, 0x1001, 0x603F),
                       extras=((0x6061, "b", "Modes of operation display"), (0x1001, "B", "Error register"),
                               (0x603F, "H", "Error code")))
    d = DriveSettings("q1", 1, "b0", tpdos=(tpdo, PdoSettings(2, (0x1008,), extras=((0x1008, "", ""),))))
    net = NetworkSettings(buses=(BusSettings("b0"),), drives=(d,))
    assert [p for p in drive_problems(d, net, od) if "TPDO" in p] == [
        "TPDO 1 maps 10 bytes (0x6041, 0x6064, 0x6061, 0x1001, 0x603F); a classic CAN frame on bus 'b0' "
        "carries at most 8 (fd: true on the bus carries 64)",
        "TPDO 2 maps 0x1008 (Manufacturer device name), whose data type 0x0009 arrowd does not decode "
        "(BOOLEAN, INTEGER8/16/32, UNSIGNED8/16/32, REAL32)"]
    assert d.extra_objects == tpdo.extras                # the untyped one is never carried
