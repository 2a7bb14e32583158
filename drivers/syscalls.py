"""libc's calls for numba kernels: ``send``, ``sendmmsg``, ``recvmmsg``, ``ppoll``,
``clock_gettime``, ``nanosleep`` and ``errno``, declared as external symbols so that the compiled
code that makes them is cacheable (numba's ``cache=True``), and the integer-address-to-pointer
intrinsic the kernels map their preallocated arrays with.

Used by :mod:`drivers.batchio` (the cycle's batched raw path), :mod:`drivers.memorybus` (the
in-process bus's rings) and the soft plant's drive kernels; nothing here allocates or blocks
except :func:`sleep_s`.
"""

from __future__ import annotations

import errno as _errno

import numba
import numpy as np
from numba import types as nt
from numba.core import cgutils
from numba.extending import intrinsic

MSG_DONTWAIT = 0x40
MSG_CTRUNC, MSG_TRUNC = 0x08, 0x20
POLLIN = 0x001
CLOCK_REALTIME, CLOCK_MONOTONIC = 0, 1
EAGAIN, EINTR, EBADF, EINVAL, ECONNREFUSED = (_errno.EAGAIN, _errno.EINTR, _errno.EBADF,
                                              _errno.EINVAL, _errno.ECONNREFUSED)
SOL_SOCKET, SO_TIMESTAMPNS = 1, 35          #: SCM_TIMESTAMPNS is SO_TIMESTAMPNS (asm-generic/socket.h)
CMSG_HEADER = 16                            #: sizeof(struct cmsghdr)
CONTROLLEN = 32                             #: CMSG_SPACE(sizeof(struct timespec)): one timestamp


@intrinsic
def _ptr(typingctx, address):
    """An integer address as ``void *``."""
    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)
    return nt.voidptr(nt.intp), codegen


#: ``_ptr`` for other packages' kernels that map preallocated arrays by address (arrowd.loop.steady)
address_pointer = _ptr

c_send = nt.ExternalFunction("send", nt.intp(nt.intc, nt.voidptr, nt.uintp, nt.intc))
c_sendmmsg = nt.ExternalFunction("sendmmsg", nt.intc(nt.intc, nt.voidptr, nt.uintc, nt.intc))
c_recvmmsg = nt.ExternalFunction("recvmmsg", nt.intc(nt.intc, nt.voidptr, nt.uintc, nt.intc,
                                                     nt.voidptr))
c_ppoll = nt.ExternalFunction("ppoll", nt.intc(nt.voidptr, nt.uintp, nt.voidptr, nt.voidptr))
c_clock_gettime = nt.ExternalFunction("clock_gettime", nt.intc(nt.intc, nt.voidptr))
c_nanosleep = nt.ExternalFunction("nanosleep", nt.intc(nt.voidptr, nt.voidptr))
c_errno_location = nt.ExternalFunction("__errno_location", nt.voidptr())

_jit = numba.njit(cache=True)


@_jit
def get_errno():
    return numba.carray(c_errno_location(), (1,), np.int32)[0]


@_jit
def monotonic(scratch):
    """CLOCK_MONOTONIC in seconds (time.monotonic's clock); scratch[0:2] is the timespec."""
    c_clock_gettime(CLOCK_MONOTONIC, _ptr(scratch.ctypes.data))
    return scratch[0] + scratch[1] * 1e-9


@_jit
def realtime_ns(scratch):
    """CLOCK_REALTIME in ns, the clock of the kernel's receive timestamps (SO_TIMESTAMPNS)."""
    c_clock_gettime(CLOCK_REALTIME, _ptr(scratch.ctypes.data))
    return scratch[0] * 1000000000 + scratch[1]


@_jit
def sleep_s(seconds, scratch):
    """nanosleep for ``seconds`` (nothing when <= 0); scratch[0:2] is the timespec.  0, or -EINTR
    (a signal: the caller decides whether to sleep again)."""
    if seconds <= 0.0:
        return 0
    sec = np.int64(seconds)
    scratch[0] = sec
    scratch[1] = np.int64((seconds - sec) * 1e9)
    if c_nanosleep(_ptr(scratch.ctypes.data), _ptr(0)) < 0:
        return -get_errno()
    return 0


def timestamps_on(sock) -> bool:
    """Ask the kernel to stamp every frame ``sock`` receives (SO_TIMESTAMPNS); False when it
    cannot (the cycle's end then drains before its SYNC)."""
    try:
        sock.setsockopt(SOL_SOCKET, SO_TIMESTAMPNS, 1)
        return sock.getsockopt(SOL_SOCKET, SO_TIMESTAMPNS) == 1
    except OSError:
        return False
