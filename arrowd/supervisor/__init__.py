"""The supervising process: command socket, trajectory preparation, telemetry files, sd_notify.

It starts the cycle process (``arrowd.loop.process``) and talks to it through the status block,
the telemetry ring and a pipe; nothing here runs in the cycle.  :class:`Supervisor` is one object
made of one part per job:

- :mod:`~arrowd.supervisor.lifecycle`: the cycle process's start, stop and restart, and the pipe;
- :mod:`~arrowd.supervisor.events`: the event switch (the cycle's events to state, notifications,
  recordings and the homing's last move);
- :mod:`~arrowd.supervisor.handlers`: the request handlers (``rpc_*``);
- :mod:`~arrowd.supervisor.runs`: runs (a checked plan streamed to the cycle) and recordings.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing as mp
import threading
from pathlib import Path

from arrowd.config import load_config, load_model
from arrowd.errors import ConfigError
from arrowd.sdnotify import Notifier
from arrowd.server import Server
from arrowd.server.access import group_id
from arrowd.server.lock import CellLock
from arrowd.states import DaemonState as S
from arrowd.supervisor.events import TELEMETRY_EVERY, EventSwitch
from arrowd.supervisor.handlers import RequestHandlers
from arrowd.supervisor.lifecycle import SHUTDOWN_TIMEOUT_S, CycleLifecycle
from arrowd.supervisor.runs import Runs, config_in_use
from arrowd.telemetry import TelemetryLayout, drive_object_groups
from arrowd.trajectory.uploads import Uploads
from drivers.settings import extra_columns

log = logging.getLogger("arrowd")


class Supervisor(CycleLifecycle, EventSwitch, RequestHandlers, Runs):
    """The supervising process's state, shared by its parts: :meth:`start`, :meth:`serve_forever`
    and :meth:`stop` are the daemon's (``arrowd.daemon``)."""

    def __init__(self, config_path: str, socket_path: str | None = None):
        self.config_path = str(config_path)
        self.cfg = load_config(config_path)
        self.config_text, self.config_sha256 = config_in_use(config_path)
        self.model = load_model(self.cfg)
        self.dt = self.cfg.loop.period_s
        self.socket_path = socket_path or self.cfg.daemon.socket
        #: where recordings go (record paths are reported absolute)
        self.runs_dir = Path(self.cfg.daemon.runs_dir).absolute()
        #: the drives' extra TPDO objects (drivers.settings.extra_columns): their row columns
        #: and their values in status
        self.drive_objects = extra_columns(self.cfg.drives.drives) if self.cfg.drives else []
        self.layout = TelemetryLayout(self.model.n_joints, drive_object_groups(self.cfg))
        self.notifier = Notifier()
        self._ids = itertools.count(1)
        #: numbers the trajectory rings' shared-memory blocks (named after the lock, as the others)
        self._ring_serials = itertools.count(1)
        self._waiting: dict[int, list] = {}
        self._lock = threading.Lock()
        self._state_cv = threading.Condition()
        self.state = S.INIT
        self.fault: dict | None = None
        self.last_record: dict | None = None
        #: the flight recorder's file of the last fault
        self.last_flight_record: str | None = None
        self._run_record: dict | None = None
        self._fk_cache: tuple | None = None           #: (q, pose) of the last measured pose
        self._process: mp.Process | None = None
        self._conn = None
        self._stopping = threading.Event()
        self._stopped = threading.Event()
        self._reader_thread: threading.Thread | None = None
        self._exit_info: dict | None = None
        self._streams: list[threading.Event] = []     #: stop events of the trajectory producers
        #: sampled trajectories sent in pieces (arrowd.trajectory.uploads)
        self.uploads = Uploads(max_samples=self.cfg.safety.max_samples)
        self.server: Server | None = None
        self.lock = CellLock(self.socket_path)
        self.writer = None
        self.live = None             #: the live channels' publisher (arrowd.live), when installed
        self.live_server = None      #: the Foxglove WebSocket server, with ``live.enabled``
        #: the exit code main returns: 1 when the command socket's thread died (a deaf daemon
        #: must not go on moving a robot nobody can stop)
        self.exit_code = 0

    def _make_server(self) -> Server:
        """The command socket as configured (``daemon.*``), its path checked: nothing bound yet."""
        d = self.cfg.daemon
        try:
            server = Server(self.socket_path, mode=d.socket_mode,
                            group=group_id(d.socket_group, "daemon.socket_group"),
                            readonly_gid=group_id(d.readonly_group, "daemon.readonly_group"),
                            max_clients=d.max_clients, max_line_bytes=d.max_line_bytes)
        except ValueError as exc:
            raise ConfigError(f"{self.config_path}: daemon: {exc}") from None
        server.check_path()
        return server


__all__ = ["Supervisor", "config_in_use", "SHUTDOWN_TIMEOUT_S", "TELEMETRY_EVERY"]
