"""Telemetry: one row per cycle through a shared-memory ring, drained by a writer thread into run
files and the flight recorder.

- :mod:`arrowd.telemetry.ring`: the lock-free ring in shared memory and its rows' column layout;
- :mod:`arrowd.telemetry.formats`: run files (CSV, NPZ, MATLAB ``.mat``) written and read;
- :mod:`arrowd.telemetry.mcap`: MCAP run files, written as the rows are drained (docs/live.md);
- :mod:`arrowd.telemetry.recorder`: the flight recorder, the last rows always kept;
- :mod:`arrowd.telemetry.writer`: the supervisor's consumer thread, recordings and fault files.
"""

from arrowd.telemetry.formats import RunData, load_run, save_run
from arrowd.telemetry.recorder import FlightRecorder
from arrowd.telemetry.ring import (
    DEFAULT_LAYOUT,
    DRIVE_OBJECTS,
    ESTIMATE_NAMES,
    TelemetryLayout,
    TelemetryRing,
    drive_object_groups,
)
from arrowd.telemetry.writer import RecordResult, TelemetryWriter

__all__ = ["TelemetryLayout", "DEFAULT_LAYOUT", "TelemetryRing", "TelemetryWriter", "RecordResult",
           "FlightRecorder", "RunData", "save_run", "load_run", "ESTIMATE_NAMES", "DRIVE_OBJECTS",
           "drive_object_groups"]
