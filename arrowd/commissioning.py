"""``arrowd --print-config NAME`` and ``arrowd --config F --dump-drives DIR``: starting a cell.

``--print-config`` writes a shipped configuration (or the simulated drive's EDS) to stdout, the
start of a cell's own file; without a name it lists them.  ``--dump-drives`` boots the drives of a
configuration (NMT reset, boot-up, device type, identity, supported modes: the checks of a start)
without configuring them (a drive that has not booted within ``buses.boot_timeout_ms`` fails it,
unless ``buses.boot_wait_s`` gives a longer wait), reads every readable object of each by SDO and writes one DCF per drive,
``DIR/<name>-node<N>.dcf`` (:func:`drivers.commissioning.dump_drive`): what the drive holds after
its own boot, which canopen's ``import_od`` reads back and ``drives.*.dcf`` can apply.  On a
configuration with the in-process soft plant the simulated drives answer.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from arrowd import shipped
from arrowd.canopen_hw import CanopenHardware
from arrowd.config import load_config
from arrowd.errors import ArrowdError
from drivers.errors import CanopenError

log = logging.getLogger("arrowd.commissioning")


def print_config(name: str) -> int:
    """Write the shipped file ``name`` to stdout (``""``: list the shipped files); 1 if unknown."""
    if not name:
        print("shipped configuration files (arrowd --print-config NAME > FILE):")
        for n in shipped.names("config"):
            print(f"  {n}")
        return 0
    try:
        sys.stdout.write(shipped.text(name))
    except FileNotFoundError as exc:
        print(f"arrowd: --print-config: {exc}", file=sys.stderr)
        return 1
    return 0


def dump_drives(config_path: str, out_dir: str | Path) -> list[tuple[Path, int, list[str]]]:
    """Boot the drives of ``config_path`` and write one DCF per drive into ``out_dir``.
    Returns ``(path, objects read, refusals)`` per drive.

    :raises ArrowdError: a bad configuration; :raises CanopenError: a bus or a drive failed.
    """
    cfg = load_config(config_path)
    logging.getLogger("canopen").setLevel(logging.WARNING)
    hw = CanopenHardware.from_config(cfg)
    out = []
    try:
        if hw.plant is not None:
            hw.plant.start()
        master = hw.master
        if master.BOOT_WAIT_S is None:     # a one-shot command: no indefinite wait for a service
            master.BOOT_WAIT_S = 0.0
        master.boot()
        for i, d in enumerate(master.drives):
            path = Path(out_dir) / f"{d.name}-node{d.node_id}.dcf"
            n, refused = master.dump_drive(i, path)
            for line in refused:
                log.warning("%s", line)
            out.append((path, n, refused))
    finally:
        hw.close()
    return out


def dump_drives_main(config_path: str, out_dir: str) -> int:
    try:
        dumped = dump_drives(config_path, out_dir)
    except (ArrowdError, CanopenError) as exc:
        print(f"arrowd: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("arrowd: --dump-drives interrupted", file=sys.stderr)
        return 130
    for path, n, refused in dumped:
        note = f", {len(refused)} refused to be read" if refused else ""
        print(f"{path}: {n} objects{note}")
    return 0
