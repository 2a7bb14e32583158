# The real-time soft-plant cell: arrowd and arrow-sim as two processes on this 2-core machine, 5 kHz
# against the clock.  Both read this file:
#   arrow-sim --config config/sim-rt.yaml --realtime     (the plant: CPU 0, SCHED_FIFO 70)
#   arrowd    --config config/sim-rt.yaml                (the cycle process: CPU 1, SCHED_FIFO 80)
# The bus is udp_can: SocketCAN's own frames as UDP multicast on loopback, so the cycle's raw-socket
# path costs what it would on vcan.  Multicast must stay on this machine: run both inside one private
# network namespace (docs/performance.md, "The real-time soft-plant cell").
include: arrow.yaml

loop:
  rate_hz: 5000
  pacing: realtime
  soft_plant: none              # the plant is its own process (arrow-sim)
  cpus: [1]                     # the cycle alone on CPU 1; the supervisor and arrow-sim share CPU 0
  priority: 80                  # SCHED_FIFO, above the plant's
  lock_memory: true
  idle_latency_us: 0            # idle CPUs poll instead of halting the vCPU (a halted vCPU wakes slowly)
  spin_us: 60                   # sleep until 60 us before each deadline, then spin
  feedback_timeout_us: 20       # the TPDOs answer the SYNC sent a period ago; a later one is bridged
                                # by the velocity estimate (counted as missed), not waited for

safety:
  # on this VM the receiving side gets nothing for about 1 ms every 50 ms (docs/performance.md): five cycles
  # of bridged feedback are not yet a lost drive; ten are
  feedback_missing_cycles: 10

plant:
  realtime: {cpus: [0], priority: 70}   # arrow-sim --realtime: where and how it runs
  # idle_poll: true keeps CPU 0 from halting while the plant waits (a SCHED_IDLE spinner; docs/performance.md,
  # bench/results/2026-12-22-loop_timing.json: 2 of 4 60 s runs without a fault, 0 of 6 without it)

buses:
  channels:                     # one bus, no wire: FD framing so each drive's feedback is one frame
    - {name: arrow0, interface: udp_can, channel: arrow0, bitrate: 1000000, fd: true,
       data_bitrate: 5000000, record: null}

drives:
  defaults:
    # statusword + position + digital inputs (home switch) in one 12-byte FD frame per drive
    tpdos: [{number: 1, objects: [0x6041, 0x6064, 0x60FD]}]

daemon:
  socket: /tmp/arrowd-rt.sock
  runs_dir: runs
