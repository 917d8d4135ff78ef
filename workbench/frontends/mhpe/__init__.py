"""The MHPE network front end: model.py (network, checkpoints), loss.py (winner-takes-all ADD),
data.py (training samples), frontend.py (inference in process). Training: workbench.train."""
