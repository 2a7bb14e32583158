"""The receive side of one raw bus for the drive bank (:mod:`sim_plant.drivebank`).

:class:`RawReceiver` reads a raw CAN socket with ``recvmmsg`` into preallocated rows and stores the
RPDOs of the bank's drives in the bank's arrays in one kernel call
(:func:`sim_plant.drive_kernels.drain_rpdos`), handing every other frame back to the plant; with
:meth:`RawReceiver.attach_sync` it also answers the port's SYNCs in the kernel
(:func:`sim_plant.drive_kernels.drain_port`), on the bank's arrays and the compiled dynamics'.
"""

from __future__ import annotations

import os

import numpy as np

from drivers import batchio
from drivers.canframe import HEADER
from sim_plant import drive_kernels as K
from sim_plant.drives import SimDrive


class RawReceiver:
    """The receive side of one raw bus for the bank: ``recvmmsg`` into preallocated rows, the
    RPDOs of the bank's drives stored by :func:`sim_plant.drive_kernels.drain_rpdos`, every other
    frame handed back one at a time (in the order received).  ``bank`` in its methods is the
    :class:`sim_plant.drivebank.DriveBank` whose arrays the kernels fill."""

    ROWS = 64

    def __init__(self, name: str, sock):
        self.name = name
        self._fd = sock.fileno()
        R = self.ROWS
        self.rows = np.zeros((R, K.CANFD_MTU), dtype=np.uint8)
        self._iov = np.zeros(R, dtype=batchio.IOVEC)
        self._iov["iov_base"] = self.rows.ctypes.data + np.arange(R, dtype=np.uint64) * K.CANFD_MTU
        self._iov["iov_len"] = K.CANFD_MTU
        self._hdr = np.zeros(R, dtype=batchio.MMSGHDR)
        self._hdr["msg_iov"] = self._iov.ctypes.data + np.arange(R, dtype=np.uint64) * 16
        self._hdr["msg_iovlen"] = 1
        self._hdr32 = self._hdr.view(np.uint32)
        self._address = self._hdr.ctypes.data
        self.state = np.zeros(K.R_SIZE, dtype=np.int64)
        self._mv = memoryview(self.rows.reshape(-1))
        #: can_id -> drive << RPDO_SHIFT | RPDO whose pending data the frame is (-1: Python's)
        self.lut = np.full(0x800, -1, dtype=np.int64)
        #: drain_syncing's context (attach_sync; None: the SYNCs are answered by SimPlant._on_sync)
        self._sync = None

    def route(self, table: dict, drives: list) -> None:
        """The lookup table from a port's COB-ID table (``SimPlant._tables[k]``): each RPDO to the
        bank's row of its drive (a ``BankDrive``) and the drive's RPDO it is stored in."""
        self.lut[:] = -1
        for cob, (kind, d) in table.items():
            if kind == 3 and 0 <= cob < 0x800:
                self.lut[cob] = d._i << K.RPDO_SHIFT | d._rpdo_slot[cob]

    def drain(self, bank, all_other: bool) -> int:
        """One :func:`drain_rpdos` call: DRAIN_DONE or DRAIN_OTHER (:meth:`other` is the frame).

        :raises OSError: the socket failed (as ``recv_into`` raises it on the frame-by-frame path:
            the daemon's cycle takes it as the in-process plant's bus failing)."""
        while True:
            r = K.drain_rpdos(self._fd, self._hdr32, self._address, self.rows, self.state, self.lut,
                              all_other, bank.ist, bank.rx, bank.rpdo)
            if r == K.DRAIN_INTERRUPTED:
                continue
            if r == K.DRAIN_FAILED:
                raise self._socket_error()
            return r

    def _socket_error(self) -> OSError:
        """The error of the last DRAIN_FAILED (its errno)."""
        e = int(self.state[K.R_ERRNO])
        return OSError(e, os.strerror(e))

    def attach_sync(self, bank, port_drives: np.ndarray, batch, dyn) -> None:
        """Let :meth:`drain_syncing` answer this port's SYNCs in the kernel
        (:func:`sim_plant.drive_kernels.drain_port`): the bank's arrays, the port's drives (global
        indices), its raw batch (``sim_plant.rawbatch.RawBatch``: rows, iovecs, socket) and the
        compiled dynamics' state, encoder reading and home switches (``RobotPlant``), by address."""
        ctx = np.zeros(K.X_SIZE, dtype=np.int64)
        switches = np.zeros(dyn.n, dtype=bool)
        cnt = np.zeros(2, dtype=np.int64)
        drives = np.ascontiguousarray(port_drives, dtype=np.int64)
        arrays = {K.X_RX_HDR: self._hdr, K.X_RX_ROWS: self.rows, K.X_STATE: self.state, K.X_LUT: self.lut,
                  K.X_IST: bank.ist, K.X_FST: bank.fst, K.X_PAR: bank.par, K.X_RX: bank.rx,
                  K.X_RPDO: bank.rpdo, K.X_MT: bank.mt, K.X_TPDO: bank.tpdo, K.X_DRIVES: drives, K.X_TX_HDR: batch._hdr,
                  K.X_TX_ROWS: batch.rows, K.X_TX_IOV: batch._iov, K.X_CNT: cnt, K.X_ST: batch._st,
                  K.X_Q: dyn.q, K.X_S: dyn._S, K.X_P: dyn._P, K.X_MEAS: dyn._meas,
                  K.X_HOME: dyn.home_switch_m, K.X_SWITCH: switches}
        for slot, a in arrays.items():
            if not a.flags.c_contiguous:
                raise ValueError(f"{self.name}: the SYNC kernel's array {slot} is not contiguous")
            ctx[slot] = a.ctypes.data
        ctx[K.X_RX_FD], ctx[K.X_TX_FD] = self._fd, batch._sock.fileno()
        ctx[K.X_R], ctx[K.X_NB], ctx[K.X_ND], ctx[K.X_NJ] = self.ROWS, bank.ist.shape[0], drives.size, dyn.n
        ctx[K.X_NS], ctx[K.X_NP], ctx[K.X_TXR] = dyn._S.size, dyn._P.size, batch.rows.shape[0]
        self._sync = (ctx, arrays, cnt, batch, dyn, dyn.home_switch_m)

    def sync_ready(self) -> bool:
        """True when :meth:`attach_sync`'s arrays are still the dynamics' (a rebound
        ``home_switch_m`` or a sample the kernel does not take detaches it)."""
        sync = self._sync
        return sync is not None and sync[4].home_switch_m is sync[5] and sync[4].compiled_sample_ready()

    def drain_syncing(self, bank, all_other: bool, syncs: bool, budget: int) -> int:
        """:meth:`drain` that answers up to ``budget`` SYNCs in the kernel when ``syncs``
        (:func:`sim_plant.drive_kernels.drain_port`; :meth:`synced` counts them).  DRAIN_DIVERGED:
        the dynamics' reading is not finite.

        :raises OSError: the socket failed.
        :raises BusError: a flush of the TPDOs failed (as the batch's own flush raises it)."""
        ctx, _, cnt, batch, dyn, _ = self._sync
        st = self.state
        st[K.R_BUDGET] = budget
        cnt[0] = batch.count
        while True:
            r = K.drain_port(ctx, all_other, syncs, dyn.dt, SimDrive.OVERCURRENT_TIME_S)
            if r == K.DRAIN_INTERRUPTED:
                continue
            batch.count = int(cnt[0])
            if r == K.DRAIN_FAILED:
                raise self._socket_error()
            if r == K.DRAIN_SEND_FAILED:
                batch.failed(int(cnt[1]), int(batch._st[batchio.ST_ERRNO]))
            return r

    def synced(self) -> int:
        """SYNCs answered by the kernel since the last call."""
        return self._take(K.R_SYNCS)

    def handled(self) -> int:
        """Frames stored by the kernel since the last call."""
        return self._take(K.R_HANDLED)

    def _take(self, slot: int) -> int:
        """A counter of the kernel's state, reset."""
        st = self.state
        n = st.item(slot)
        if n:
            st[slot] = 0
        return n

    def other(self) -> tuple[int, bytes]:
        """The frame of the last DRAIN_OTHER as ``(can_id, data)`` (as ``SimPlant._drain`` reads it)."""
        k = self.state.item(K.R_ROW)
        at = k * K.CANFD_MTU
        cid, n = HEADER.unpack_from(self._mv, at)
        if self._hdr32.item(k * K.MMSGHDR_WORDS + K.MSG_LEN_WORD) < K.CAN_MTU:
            n = 0
        return cid, bytes(self._mv[at + K.DATA_OFFSET:at + K.DATA_OFFSET + n])

