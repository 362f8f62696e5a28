"""Back-dating a seal stop (`drivers.ur.backdate`) on the samples a host buffered during the descent: the seal is
dated from when the arm stopped, not from the host's last sample, which a loaded host reads late (ur_rtde keeps only
the newest package, so the packages of a late host's missed cycles are gone). CI's full suite saw a host 30 ms late
label a seal 1.5 mm too deep."""

import numpy as np
import pytest

from drivers.ur import backdate

SPEED, Z0, CYCLE = 0.05, 0.20, 0.002


def descent(t_stop: float, late: float, gap: float = 0.0):
    """Samples (stamp, q, pose) of a descent at SPEED that the controller stops at `t_stop` (it rests there), read
    every cycle up to `gap` s before the stop, and last `late` s after it."""
    def pose(t):
        return [0.4, 0.0, Z0 - SPEED * min(t, t_stop), np.pi, 0.0, 0.0]
    stamps = list(np.arange(0.0, t_stop - gap + 1e-9, CYCLE)) + [t_stop + late]
    return [(float(t), [float(t)] * 6, pose(t)) for t in stamps]


@pytest.mark.parametrize("late,gap", [(0.0, 0.0), (0.002, 0.0), (0.03, 0.0), (0.05, 0.0), (0.03, 0.01)])
def test_the_seal_is_dated_from_the_stop_not_from_a_late_last_sample(late, gap):
    t_stop, latency = 0.3, 0.06
    q, pose, back = backdate(descent(t_stop, late, gap), latency)
    assert q[0] == pytest.approx(t_stop - latency, abs=CYCLE + 1e-9)  # the sample taken when the cup sealed
    assert Z0 - pose[2] == pytest.approx(SPEED * (t_stop - latency), abs=SPEED * CYCLE + 1e-6)
    assert back == pytest.approx(latency, abs=CYCLE + 1e-9)


def test_a_buffer_shorter_than_the_latency_gives_its_oldest_sample_and_says_how_far_back():
    seen = descent(0.3, 0.03)[-10:]  # 9 moving samples, 18 ms, then the late one
    q, pose, back = backdate(seen, 0.06)
    assert q[0] == pytest.approx(seen[0][0]) and back == pytest.approx(0.3 - seen[0][0], abs=1e-6)


def test_samples_that_never_move_are_dated_from_the_last():
    seen = [(0.1 * i, [0.1 * i] * 6, [0.4, 0.0, Z0, np.pi, 0.0, 0.0]) for i in range(5)]
    q, _, back = backdate(seen, 0.2)
    assert q[0] == pytest.approx(0.2) and back == pytest.approx(0.2)
