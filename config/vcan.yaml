# The two-process soft-plant cell on SocketCAN: arrowd and arrow-sim in lockstep on vcan0 (one
# period of plant time per SYNC: the same run on any machine, however slow).  Both read this file:
#   arrow-sim --config config/vcan.yaml --lockstep
#   arrowd    --config config/vcan.yaml
# vcan0 must exist and be up (systemd/80-vcan0.netdev, or `ip link add dev vcan0 type vcan &&
# ip link set vcan0 up`; docs/install.md, "The two-process cell on vcan").
include: arrow.yaml

loop:
  pacing: lockstep              # every supervision timeout counts cycles of plant time
  soft_plant: none              # the plant is its own process (arrow-sim)
  priority: 0
  lock_memory: false

buses:
  channels:
    - {name: arrow0, interface: socketcan, channel: vcan0, bitrate: 1000000, fd: false, record: null}

daemon:
  socket: /tmp/arrowd-vcan.sock
  runs_dir: runs
