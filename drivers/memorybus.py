"""A CAN bus in memory for one thread: two ends, each with a ring of SocketCAN frames.

The in-process soft plant and the master it answers run in one thread (the cycle lets the plant
handle its frames before it reads the feedback: ``arrowd.canopen_hw``), so the frames between them
need no kernel: :func:`memory_end_pair` gives two :class:`MemoryEnd` objects that look, to the raw
path, like the two ends of an AF_UNIX datagram socket pair (``send``, ``recv_into``, ``fileno``,
``setsockopt``/``getsockopt`` of SO_TIMESTAMPNS, ``close``), and :class:`drivers.pairbus.PairBus`
wraps either.  A lockstep cycle exchanges 19 frames with the plant: through the rings none of them
costs a system call (``bench/lockstep_profile.py`` prints the master's and the plant's shares).

The compiled raw path (:mod:`drivers.batchio`, the plant's drive kernels) calls
:func:`ring_sendmmsg`, :func:`ring_recvmmsg` and :func:`ring_waiting` where it would call
``sendmmsg``, ``recvmmsg`` and ``ppoll`` on a socket: an end's ``fileno()`` is a handle,
``MEMORY_TAG | address of the end's array`` (no file descriptor is that large), and the same
``struct mmsghdr`` arrays go in and come out:

- a frame is one datagram of ``struct can_frame`` (16 bytes) or ``struct canfd_frame`` (72 bytes)
  gathered from its iovecs; any other size is refused with EINVAL, as a CAN_RAW socket does;
- ``msg_len`` is the datagram's size on send and the bytes copied on receive (MSG_TRUNC in
  ``msg_flags`` when the iovecs were shorter);
- a receiving end with SO_TIMESTAMPNS on gets one ``SCM_TIMESTAMPNS`` control message per frame
  (the CLOCK_REALTIME time of the ``sendmmsg`` that queued it, as AF_UNIX stamps at send), or
  ``msg_controllen`` 0 and MSG_CTRUNC when the control buffer is too small;
- a full ring refuses with EAGAIN (as a full socket buffer with MSG_DONTWAIT), a closed end with
  EBADF, a send to a closed end with ECONNREFUSED; ``sendmmsg`` returns the frames queued before a
  refusal, or the refusal when it is the first.

One thread: nothing can arrive on an end while the thread that would send it waits, so a wait on
an empty end (``ppoll`` in the kernels, ``recv`` with a timeout in python-can) sleeps its timeout
out and finds nothing, as on the socket pair.  A bus for two threads (a plant in its own thread)
is :func:`drivers.pairbus.bus_pair`'s socket pair.
"""

from __future__ import annotations

import errno as _errno
import os
import time

import numba
import numpy as np

from drivers.canframe import CAN_MTU, CANFD_MTU
from drivers.syscalls import (
    CMSG_HEADER,
    CONTROLLEN,
    EAGAIN,
    EBADF,
    ECONNREFUSED,
    EINVAL,
    MSG_CTRUNC,
    MSG_TRUNC,
    SO_TIMESTAMPNS,
    SOL_SOCKET,
    _ptr,
    realtime_ns,
)

#: an end's handle (``fileno()``) is this bit or'ed with its array's address
MEMORY_TAG = 1 << 62
#: frames a ring holds (a lockstep cycle queues a few dozen at most; AF_UNIX's 1 MB buffer held
#: about as many)
RING_FRAMES = 1024

# a ring (int64): read and write counts, capacity, addresses of its frames/sizes/stamps, whether
# its reader wants timestamps, whether its reader is closed; scratch: a timespec for the clock,
# a control message (cmsghdr + timespec) for the reader
Q_HEAD, Q_TAIL, Q_CAP, Q_FRAMES, Q_SIZES, Q_STAMPS, Q_STAMPED, Q_CLOSED, Q_CLOCK = range(9)
Q_CMSG = Q_CLOCK + 2
Q_SIZE = Q_CMSG + 4
# an end (int64): the address of the ring it reads, of the ring it writes, whether it is closed
E_OWN, E_PEER, E_CLOSED = range(3)
E_SIZE = 3

_jit = numba.njit(cache=True)


