"""free-compliance: compliance labels from bilateral teleoperation (core library)."""

__version__ = "0.1.0"
