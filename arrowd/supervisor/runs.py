"""Runs and recordings: a checked plan started on the cycle with its trajectory stream, and the
telemetry files the daemon writes (``record`` paths under ``daemon.runs_dir``, a run's recording
trimmed to its rows, the configuration in use that each file names).

The stream (:mod:`arrowd.trajectory.stream`): the plan's first blocks are prepared and checked
before the cycle is asked to run it (:meth:`Runs._checked_stream`), the rest from a thread while it
runs (:meth:`Runs._start_stream`); a block refused while running becomes the cycle's controlled
stop (``refuse_run``).
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
from pathlib import Path

import yaml

from arrowd.errors import TrajectoryError
from arrowd.server import Failed, InvalidParams, TrajectoryRefused
from arrowd.server.lock import shm_name
from arrowd.shipped import resolve
from arrowd.states import DaemonState as S
from arrowd.trajectory.check import check_limits
from arrowd.trajectory.stream import TrajectoryStreamer

log = logging.getLogger("arrowd")

#: what a recording's path may end in (the telemetry writer's formats)
RECORD_SUFFIXES = (".csv", ".npz", ".mat", ".mcap")


def config_in_use(path: str | Path) -> tuple[str, str]:
    """The text of a configuration file with the files it includes (the included first, each
    headed by its path) and its SHA-256: what the daemon logs at start and records in run files."""
    parts: list[str] = []
    p = Path(path)
    for _ in range(6):                      # arrowd.config.reader allows 4 levels of include
        text = p.read_text()
        parts.insert(0, f"# --- {p}\n{text}")
        try:
            inc = (yaml.safe_load(text) or {}).get("include")
        except yaml.YAMLError:
            inc = None
        if not isinstance(inc, str):
            break
        found = resolve(inc, p)             # as arrowd.config.reader finds an include
        if found is None:
            break
        p = found
    text = "".join(t if t.endswith("\n") else t + "\n" for t in parts)
    return text, hashlib.sha256(text.encode()).hexdigest()


class Runs:
    """The supervisor's runs and recordings (a part of :class:`arrowd.supervisor.Supervisor`: it
    uses the cycle's requests and states, :meth:`_request` and :meth:`_wait_state`)."""

    # ------------------------------------------------------------------ a run: check, then stream
    def _check_block(self, block, first_sample: int, hold_before: bool, hold_after: bool) -> None:
        check_limits(self.model, block, self.cfg.safety, self.cfg.control.force_limit_n,
                     first_sample, hold_before=hold_before, hold_after=hold_after)

    def _checked_stream(self, plan) -> TrajectoryStreamer:
        """A streamer for ``plan`` with its start check done (:mod:`arrowd.trajectory.stream`).
        :raises TrajectoryError: refused before anything moved."""
        tc = self.cfg.trajectory
        streamer = TrajectoryStreamer(self.model, plan, self._check_block,
                                      block_samples=tc.block_samples(self.dt), slots=tc.slots,
                                      start_budget_s=tc.start_budget_s,
                                      ahead_margin=tc.ahead_margin,
                                      shm_name=shm_name(self.socket_path,
                                                        f"trajectory-{next(self._ring_serials)}"))
        try:
            streamer.prepare()
        except BaseException:
            streamer.close()
            raise
        return streamer

    def _check_plan(self, plan) -> TrajectoryStreamer:
        """:meth:`_checked_stream`, a refusal as the RPC error ``TrajectoryRefused``."""
        try:
            return self._checked_stream(plan)
        except TrajectoryError as exc:
            raise TrajectoryRefused(str(exc)) from exc

    def _stream_run(self, streamer: TrajectoryStreamer, record: str | None, wait: bool,
                    meta: dict) -> dict:
        """Start the checked run (its recording first, when asked for); with ``wait``, the status
        once it ended."""
        rec_path = None
        try:
            rec_path = self._record_path(record, "record") if record else None
            if rec_path is not None:
                # armed before the cycle starts the trajectory, trimmed to its first row below:
                # started after the reply, the writer had already drained (and lost) the first rows
                if self.writer.recording:
                    self.last_record = self.writer.stop().to_json()
                controller = self.status_block.snapshot()["controller_name"]
                self._start_recording(rec_path, dict(meta, config=self.config_path,
                                                     config_sha256=self.config_sha256, dt=self.dt,
                                                     controller=controller), "record")
                self._run_record = {"path": str(rec_path)}
        except BaseException:
            streamer.close()                   # a refused record path leaves no shared block
            raise
        try:
            result = self._start_stream(streamer, {})
        except BaseException:
            if rec_path is not None:
                self._run_record = None
                self.writer.cancel()
            raise
        if rec_path is not None:
            self.writer.keep_from(result.get("row_index"))
            result["record"] = str(rec_path)
        if wait:
            self._wait_state(lambda st: st == S.RUNNING, 1.0)
            status = self._wait_done(S.RUNNING, streamer.plan.n_samples * self.dt * 10 + 60)
            status["record"] = self.last_record if rec_path else None
            return status
        return result

    def _start_stream(self, plan_or_streamer, params: dict) -> dict:
        """Send the run to the cycle with the ring of ``plan``'s first blocks, then keep filling it
        from a thread until the run ends (:meth:`_end_streams`)."""
        streamer = plan_or_streamer
        if not isinstance(streamer, TrajectoryStreamer):
            streamer = self._checked_stream(plan_or_streamer)
        ring = streamer.ring
        stop = threading.Event()            # before the run: its end may come before the reply
        with self._lock:
            self._streams.append(stop)
        try:
            result = self._request("run", {"ring": ring.descriptor(), **params})
        except BaseException:
            with self._lock:
                self._streams.remove(stop)
            streamer.close()
            raise
        try:
            ring.shm.unlink()               # the cycle has it mapped: the name is needed no more
        except FileNotFoundError:
            pass

        def body():
            try:
                streamer.run(stop, self._refused_while_running)
            finally:
                with self._lock:
                    if stop in self._streams:
                        self._streams.remove(stop)
                streamer.ring.close(unlink=False)

        threading.Thread(target=body, name="arrowd-trajectory", daemon=True).start()
        result["prepare"] = streamer.report.to_json()
        return result

    def _refused_while_running(self, exc: TrajectoryError) -> None:
        try:
            self._request("refuse_run", {"message": f"trajectory refused while running: {exc}"})
        except Exception:  # noqa: BLE001 - the block never reaches the ring: the cycle stops anyway
            log.exception("refuse_run")

    def _end_streams(self) -> None:
        with self._lock:
            for stop in self._streams:
                stop.set()

    # ------------------------------------------------------------------ recordings
    def _record_path(self, path: str, param: str) -> Path:
        """Where a recording asked for as ``path`` goes: a new file under ``daemon.runs_dir``
        (relative paths are taken from there).  Refused with -32602 naming ``param``: another
        extension, a ``..``, a path or a symlink leading out of runs_dir, an existing file.
        Nothing is created for a refused path; missing directories under runs_dir are made for a
        good one."""
        p = Path(path)
        if p.suffix.lower() not in RECORD_SUFFIXES:
            raise InvalidParams(f"parameter {param!r}: {path!r} must end in .csv, .npz, .mat or "
                                ".mcap", param)
        if p.suffix.lower() == ".mcap" and self.live is None:
            raise InvalidParams(f"parameter {param!r}: an MCAP recording needs the foxglove-sdk "
                                "package: pip install 'arrowd[live]'", param)
        if ".." in p.parts:
            raise InvalidParams(f"parameter {param!r}: {path!r}: '..' is not allowed in a record "
                                "path", param)
        root = self.runs_dir.resolve()
        full = p if p.is_absolute() else self.runs_dir / p
        try:
            rel = full.relative_to(self.runs_dir)
        except ValueError:
            try:
                rel = full.relative_to(root)
            except ValueError:
                raise InvalidParams(f"parameter {param!r}: {path!r} is outside the daemon's runs "
                                    f"directory {root}", param) from None
        target = root / rel
        # every existing component must stay inside runs_dir once symlinks are followed
        if not target.parent.resolve().is_relative_to(root) or \
                (os.path.lexists(target) and os.path.islink(target)):
            raise InvalidParams(f"parameter {param!r}: {path!r} leads out of the daemon's runs "
                                f"directory {root} (a symlink)", param)
        if os.path.lexists(target):
            raise InvalidParams(f"parameter {param!r}: {target} exists (a recording never "
                                "replaces a file)", param)
        return target

    def _start_recording(self, target: Path, meta: dict, param: str) -> None:
        """Open the recording (its directories under runs_dir first); refusals as RPC errors."""
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            if not target.parent.resolve().is_relative_to(self.runs_dir.resolve()):
                raise InvalidParams(f"parameter {param!r}: {target} leads out of the runs "
                                    "directory", param)
            self.writer.start(target, meta)
        except FileExistsError as exc:
            raise InvalidParams(f"parameter {param!r}: {exc}", param) from None
        except OSError as exc:
            raise Failed(f"cannot record to {target}: {exc.strerror or exc}") from None
