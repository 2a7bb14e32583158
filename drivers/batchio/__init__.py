"""The batched, compiled raw path of the cyclic codec: one ``sendmmsg`` for a bus's RPDOs, one
``recvmmsg`` per read of its TPDOs, and numba kernels that pack and decode every frame.

:class:`BatchedLanes` serves the buses of a :class:`drivers.cyclic.CyclicCodec` that have a raw
socket (:class:`drivers.frameports.RawFramePort`: python-can's ``socketcan``, ``udp_can``).  Each
cycle operation is one compiled call for all those buses, and that call makes the system calls
itself (libc's ``send``, ``sendmmsg``, ``recvmmsg``, ``ppoll``, ``clock_gettime`` declared as
external symbols, so the compiled code is cacheable; errno from ``__errno_location``):

- :func:`sync_kernel`: clears ``fresh``, arms the per-bus pending/missing counters, ``send`` of
  the one preallocated SYNC frame per bus;
- :func:`commands_kernel`: force -> per mille (``force_n * permille_per_n``, NaN -> 0, clipped to
  0x6072, ``rint``, i16) and controlword + torque packed into the RPDO rows of one contiguous
  buffer (per bus a run of 16-byte ``can_frame`` or 72-byte ``canfd_frame`` rows), then one
  ``sendmmsg`` per bus (msg_name NULL: the udp_can socket is connected, a CAN_RAW socket bound);
- :func:`collect_kernel`: per bus, ``recvmmsg(MSG_DONTWAIT)`` of at most the number of TPDOs
  still due into a (K, 72) buffer, every frame decoded through a table ``can_id`` -> TPDO entry
  (the table is indexed only by a ``can_id`` without flags, so an extended, remote or error frame
  never matches), ``ppoll`` on the socket for the time left until every TPDO due on this SYNC is
  in or the deadline passes; then the feedback in SI units.  Frames that are not TPDOs (heartbeat,
  EMCY, SDO reply) are returned as row indices: Python hands them to ``on_frame`` and calls again;
- :func:`drain_kernel`: everything queued, TPDOs decoded as stale;
- :func:`end_cycle_kernel`: the cycle's end.  The receiving sockets have SO_TIMESTAMPNS on, so
  every frame carries the kernel's receive time (one ``struct timespec`` in each row's control
  buffer): per bus one ``sendmmsg`` of its RPDOs and then its SYNC, its SYNC time noted just
  before, and nothing drained; the next :func:`collect_kernel` decodes a TPDO received before its
  bus's SYNC time as stale, as the drain would have (same feedback and counters, the frames left
  for Python handed over bus by bus: tests/test_batchio.py).  One system call per bus instead of
  three (RPDOs, drain, SYNC), which is what a socket without timestamps still takes.

Every system call on a bus goes through :func:`sendmmsg_fd`, :func:`recvmmsg_fd` and
:func:`wait_readable`, which also take the end of an in-process memory bus (its ``fileno()`` a
handle above any descriptor, :mod:`drivers.memorybus`) and call its rings instead, with the same
arrays and answers; the libc declarations are :mod:`drivers.syscalls`'.

Reading at most ``max(pending, missing)`` frames per ``recvmmsg`` in :func:`collect_kernel` makes
the batched path consume exactly the frames the per-frame path would: a frame clears at most one
pending and one missing TPDO, so the per-frame loop reads at least that many more before it stops.

Everything is allocated once, in :class:`BatchedLanes`; :func:`warm_up` compiles (or loads from
numba's cache) each kernel for its one signature and runs it once, and is called when a
:class:`BatchedLanes` is built (so when the codec is), never in a cycle.

The buses a codec drives frame by frame (python-can ports) keep the same tables in a context of
their own (:class:`FrameLanes`): the port moves the frames and the same kernels decode, count, pack
and finish the feedback (:func:`frame_kernel`, :func:`arm_kernel`, :func:`pack_kernel`,
:func:`finish_kernel`), so that both paths share one implementation of each rule.

The package: :mod:`drivers.batchio.abi` (the C structs and the layout of the kernels' arrays),
:mod:`drivers.batchio.kernels` (the numba kernels), :mod:`drivers.batchio.entry` (their entry points on a context) and :mod:`drivers.batchio.lanes`
(:class:`BatchedLanes`, :class:`FrameLanes`, :func:`warm_up`); their public names are importable
from here.
"""

from drivers.batchio import abi, entry, kernels, lanes
from drivers.batchio.abi import *  # noqa: F403  (each module's __all__, re-exported)
from drivers.batchio.entry import *  # noqa: F403
from drivers.batchio.kernels import *  # noqa: F403
from drivers.batchio.lanes import *  # noqa: F403

__all__ = abi.__all__ + kernels.__all__ + entry.__all__ + lanes.__all__
