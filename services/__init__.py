"""The components: one package per service (trajectory, controller, arm emulator, recorder, replay, relay,
clock, view), each handed an open Zenoh session by its container (`hil.container`).

A component imports the library (`hil`) and its own modules, never another component: what two of them
share is on the bus or in the library. `simulation` is not a component: it runs the controller's,
the emulator's and the trajectory's pure models together in one loop without the bus, for tests and
`hil experiment`'s compute figures.
"""
