"""The degradation benchmark's claim on a short sequence: with a poor front end, max-mixture with
the null hypothesis stays near odometry alone (benchmarks/degradation.py has the whole curve)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.degradation import PROFILES, ape, sim_config  # noqa: E402
from workbench.backend.maxmix import NullHypothesis  # noqa: E402


def test_null_hypothesis_bounds_max_mixture_by_odometry_under_a_harsh_front_end():
    # inclusion 0.1, every wrong hypothesis spurious and 2 diameters / 90 deg off; seed 6 is
    # neither a tuning seed (10, 11) nor a benchmark seed (0-2)
    assert PROFILES["harsh"]["spurious_fraction"] == 1.0
    sim = sim_config("harsh", 0.1, 6)
    plain = ape(6, 150, sim, ("max-mixture", "odometry"), None)
    null = ape(6, 150, sim, ("max-mixture",), NullHypothesis())
    assert null["max-mixture"] <= 1.2 * plain["odometry"], (null, plain)
    # and the null component is what holds it there: without it max-mixture bends further
    assert null["max-mixture"] < 0.8 * plain["max-mixture"], (null, plain)
