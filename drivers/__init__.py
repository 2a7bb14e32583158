"""CANopen (CiA 301 + CiA 402) master for linear-motor drives. Knows CAN, not the robot.

Public API::

    from drivers import Master, NetworkSettings, BusSettings, DriveSettings, PdoSettings, State
    master = Master(net, pump=None, clock=None)   # opens the buses
    master.start()                                # boot, SDO configuration (read back), NMT start
    master.enable()                               # 402 state machine to OPERATION ENABLED
    # the cycle (the answer to a SYNC is collected in the next cycle):
    fb = master.collect_feedback(deadline_s); events = master.poll_events()
    master.send_commands(cw, force_n); master.send_sync()

Parts: drivers.cyclic (the cyclic codec on raw SocketCAN frames or python-can; drivers.batchio, its
compiled sendmmsg/recvmmsg path), drivers.events,
drivers.configuration, drivers.statewalk; drivers.canframe (SocketCAN's frame layout) and
drivers.udpcan (the ``udp_can`` python-can interface: SocketCAN frames over loopback multicast).

It never imports arrowd.
"""

from drivers.busload import bus_load, load_table, max_feasible_rate_hz, network_load
from drivers.cia402 import State, decode_statusword, transition
from drivers.errors import (
    BusError,
    BusUnavailableError,
    CanopenError,
    ConfigurationMismatchError,
    DriveError,
    DriveFaultError,
    DriveTimeoutError,
    SdoAbortError,
)
from drivers.master import BusEvent, DriveEvent, Feedback, Master
from drivers.settings import BusSettings, DriveSettings, NetworkSettings, PdoSettings

__all__ = [
    "Master", "Feedback", "DriveEvent", "BusEvent", "State", "decode_statusword", "transition",
    "BusSettings", "DriveSettings", "NetworkSettings", "PdoSettings",
    "bus_load", "network_load", "load_table", "max_feasible_rate_hz",
    "CanopenError", "BusError", "BusUnavailableError", "DriveError", "DriveTimeoutError",
    "SdoAbortError", "ConfigurationMismatchError", "DriveFaultError",
]
