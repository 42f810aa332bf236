"""rthm: force-based real-time hybrid model testing.

Layers, lowest first; a module imports only its own layer and those below it
(``tests/test_layers.py`` checks it, ``docs/architecture.md`` draws it):

1. ``rthm.blocks``: pure discrete-time algorithms, time always an argument;
2. ``rthm.config``, ``rthm.cases``: the configuration schema and the built-in cases;
3. ``rthm.rig``: rig backends (virtual rig, FAULHABER and sensor front-end drivers, emulators);
4. ``rthm.runtime``: the loop's stages, the supervisor, the model-in-the-loop runner, and the
   baseline and KPIs of any run;
5. ``rthm.transport``: messages, the Zenoh service base and groups, security;
6. ``rthm.logs``: the MCAP writer, recovery, the reader and the exports;
7. ``rthm.results``: analysis, report and the files a run writes;
8. ``rthm.launcher``: deployments, the process supervisor, orchestration, collection;
9. ``rthm.services``: one service per process (or several in a group);
10. ``rthm.tools``: identification, rig check, sweep, replay, benchmarks, delay proxy;
11. ``rthm.cli``: the ``rthm`` command.
"""

__version__ = "0.1.0"
