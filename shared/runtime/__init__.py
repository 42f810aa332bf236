"""The runtime: the loop's stages (sensing, estimation, actuation), the supervisor, and the
model-in-the-loop runner that wires them on virtual time; the services wire the same stages on
the rig clock. Imports blocks, configuration and rig backends only."""
