"""``arrowctl run FILE``: a trajectory file checked, sent (in pieces when it is long), run, and its
recording copied back.  Imported only for ``run``: the trajectory files need numpy."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

from arrowd.cli.calls import CommandFailed, call, finish_motion
from arrowd.config import load_model
from arrowd.errors import ArrowdError
from arrowd.trajectory import files, parse

#: samples per ``upload`` request: about 0.3 MB of JSON, well inside the daemon's line limit
UPLOAD_CHUNK_SAMPLES = 1000


def cmd_run(client, args) -> int:
    model = None
    if args.config:
        try:
            model = load_model(args.config)
        except ArrowdError as exc:
            raise CommandFailed(str(exc)) from None
    try:
        traj = files.load_trajectory(args.file, model)
    except parse.TrajectoryFileError as exc:
        raise CommandFailed(str(exc)) from None
    params = parse.to_run_params(traj)
    if "samples" in params and len(params["samples"]["t"]) > UPLOAD_CHUNK_SAMPLES:
        # longer than one request line may be: sent in pieces, then run by its token
        token = None
        for chunk in parse.chunk_params(params.pop("samples"), UPLOAD_CHUNK_SAMPLES):
            token = call(client, "upload", {"samples": chunk} if token is None
                         else {"upload": token, "samples": chunk})["upload"]
        params["upload"] = token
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
        data = (exc.error or {}).get("data") or {}
        where = parse.locate(traj, data.get("index")) if isinstance(data, dict) else None
        if where:
            raise CommandFailed(f"{exc} ({where})", exc.error) from None
        raise
    if out is not None and args.no_wait and not args.json:
        print(f"run: recording to the daemon's {result.get('record')} (with --no-wait it stays there)")
    after = None if out is None else (lambda st: fetch_record(result, st, out))
    return finish_motion(client, args, "run", result, after=after)


def daemon_record_name(out: Path) -> str:
    """The name ``run --record OUT`` asks the daemon to record to: a new file under its runs_dir
    (the daemon writes nowhere else), copied to OUT afterwards with this user's permissions."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    return f"arrowctl/{out.stem}-{stamp}-{os.getpid()}{out.suffix.lower()}"


def fetch_record(result: dict, st: dict, out: Path) -> None:
    """Copy the daemon's recording of this run to ``out`` (through ``OUT.part``: an existing OUT
    is replaced whole or not at all); ``result`` then names OUT, and the daemon's file."""
    theirs = result.get("record") if isinstance(result, dict) else None
    last = st.get("last_record") or {}
    if not theirs or last.get("path") != theirs:
        raise CommandFailed(f"the run was not recorded (last recording: {last.get('path')})")
    if last.get("error"):
        raise CommandFailed(f"recording {theirs}: {last['error']}")
    tmp = out.with_name(out.name + ".part")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(theirs, tmp)
        os.replace(tmp, out)
    except OSError as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise CommandFailed(f"cannot copy the recording {theirs} to {out}: {exc.strerror or exc} "
                            f"(the daemon's copy stays)") from None
    result["record"] = str(out)
    result["daemon_record"] = theirs


def _duration_s(traj) -> float:
    if traj.kind == "samples":
        return float(traj.t[-1] - traj.t[0])
    return float(sum(m["duration"] + m.get("rest", 1.0) for m in traj.moves))