@_jit
def _ring(address):
    return numba.carray(_ptr(address), (Q_SIZE,), np.int64)


@_jit
def _end(handle):
    return numba.carray(_ptr(handle - MEMORY_TAG), (E_SIZE,), np.int64)


@_jit
def _slots(q):
    """A ring's frames (cap, 72), datagram sizes and send stamps."""
    cap = q[Q_CAP]
    return (numba.carray(_ptr(q[Q_FRAMES]), (cap, CANFD_MTU), np.uint8),
            numba.carray(_ptr(q[Q_SIZES]), (cap,), np.int64),
            numba.carray(_ptr(q[Q_STAMPS]), (cap,), np.int64))


@_jit
def _headers(hdr_address, n):
    """``n`` struct mmsghdr at ``hdr_address`` as 64-bit and 32-bit words."""
    return (numba.carray(_ptr(hdr_address), (n * 8,), np.uint64),
            numba.carray(_ptr(hdr_address), (n * 16,), np.uint32))


@_jit
def ring_sendmmsg(handle, hdr_address, n):
    """``sendmmsg`` of ``n`` mmsghdrs at ``hdr_address`` to the peer's ring: the number queued, or
    -errno when the first is refused (module docstring)."""
    end = _end(handle)
    if end[E_CLOSED]:
        return -EBADF
    q = _ring(end[E_PEER])
    if q[Q_CLOSED]:
        return -ECONNREFUSED
    cap = q[Q_CAP]
    frames, sizes, stamps = _slots(q)
    hdr, hdr32 = _headers(hdr_address, n)
    stamp = np.int64(0)
    if q[Q_STAMPED]:
        stamp = realtime_ns(q[Q_CLOCK:])
    for k in range(n):
        if q[Q_TAIL] - q[Q_HEAD] >= cap:
            return k if k > 0 else -EAGAIN
        niov = np.int64(hdr[k * 8 + 3])
        iov = numba.carray(_ptr(np.int64(hdr[k * 8 + 2])), (niov * 2,), np.uint64)
        size = np.int64(0)
        for v in range(niov):
            size += np.int64(iov[2 * v + 1])
        if size != CAN_MTU and size != CANFD_MTU:
            return k if k > 0 else -EINVAL
        slot = q[Q_TAIL] % cap
        at = 0
        for v in range(niov):
            length = np.int64(iov[2 * v + 1])
            src = numba.carray(_ptr(np.int64(iov[2 * v])), (length,), np.uint8)
            for b in range(length):
                frames[slot, at + b] = src[b]
            at += length
        sizes[slot] = size
        stamps[slot] = stamp
        hdr32[k * 16 + 14] = size
        q[Q_TAIL] += 1
    return n


@_jit
def ring_recvmmsg(handle, hdr_address, n):
    """``recvmmsg`` of at most ``n`` frames from the end's ring into the mmsghdrs at
    ``hdr_address`` (never waits): the number received, or -EAGAIN when the ring is empty,
    -EBADF when the end is closed."""
    end = _end(handle)
    if end[E_CLOSED]:
        return -EBADF
    q = _ring(end[E_OWN])
    waiting = q[Q_TAIL] - q[Q_HEAD]
    if waiting <= 0:
        return -EAGAIN
    cap = q[Q_CAP]
    frames, sizes, stamps = _slots(q)
    hdr, hdr32 = _headers(hdr_address, n)
    m = min(n, waiting)
    cmsg = q[Q_CMSG:Q_CMSG + 2]                    # struct cmsghdr, then the timespec: one scratch
    cmsg[1] = SOL_SOCKET | (SO_TIMESTAMPNS << 32)
    timespec = q[Q_CMSG + 2:Q_CMSG + 4]
    cmsg_bytes = numba.carray(_ptr(cmsg.ctypes.data), (CMSG_HEADER,), np.uint8)
    timespec_bytes = numba.carray(_ptr(timespec.ctypes.data), (CONTROLLEN - CMSG_HEADER,), np.uint8)
    for k in range(m):
        slot = q[Q_HEAD] % cap
        size = sizes[slot]
        niov = np.int64(hdr[k * 8 + 3])
        iov = numba.carray(_ptr(np.int64(hdr[k * 8 + 2])), (niov * 2,), np.uint64)
        at = 0
        for v in range(niov):
            length = min(np.int64(iov[2 * v + 1]), size - at)
            if length <= 0:
                break
            dst = numba.carray(_ptr(np.int64(iov[2 * v])), (length,), np.uint8)
            for b in range(length):
                dst[b] = frames[slot, at + b]
            at += length
        flags = MSG_TRUNC if at < size else 0
        control = np.int64(hdr[k * 8 + 4])
        if q[Q_STAMPED]:                           # as the kernel's put_cmsg
            space = np.int64(hdr[k * 8 + 5]) if control != 0 else 0
            if space < CMSG_HEADER:
                hdr[k * 8 + 5] = 0
                flags |= MSG_CTRUNC
            else:
                cmlen = min(space, CONTROLLEN)
                timespec[0] = stamps[slot] // 1000000000
                timespec[1] = stamps[slot] % 1000000000
                c = numba.carray(_ptr(control), (cmlen,), np.uint8)
                cmsg[0] = cmlen
                for b in range(CMSG_HEADER):
                    c[b] = cmsg_bytes[b]
                for b in range(cmlen - CMSG_HEADER):
                    c[CMSG_HEADER + b] = timespec_bytes[b]
                hdr[k * 8 + 5] = cmlen
                if cmlen < CONTROLLEN:
                    flags |= MSG_CTRUNC
        else:
            hdr[k * 8 + 5] = 0
        hdr32[k * 16 + 12] = flags
        hdr32[k * 16 + 14] = at
        q[Q_HEAD] += 1
    return m


