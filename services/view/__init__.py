"""The live view process: the bus in Foxglove while a run goes on."""
