include: /work/main/config/sim.yaml
buses:
  channels:
    - {name: arrow0, interface: udp_can, channel: arrow0, bitrate: 1000000, fd: true, data_bitrate: 5000000, record: null}
drives:
  defaults:
    tpdos: [{number: 1, objects: [0x6041, 0x6064, 0x60FD]}]
