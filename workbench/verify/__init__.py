"""Verification: each hypothesis checked against the frame it came from (its depth and its print),
between the front end that proposes and the back ends that trust the weight it gives."""
