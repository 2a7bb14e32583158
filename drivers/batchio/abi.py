"""The batched raw path's ABI: the C structs ``sendmmsg``/``recvmmsg`` take, as ctypes structures
and as numpy dtypes the kernels fill, and the layout of the arrays that the lanes
(:mod:`drivers.batchio.lanes`) lend to the kernels (the status array, the PDO tables, the context
of addresses).

Layouts (Linux, LP64: x86_64 and arm64; :data:`MMSGHDR` is checked against ctypes' layout of the
same structs, :class:`Mmsghdr`, in the tests)::

    struct iovec   { void *iov_base; size_t iov_len; }                                16 bytes
    struct msghdr  { void *msg_name; socklen_t msg_namelen; struct iovec *msg_iov;
                     size_t msg_iovlen; void *msg_control; size_t msg_controllen;
                     int msg_flags; }                                                 56 bytes
    struct mmsghdr { struct msghdr msg_hdr; unsigned int msg_len; }                    64 bytes
    struct pollfd  { int fd; short events; short revents; }                            8 bytes
"""

from __future__ import annotations

import ctypes
import sys

import numpy as np


class Iovec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class Msghdr(ctypes.Structure):
    _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32),
                ("msg_iov", ctypes.c_void_p), ("msg_iovlen", ctypes.c_size_t),
                ("msg_control", ctypes.c_void_p), ("msg_controllen", ctypes.c_size_t),
                ("msg_flags", ctypes.c_int)]


class Mmsghdr(ctypes.Structure):
    _fields_ = [("msg_hdr", Msghdr), ("msg_len", ctypes.c_uint)]


#: ``struct iovec``
IOVEC = np.dtype({"names": ["iov_base", "iov_len"], "formats": [np.uint64, np.uint64],
                  "offsets": [0, 8], "itemsize": 16})
#: ``struct mmsghdr``, the ``msghdr`` fields flattened
MMSGHDR = np.dtype({"names": ["msg_name", "msg_namelen", "msg_iov", "msg_iovlen", "msg_control",
                              "msg_controllen", "msg_flags", "msg_len"],
                    "formats": [np.uint64, np.uint32, np.uint64, np.uint64, np.uint64, np.uint64,
                                np.int32, np.uint32],
                    "offsets": [0, 8, 16, 24, 32, 40, 48, 56], "itemsize": 64})
MSG_LEN_WORD = 56 // 4            #: msg_len as a uint32 index within one mmsghdr
MMSGHDR_WORDS = 64 // 4

MSG_CONTROLLEN_WORD = 40 // 4               #: msg_controllen (size_t) as a uint32 index in an mmsghdr

#: frames read by one recvmmsg at most (rows of the receive buffer)
RX_ROWS = 64

# collect_kernel / drain_kernel results
DONE, OTHERS, INTERRUPTED, FAILED = 0, 1, 2, -1
# the status array: codec counters first (CyclicCodec.stale_frames, ...), then call results
ST_STALE, ST_BAD, ST_ERROR, ST_ERRNO, ST_LANE, ST_NOTHER, ST_HANDLED, ST_INDEX = range(8)
ST_SIZE = 8
# TPDO entry table columns: drive, feedback (maps 0x6064), slot (every-SYNC slot or -1), size in
# bytes, number of objects, then per object (kind, data offset, extras slot or 0)
E_DRIVE, E_FEEDBACK, E_SLOT, E_SIZE, E_NOBJ, E_OBJ = range(6)
E_PER_OBJ = 3
MAX_TPDO_OBJECTS = 64            #: objects of one TPDO at most (64 one-byte objects in a CAN FD frame)
E_COLS = E_OBJ + E_PER_OBJ * MAX_TPDO_OBJECTS
# object kinds of a TPDO entry: the cycle's own, then the extras' types (an object the cycle does not
# consume, decoded into the extras array as float64: integers exactly, REAL32 widened)
O_STATUSWORD, O_POSITION, O_VELOCITY, O_TORQUE, O_INPUTS = range(5)
O_I8, O_U8, O_I16, O_U16, O_I32, O_U32, O_F32 = range(5, 12)
TPDO_KIND = {0x6041: O_STATUSWORD, 0x6064: O_POSITION, 0x606C: O_VELOCITY, 0x6077: O_TORQUE,
             0x60FD: O_INPUTS}
