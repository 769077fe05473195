"""The `hil` commands: the top layer, one module per subcommand, each a thin layer over the library
(`hil`) and the components (`services`); `cli` parses the command line and runs one.

`launch` and `supervisor` are the launcher the commands share: the processes of a run and their
command lines, and how they are started, supervised and stopped.
"""
