"""Tools on top of the runners: identification, the rig check, the sweep, the replay, the
benchmarks and the delay proxy. Imports anything below the command line."""