#: an extra object's kind by its struct code (drivers.settings.EXTRA_TYPES)
EXTRA_KIND = {"b": O_I8, "B": O_U8, "h": O_I16, "H": O_U16, "i": O_I32, "I": O_U32, "f": O_F32}
# RPDO table columns: drive, byte offset of the frame's data in the frame buffer, number of
# objects, then per object (kind, offset): kind 0 controlword (u16), 1 target torque (i16)
R_DRIVE, R_DATA, R_NOBJ, R_OBJ = range(4)
R_COLS = R_OBJ + 2 * 2
RPDO_KIND = {0x6040: 0, 0x6071: 1}
# lookup table values besides an entry index
LUT_NONE, LUT_OTHER = -1, -2
# what became of one frame (drivers.batchio.kernels.take_frame): a TPDO taken, a frame for
# Python (heartbeat, EMCY, SDO reply, error frame), nobody's
F_TAKEN, F_HAND_OVER, F_IGNORED = 0, 1, 2


def layout_supported() -> str | None:
    """Why the batched path cannot run here (None when it can): Linux, LP64, little-endian, the
    struct layouts above, and libc's ``sendmmsg``/``recvmmsg``."""
    if not sys.platform.startswith("linux"):
        return f"sendmmsg/recvmmsg are Linux calls (this is {sys.platform})"
    if sys.byteorder != "little" or ctypes.sizeof(ctypes.c_void_p) != 8:
        return "the layouts here are those of a little-endian LP64 Linux"
    if (ctypes.sizeof(Iovec), ctypes.sizeof(Msghdr), ctypes.sizeof(Mmsghdr)) != (16, 56, 64):
        return "unexpected struct iovec/msghdr/mmsghdr sizes"
    libc = ctypes.CDLL(None, use_errno=True)
    for name in ("sendmmsg", "recvmmsg", "ppoll", "__errno_location"):
        if not hasattr(libc, name):
            return f"libc has no {name}"
    return None


# ---- the entry points: one context array (sizes, then the addresses of every array) instead of
# some 25 array arguments, since numba's dispatcher checks each argument on every call.
C_N, C_L, C_R, C_E, C_S, C_K, C_HAS_VELOCITY, C_HAS_INPUTS, C_STAMPED, C_TX_BYTES, C_X = range(11)
(A_TX_FDS, A_RX_FDS, A_FRESH, A_LANE_STATE, A_LANE_INIT, A_ST, A_TX_HDR, A_LANE_FIRST,
 A_TX_FRAMES, A_RTAB, A_PPN, A_MAXP, A_LAST_CW, A_TORQUE, A_RX_HDR, A_RX, A_LUT, A_ETAB, A_SEEN,
 A_OTHERS, A_STATUSWORD, A_COUNTS, A_TORQUE_FB, A_INPUTS, A_SCRATCH, A_M_PER_COUNT, A_POSITION_M,
 A_VELOCITY_M_S, A_HOME_SWITCH, A_MISSED, A_RX_CTL, A_SYNC_NS, A_FRAME, A_HOME_BITS,
 A_EXTRAS) = range(11, 11 + 35)
C_SIZE = 11 + 35
#: the context's arrays: (slot, attribute of the lanes (drivers.batchio.lanes), dtype); a context of
#: buses that go frame by frame (FrameLanes) has no sockets, and its socket slots stay 0
CONTEXT_ARRAYS = {
    A_TX_FDS: ("_tx_fds", np.int64), A_RX_FDS: ("_rx_fds", np.int64),
    A_FRESH: ("fresh", np.bool_), A_LANE_STATE: ("lane_state", np.int64),
    A_LANE_INIT: ("lane_init", np.int64), A_ST: ("st", np.int64), A_TX_HDR: ("tx_hdr32", np.uint32),
    A_LANE_FIRST: ("lane_first", np.int64), A_TX_FRAMES: ("tx_frames", np.uint8),
    A_RTAB: ("rtab", np.int64), A_PPN: ("ppn", np.float64), A_MAXP: ("maxp", np.float64),
    A_LAST_CW: ("last_cw", np.int64), A_TORQUE: ("torque", np.int64), A_RX_HDR: ("rx_hdr32", np.uint32),
    A_RX: ("rx", np.uint8), A_LUT: ("lut", np.int64), A_ETAB: ("etab", np.int64),
    A_SEEN: ("seen", np.int64), A_OTHERS: ("others", np.int64), A_STATUSWORD: ("statusword", np.uint16),
    A_COUNTS: ("counts", np.int64), A_TORQUE_FB: ("torque_permille", np.int16),
    A_INPUTS: ("digital_inputs", np.uint32), A_SCRATCH: ("scratch", np.int64),
    A_M_PER_COUNT: ("m_per_count", np.float64), A_POSITION_M: ("position_m", np.float64),
    A_VELOCITY_M_S: ("velocity_m_s", np.float64), A_HOME_SWITCH: ("home_switch", np.bool_),
    A_MISSED: ("missed", np.int64), A_RX_CTL: ("rx_ctl", np.int64),
    A_SYNC_NS: ("sync_ns", np.int64), A_FRAME: ("frame_row", np.uint8),
    A_HOME_BITS: ("home_bits", np.uint32), A_EXTRAS: ("extras", np.float64),
}
#: slots of a context only the batched path reads (the sockets' descriptors, headers and buffers)
SOCKET_SLOTS = (A_TX_FDS, A_RX_FDS, A_TX_HDR, A_LANE_FIRST, A_RX_HDR, A_RX, A_OTHERS, A_SCRATCH,
                A_RX_CTL, A_SYNC_NS)
