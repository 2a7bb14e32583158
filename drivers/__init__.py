"""CANopen (CiA 301 + CiA 402) master for linear-motor drives. Knows CAN, not the robot."""
