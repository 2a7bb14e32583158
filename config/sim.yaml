# The built-in soft plant: the reference robot of arrow.yaml, simulated in the cycle process and
# stepped in lockstep (one period per SYNC), on the in-process pair bus a `virtual` bus becomes
# (drivers.pairbus: SocketCAN frames on an AF_UNIX socket pair, the cycle's raw path).
include: arrow.yaml

loop:
  pacing: lockstep
  soft_plant: in_process
  priority: 0
  lock_memory: false

daemon:
  socket: /tmp/arrowd-sim.sock
  runs_dir: runs