#: end_cycle_kernel's failures: which of its three steps failed (st: errno, bus)
FAILED_COMMANDS, FAILED_DRAIN, FAILED_SYNC = -1, -2, -3


def warm_up_tables() -> dict:
    """The tables of one drive on one bus, for running each kernel once on dummy buses (the
    lanes' warm-up)."""
    return dict(n=1, tpdos=[(0, 0x181, 0, 6, [(0x6041, 0), (0x6064, 2)], True, 0)],
                rpdos=[(0, 0x201, 0, 4, [(0x6040, 0), (0x6071, 2)], bytes(4))], others=[[0x701]],
                lane_init=[(1, 1)], feedback=_DummyFeedback(1), counts=np.zeros((2, 1), np.int64),
                m_per_count=np.ones(1), permille_per_n=np.ones(1), max_permille=np.ones(1),
                last_cw=np.zeros(1, np.int64), torque=np.zeros(1, np.int64),
                st=np.zeros(ST_SIZE, np.int64), home_bits=np.array([4, 0], np.uint32),
                extras=np.zeros(1))


class NoSocket:
    """A socket whose every system call fails with EBADF (the warm-up's dummy buses)."""

    def fileno(self) -> int:
        return -1


class _DummyFeedback:
    def __init__(self, n: int):
        self.statusword = np.zeros(n, dtype=np.uint16)
        self.position_m = np.zeros(n)
        self.velocity_m_s = np.zeros(n)
        self.torque_permille = np.zeros(n, dtype=np.int16)
        self.digital_inputs = np.zeros(n, dtype=np.uint32)
        self.home_switch = np.zeros(n, dtype=bool)
        self.fresh = np.zeros(n, dtype=bool)
        self.missed = np.zeros(n, dtype=np.int64)


__all__ = ["NoSocket", "warm_up_tables", "A_EXTRAS", "C_X", "E_PER_OBJ", "EXTRA_KIND", "MAX_TPDO_OBJECTS",
           "O_I8", "O_U8", "O_I16", "O_U16", "O_I32", "O_U32", "O_F32", "A_COUNTS", "A_ETAB", "A_FRAME", "A_FRESH", "A_HOME_BITS", "A_HOME_SWITCH", "A_INPUTS",
           "A_LANE_FIRST", "A_LANE_INIT", "A_LANE_STATE", "A_LAST_CW", "A_LUT", "A_MAXP",
           "A_MISSED", "A_M_PER_COUNT", "A_OTHERS", "A_POSITION_M", "A_PPN", "A_RTAB", "A_RX",
           "A_RX_CTL", "A_RX_FDS", "A_RX_HDR", "A_SCRATCH", "A_SEEN", "A_ST", "A_STATUSWORD",
           "A_SYNC_NS", "A_TORQUE", "A_TORQUE_FB", "A_TX_FDS", "A_TX_FRAMES", "A_TX_HDR",
           "A_VELOCITY_M_S", "CONTEXT_ARRAYS", "C_E", "C_HAS_INPUTS", "C_HAS_VELOCITY", "C_K",
           "C_L", "C_N", "C_R", "C_S", "C_SIZE", "C_STAMPED", "C_TX_BYTES", "DONE", "E_COLS",
           "E_DRIVE", "E_FEEDBACK", "E_NOBJ", "E_OBJ", "E_SIZE", "E_SLOT", "FAILED",
           "FAILED_COMMANDS", "FAILED_DRAIN", "FAILED_SYNC", "F_HAND_OVER", "F_IGNORED",
           "F_TAKEN", "INTERRUPTED", "IOVEC", "Iovec", "LUT_NONE", "LUT_OTHER", "MMSGHDR",
           "MMSGHDR_WORDS", "MSG_CONTROLLEN_WORD", "MSG_LEN_WORD", "Mmsghdr", "Msghdr", "OTHERS",
           "O_INPUTS", "O_POSITION", "O_STATUSWORD", "O_TORQUE", "O_VELOCITY", "RPDO_KIND",
           "RX_ROWS", "R_COLS", "R_DATA", "R_DRIVE", "R_NOBJ", "R_OBJ", "SOCKET_SLOTS", "ST_BAD",
           "ST_ERRNO", "ST_ERROR", "ST_HANDLED", "ST_INDEX", "ST_LANE", "ST_NOTHER", "ST_SIZE",
           "ST_STALE", "TPDO_KIND", "layout_supported"]
