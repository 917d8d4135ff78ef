"""The run core: the spec and its command line, the pipeline (dataset -> front end -> back ends ->
recording, tables, summary) and its stages (screening, ICP refinement, output checks)."""
