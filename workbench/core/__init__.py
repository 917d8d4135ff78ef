"""The bottom layer: plain records, geometry conventions, the names of a run folder's files and a
recording's entities, the plug-in machinery (options, registries), object models, the typed summary
and the pure metrics. Numpy, scipy, polars and trimesh only: no gtsam, torch, rerun or open3d; imports
nothing above it."""
