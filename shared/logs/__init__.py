"""Logs: the MCAP writer the logger service runs (``writer``); recovery, the one reader and the
exports (``tools``). Imports transport and below."""
