"""The software plant: a simulated ARROW (dynamics and unmodelled effects) and its CiA 402 drives.

It knows the robot's physics and the drive profile, never the controller.
"""
