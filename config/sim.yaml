# The built-in soft plant: the reference robot of arrow.yaml, simulated in the cycle process and
# stepped in lockstep (one period per SYNC), on the in-process pair bus a `virtual` bus becomes
# (drivers.pairbus: SocketCAN frames copied in memory, through the cycle's raw path).
include: arrow.yaml

loop:
  pacing: lockstep
  soft_plant: in_process
  priority: 0
  lock_memory: false
  # a first start compiles the soft plant's kernels too (a minute and more on a small machine,
  # before the cycle process reports up); later starts load them from the kernel cache
  start_timeout_s: 300

daemon:
  socket: /tmp/arrowd-sim.sock
  runs_dir: runs
