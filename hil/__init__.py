"""BAORNN hardware-in-the-loop emulator: the library every component and command stands on (the bus,
keys, codecs, clocks, the robot and its kinematics, recordings, the component container).

The layers, each importing only those before it: `schemas` (the messages) -> `hil` (this library) ->
`services` (the components) -> `hil.commands` (the `hil` command line). `tests/test_layers.py` keeps
them so.
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
