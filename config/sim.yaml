# The built-in soft plant: the reference robot of arrow.yaml, simulated in the cycle process and
# stepped in lockstep (one period per SYNC), on a python-can virtual bus.
include: arrow.yaml

loop:
  pacing: lockstep
  soft_plant: in_process
  priority: 0
  lock_memory: false

daemon:
  socket: /tmp/arrowd-sim.sock
  runs_dir: runs
