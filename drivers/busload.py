"""Bus load from the PDO mapping, bit rates, CAN FD setting and cycle rate.

Frame lengths (docs/CANOPEN.md, Linux ``can/length.h``), classic CAN 2.0A with n data bytes:
``47 + 8n`` bits without stuffing, ``(35 + 8n) + floor((34 + 8n) / 4) + 12`` worst case.

CAN FD (base format, bit-rate switch): the arbitration phase (SOF, 11-bit ID, RRS, IDE, FDF, res,
BRS: 17 bits, up to 4 stuff bits) and the end (ACK slot and delimiter, EOF, intermission: 12 bits)
go at the nominal rate; ESI + DLC + data (5 + 8n bits, up to 1 + 2n stuff bits) and the CRC field
(stuff count, CRC-17 or CRC-21 for more than 16 bytes, fixed stuff bits, delimiter: 28 or 33 bits)
go at the data rate. n is the FD length the payload is padded to (12, 16, 20, ... bytes).

SYNC (no data), NMT, heartbeat, EMCY and SDO stay classic frames on an FD bus; only PDOs use FD.
With these lengths the figures of docs/CANOPEN.md's budget table come out (tests/test_can_busload.py).
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.settings import (
    CAN_FD_LENGTHS,
    MEMORY_INTERFACES,
    NETWORK_INTERFACES,
    BusSettings,
    DriveSettings,
    NetworkSettings,
)


def fd_length(n: int) -> int:
    """The CAN FD data length a payload of ``n`` bytes is padded to."""
    for length in CAN_FD_LENGTHS:
        if length >= n:
            return length
    raise ValueError(f"{n} bytes do not fit a CAN FD frame (max 64)")


def classic_frame_bits(n: int, worst: bool = False) -> int:
    if not 0 <= n <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 bytes, got {n}")
    if worst:
        return (35 + 8 * n) + (34 + 8 * n) // 4 + 12
    return 47 + 8 * n


def fd_frame_time_s(n: int, bitrate: int, data_bitrate: int, worst: bool = False) -> float:
    """Wire time of a CAN FD frame with bit-rate switch carrying ``n`` bytes (padded)."""
    n = fd_length(n)
    nominal = 17 + 12 + (4 if worst else 0)
    data = 5 + 8 * n + (28 if n <= 16 else 33) + ((1 + 2 * n) if worst else 0)
    return nominal / bitrate + data / data_bitrate


def frame_time_s(bus: BusSettings, n: int, fd: bool, worst: bool = False) -> float:
    if fd:
        return fd_frame_time_s(n, bus.bitrate, bus.data_bitrate, worst)
    return classic_frame_bits(n, worst) / bus.bitrate


@dataclass(frozen=True)
class BusLoad:
    bus: BusSettings
    drives: tuple[str, ...]
    frames_per_cycle: float         #: SYNC + RPDOs + TPDOs (a TPDO every n-th SYNC counts 1/n)
    cycle_time_s: float             #: wire time of one cycle, no stuffing
    cycle_time_worst_s: float       #: wire time of one cycle, worst-case stuffing
    background_s_per_s: float       #: heartbeats (worst case), wire seconds per second
    rate_hz: float
    load: float                     #: fraction of the wire, no stuffing
    load_worst: float               #: fraction of the wire, worst-case stuffing
    max_rate_hz: float              #: highest cycle rate at 100 % (worst case)
    max_rate_best_hz: float         #: highest cycle rate at 100 % (no stuffing)

    @property
    def limited(self) -> bool:
        """False for a bus with no wire (``virtual``, the network transports, a vcan): the numbers
        are what a real bus would carry."""
        return self.bus.has_wire

    @property
    def over(self) -> bool:
        return self.limited and self.load_worst > 1.0


def cycle_times(bus: BusSettings, drives: tuple[DriveSettings, ...]) -> tuple[float, float, float]:
    """(frames, time without stuffing, worst-case time) of one cycle on ``bus``."""
    frames = 1.0
    best = classic_frame_bits(0) / bus.bitrate
    worst = classic_frame_bits(0, True) / bus.bitrate
    for d in drives:
        for p in d.rpdos:
            frames += 1
            best += frame_time_s(bus, p.size, bus.fd)
            worst += frame_time_s(bus, p.size, bus.fd, True)
        for p in d.tpdos:
            frames += 1.0 / p.every
            best += frame_time_s(bus, p.size, bus.fd) / p.every
            worst += frame_time_s(bus, p.size, bus.fd, True) / p.every
    return frames, best, worst


def bus_load(net: NetworkSettings, bus: BusSettings, rate_hz: float | None = None) -> BusLoad:
    rate = net.cycle_rate_hz if rate_hz is None else rate_hz
    drives = net.drives_on(bus.name)
    frames, best, worst = cycle_times(bus, drives)
    hb = classic_frame_bits(1, True) / bus.bitrate
    background = hb / (net.master_heartbeat_ms * 1e-3) + sum(hb / (d.heartbeat_ms * 1e-3) for d in drives)
    return BusLoad(
        bus=bus, drives=tuple(d.name for d in drives), frames_per_cycle=frames,
        cycle_time_s=best, cycle_time_worst_s=worst, background_s_per_s=background, rate_hz=rate,
        load=best * rate + background, load_worst=worst * rate + background,
        max_rate_hz=(1.0 - background) / worst, max_rate_best_hz=(1.0 - background) / best,
    )


def network_load(net: NetworkSettings, rate_hz: float | None = None) -> list[BusLoad]:
    return [bus_load(net, b, rate_hz) for b in net.buses]


def max_feasible_rate_hz(loads: list[BusLoad]) -> float:
    """The highest cycle rate every wired bus carries at 100 % (worst case); inf with no wire."""
    rates = [b.max_rate_hz for b in loads if b.limited]
    return min(rates) if rates else float("inf")


def load_table(loads: list[BusLoad]) -> str:
    """The table ``arrowd --check`` prints."""
    head = ("bus", "interface", "bit rate", "drives", "frames/cycle", "cycle us", "load @ rate",
            "max rate")
    rows = []
    for b in loads:
        rate = (f"{b.bus.bitrate / 1e6:g}/{b.bus.data_bitrate / 1e6:g} Mbit/s FD" if b.bus.fd
                else f"{b.bus.bitrate / 1e6:g} Mbit/s")
        load = f"{100 * b.load:.0f}-{100 * b.load_worst:.0f} % @ {b.rate_hz:g} Hz"
        max_rate = f"{b.max_rate_hz:.0f}-{b.max_rate_best_hz:.0f} Hz"
        if b.bus.interface in MEMORY_INTERFACES + NETWORK_INTERFACES:
            transport = "in memory" if b.bus.interface in MEMORY_INTERFACES else "a network transport"
            load, max_rate = f"not applicable ({b.bus.interface}: {transport}, no wire)", "-"
        elif not b.limited:
            load += f" ({b.bus.interface}: no wire)"
        rows.append((b.bus.name, f"{b.bus.interface}:{b.bus.channel}", rate, str(len(b.drives)),
                     f"{b.frames_per_cycle:g}",
                     f"{1e6 * b.cycle_time_s:.0f}-{1e6 * b.cycle_time_worst_s:.0f}",
                     load, max_rate))
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in [head] + rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
