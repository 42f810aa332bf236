"""The launcher: the deployment schema, the process supervisor, the orchestration of a run
across hosts and the collection of its log into a result. Imports results and below."""
