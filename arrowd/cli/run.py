"""``arrowctl run FILE``: a trajectory file checked, sent (in pieces when it is long), run, and its
recording copied back.  Imported only for ``run``: the trajectory files need numpy.

A CSV file is uploaded while it is read (:func:`send_csv`): each block of
:data:`UPLOAD_CHUNK_SAMPLES` samples goes out as soon as the sample after it is read, so the
daemon takes the first chunks while the rest is read and parsed.  Samples go as the base64 text of
their float64 columns (``arrowd.trajectory.parse.columns_to_params``): the daemon gets the floats
arrowctl read, bit for bit, and neither side writes or reads a number as decimal text again.  The
whole file is checked before ``run`` is sent; a file refused past its first chunk leaves that
upload to the daemon's idle timeout (:mod:`arrowd.trajectory.uploads`).  With ``--config`` the
file is read and checked against the robot whole first, then sent."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

from arrowd.cli.calls import CommandFailed, call, finish_motion, reply
from arrowd.errors import ArrowdError
from arrowd.trajectory import files, parse

#: samples per ``upload`` request: about 0.3 MB of JSON, well inside the daemon's line limit
UPLOAD_CHUNK_SAMPLES = 1000


def cmd_run(client, args) -> int:
    model = None
    if args.config:
        from arrowd.config import load_model  # the configuration package imports the CAN drivers

        try:
            model = load_model(args.config)
        except ArrowdError as exc:
            raise CommandFailed(str(exc)) from None
    try:
        if model is None and Path(args.file).suffix.lower() == ".csv":
            traj, params = send_csv(client, args.file)
        else:
            traj = files.load_trajectory(args.file, model)
            try:
                params = send_trajectory(client, traj)
            except CommandFailed as exc:
                raise with_line(exc, lambda k: parse.locate(traj, k)) from None
    except parse.TrajectoryFileError as exc:
        raise CommandFailed(str(exc)) from None
    params["approach"] = bool(args.approach)
    out = None
    if args.record:
        out = Path(args.record).absolute()
        if out.suffix.lower() not in (".csv", ".npz", ".mat", ".mcap"):
            raise CommandFailed(f"--record {args.record}: must end in .csv, .npz, .mat or .mcap")
        params["record"] = daemon_record_name(out)
    try:
        result = call(client, "run", params, timeout=args.timeout + 2 * _duration_s(traj))
    except CommandFailed as exc:
        raise with_line(exc, lambda k: parse.locate(traj, k)) from None
    if out is not None and args.no_wait and not args.json:
        print(f"run: recording to the daemon's {result.get('record')} (with --no-wait it stays there)")
    after = None if out is None else (lambda st: fetch_record(result, st, out))
    return finish_motion(client, args, "run", result, after=after)


def with_line(exc: CommandFailed, locate) -> CommandFailed:
    """A daemon's refusal naming a sample by its index (``data.index``: ``run``'s and
    ``upload``'s) with the file line of that sample added (``locate(index)``: ``FILE:LINE`` or
    None)."""
    data = (exc.error or {}).get("data") or {}
    where = locate(data.get("index")) if isinstance(data, dict) else None
    return CommandFailed(f"{exc} ({where})", exc.error) if where else exc


def send_trajectory(client, traj) -> dict:
    """The trajectory part of ``run``'s parameters for a file read whole: its samples or moves, or
    the token of the upload its samples went to in chunks (when longer than one chunk)."""
    if traj.kind != "samples" or len(traj.t) <= UPLOAD_CHUNK_SAMPLES:
        return parse.to_run_params(traj, binary=True)
    # longer than one request line may be: sent in pieces, then run by its token
    token = None
    for cols in parse.chunk_params(parse.samples_to_columns(traj), UPLOAD_CHUNK_SAMPLES):
        token = _upload(client, token, cols)
    return {"upload": token}


def send_csv(client, path) -> tuple[parse.Samples, dict]:
    """A CSV file read block by block, each block uploaded as soon as the sample after it is read
    (a file of one block goes in the ``run`` request itself); the whole checked before its last
    block goes out.  The samples (derivatives as given: the daemon fills the rest) and the
    trajectory part of ``run``'s parameters.

    The next block is read while the daemon takes the one sent (its reply is awaited just before
    the next upload: the chunks arrive one after the other, in order).

    :raises TrajectoryFileError: the file is refused (file, line and column named)."""
    stream = files.CsvStream(str(path), UPLOAD_CHUNK_SAMPLES)
    token, pending, last = None, None, None
    try:
        for block in files.iter_csv(path, stream):
            if stream.finished:
                last = block
                continue
            if pending is not None:
                token = reply(client, pending, "upload")["upload"]
            if token is None:                     # the first chunk: its reply names the upload
                token = _upload(client, None, block)
            else:
                pending = client.send("upload", _upload_params(token, block))
        if pending is not None:
            token = reply(client, pending, "upload")["upload"]
        traj = stream.samples(fill=False)
        if token is None:
            return traj, parse.to_run_params(traj, binary=True)
        return traj, {"upload": _upload(client, token, last)}
    except CommandFailed as exc:          # a chunk refused: its sample's line in the file
        raise with_line(exc, stream.locate) from None


def _upload_params(token: str | None, cols: dict) -> dict:
    """The parameters of an ``upload`` request (a new upload when ``token`` is None) of a block's
    columns."""
    chunk = parse.columns_to_params(cols, binary=True)
    return {"samples": chunk} if token is None else {"upload": token, "samples": chunk}


def _upload(client, token: str | None, cols: dict) -> str:
    """One ``upload`` request of a block's columns, its reply awaited; its token."""
    return call(client, "upload", _upload_params(token, cols))["upload"]


def daemon_record_name(out: Path) -> str:
    """The name ``run --record OUT`` asks the daemon to record to: a new file under its runs_dir
    (the daemon writes nowhere else), copied to OUT afterwards with this user's permissions."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    return f"arrowctl/{out.stem}-{stamp}-{os.getpid()}{out.suffix.lower()}"


def fetch_record(result: dict, st: dict, out: Path) -> None:
    """Copy the daemon's recording of this run to ``out`` (through ``OUT.part``: an existing OUT
    is replaced whole or not at all), a CSV's sidecar ``.json`` first
    (:mod:`arrowd.telemetry.formats`); ``result`` then names OUT, and the daemon's file."""
    theirs = result.get("record") if isinstance(result, dict) else None
    last = st.get("last_record") or {}
    if not theirs or last.get("path") != theirs:
        raise CommandFailed(f"the run was not recorded (last recording: {last.get('path')})")
    if last.get("error"):
        raise CommandFailed(f"recording {theirs}: {last['error']}")
    copies = [(Path(theirs), out)]
    if out.suffix.lower() == ".csv" and os.path.exists(theirs + ".json"):
        copies.insert(0, (Path(theirs + ".json"), out.with_name(out.name + ".json")))
    for src, dst in copies:
        tmp = dst.with_name(dst.name + ".part")
        try:
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, tmp)
            os.replace(tmp, dst)
        except OSError as exc:
            try:
                tmp.unlink()
            except OSError:
                pass
            raise CommandFailed(f"cannot copy the recording {src} to {dst}: "
                                f"{exc.strerror or exc} (the daemon's copy stays)") from None
    result["record"] = str(out)
    result["daemon_record"] = theirs


def _duration_s(traj) -> float:
    if traj.kind == "samples":
        return float(traj.t[-1] - traj.t[0])
    return float(sum(m["duration"] + m.get("rest", 1.0) for m in traj.moves))
