# tests/vcan/cell.yaml on vcan1 (a link the tests set down)
include: cell.yaml
buses:
  channels:
    - {name: arrow0, interface: socketcan, channel: vcan1, bitrate: 1000000, fd: false, record: null}
