"""Transport: the message schema (``messages``), the Zenoh service base, groups and real-time
settings (``bus``), and the security of a deployment (``security``). Imports the runtime and
below."""
