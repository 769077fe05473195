"""BAORNN hardware-in-the-loop emulator: the code every service shares (bus, keys, codec, clock, robot)."""

__all__ = ["__version__"]

__version__ = "0.1.0"