@_jit
def ring_waiting(handle):
    """Frames waiting on the end's ring, or -EBADF when the end is closed."""
    end = _end(handle)
    if end[E_CLOSED]:
        return -EBADF
    q = _ring(end[E_OWN])
    return q[Q_TAIL] - q[Q_HEAD]


def _new_ring(frames: int) -> dict:
    ring = {"q": np.zeros(Q_SIZE, dtype=np.int64),
            "frames": np.zeros((frames, CANFD_MTU), dtype=np.uint8),
            "sizes": np.zeros(frames, dtype=np.int64), "stamps": np.zeros(frames, dtype=np.int64)}
    q = ring["q"]
    q[Q_CAP] = frames
    q[Q_FRAMES], q[Q_SIZES], q[Q_STAMPS] = (ring[k].ctypes.data for k in ("frames", "sizes", "stamps"))
    return ring


class MemoryEnd:
    """One end of a :func:`memory_end_pair`: what it sends, the other end receives (never itself).

    The socket calls the raw path makes, on the rings (module docstring for their semantics); each
    goes through the same compiled calls as the kernels', with one preallocated row.
    """

    def __init__(self, own: dict, peer: dict, name: str = "memory"):
        self.name = name
        self._own, self._peer = own, peer          # the rings' arrays, kept alive by both ends
        self._end = np.zeros(E_SIZE, dtype=np.int64)
        self._end[E_OWN], self._end[E_PEER] = own["q"].ctypes.data, peer["q"].ctypes.data
        self._handle = MEMORY_TAG | self._end.ctypes.data
        self._row = np.zeros(CANFD_MTU, dtype=np.uint8)
        self._iov = np.zeros(2, dtype=np.uint64)
        self._iov[0] = self._row.ctypes.data
        self._hdr = np.zeros(8, dtype=np.uint64)            # one struct mmsghdr
        self._hdr[2], self._hdr[3] = self._iov.ctypes.data, 1
        self._hdr32 = self._hdr.view(np.uint32)

    def fileno(self) -> int:
        """The handle the compiled calls take (-1 once closed: they fail with EBADF then)."""
        return -1 if self._end[E_CLOSED] else self._handle

    @property
    def closed(self) -> bool:
        return bool(self._end[E_CLOSED])

    def send(self, data, flags: int = 0) -> int:
        """Queue one frame (16 or 72 bytes) on the peer's ring; its size.

        :raises BlockingIOError: the ring is full; ``OSError``: EINVAL (another size), EBADF
            (this end closed), ECONNREFUSED (the peer closed)."""
        view = memoryview(data).cast("B")
        n = view.nbytes
        if n > CANFD_MTU:
            raise OSError(EINVAL, f"{self.name}: a {n}-byte datagram is no CAN frame")
        self._row[:n] = view
        self._iov[1] = n
        r = ring_sendmmsg(self._handle, self._hdr.ctypes.data, 1)
        if r < 0:
            self._fail(r)
        return n

    def recv_into(self, buffer, nbytes: int = 0, flags: int = 0) -> int:
        """The next frame into ``buffer`` (at most ``nbytes`` bytes, 0: its length); the bytes
        copied.  Never waits (every caller passes MSG_DONTWAIT).

        :raises BlockingIOError: nothing waits; ``OSError``: EBADF (this end closed)."""
        view = memoryview(buffer).cast("B")
        limit = min(nbytes or view.nbytes, view.nbytes, CANFD_MTU)
        self._iov[1] = limit
        self._hdr[5] = 0
        r = ring_recvmmsg(self._handle, self._hdr.ctypes.data, 1)
        if r < 0:
            self._fail(r)
        got = int(self._hdr32[14])
        view[:got] = self._row[:got]
        return got

    def wait_readable(self, timeout: float | None) -> bool:
        """True when a frame waits; else (one thread: nothing can arrive meanwhile) sleep out
        ``timeout`` and False.  None: wait forever, which in one thread is a hang, so refused.

        :raises OSError: EBADF (this end closed)."""
        r = ring_waiting(self._handle)
        if r < 0:
            self._fail(r)
        if r > 0:
            return True
        if timeout is None:
            raise ValueError(f"{self.name}: an endless wait on a memory bus, where nothing can "
                             "arrive while this thread waits")
        if timeout > 0:
            time.sleep(timeout)
        return False

    def _fail(self, r: int):
        e = -int(r)
        text = f"{self.name}: {os.strerror(e)}"
        if e == EAGAIN:
            raise BlockingIOError(e, text)
        if e == ECONNREFUSED:
            raise ConnectionRefusedError(e, text)
        raise OSError(e, text)

    def setsockopt(self, level: int, option: int, value) -> None:
        """SO_TIMESTAMPNS (on: every frame this end receives carries its send time); nothing else."""
        if (level, option) != (SOL_SOCKET, SO_TIMESTAMPNS):
            raise OSError(_errno.ENOPROTOOPT, f"{self.name}: only SO_TIMESTAMPNS is an option here")
        self._own["q"][Q_STAMPED] = 1 if int(value) else 0

    def getsockopt(self, level: int, option: int) -> int:
        if (level, option) != (SOL_SOCKET, SO_TIMESTAMPNS):
            raise OSError(_errno.ENOPROTOOPT, f"{self.name}: only SO_TIMESTAMPNS is an option here")
        return int(self._own["q"][Q_STAMPED])

    def close(self) -> None:
        """Close this end: its calls fail with EBADF, the peer's sends with ECONNREFUSED."""
        self._end[E_CLOSED] = 1
        self._own["q"][Q_CLOSED] = 1
        self._own["q"][Q_HEAD] = self._own["q"][Q_TAIL]      # what waited is gone with the end

    def __repr__(self) -> str:
        return f"<MemoryEnd {self.name!r}{' closed' if self.closed else ''}>"


_warm = False


def warm_up() -> None:
    """Compile (or load from numba's cache) the three calls for Python's use, outside any cycle."""
    global _warm
    if _warm:
        return
    a, b = memory_end_pair("warm-up", warm=False)
    a.send(bytes(CAN_MTU))
    b.wait_readable(0.0)
    b.recv_into(bytearray(CANFD_MTU))
    _warm = True


def memory_end_pair(name: str = "memory", frames: int = RING_FRAMES, *,
                    warm: bool = True) -> tuple[MemoryEnd, MemoryEnd]:
    """Two connected ends, each reading its own ring of ``frames`` frames."""
    if warm:
        warm_up()
    r1, r2 = _new_ring(frames), _new_ring(frames)
    return MemoryEnd(r1, r2, name), MemoryEnd(r2, r1, name)


__all__ = ["MemoryEnd", "memory_end_pair", "ring_sendmmsg", "ring_recvmmsg", "ring_waiting",
           "MEMORY_TAG", "RING_FRAMES"]
