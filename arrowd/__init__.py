"""arrowd: real-time controller daemon for the ARROW parallel robot."""

__version__ = "0.1.0"
