"""Results of a run, whatever produced it: the analysis (PSD, cross-correlation, damping), the
report, and the files a run writes (``output``). Imports logs and below."""
