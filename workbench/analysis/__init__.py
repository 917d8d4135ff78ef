"""What notebooks and the analysis commands read from finished run folders: the per-hypothesis
tables, the failure lists, the ambiguity report, run comparison, ADD / ADD-S evaluation and the
figures."""
