"""The committed sample (bags/sample) is under 5 MB and analyses to what its README says."""

import json
from pathlib import Path

from flapping_flight.bag.analysis import analyze_bag
import pytest

SAMPLE = Path(__file__).resolve().parent.parent / 'bags' / 'sample'


def test_sample_bag_is_small_complete_and_shows_a_successful_escape():
    bag = SAMPLE / 'demo_escape.mcap'
    assert bag.stat().st_size < 5_000_000
    analysis = analyze_bag(bag)
    assert analysis.missing == {}
    (maneuver,) = analysis.maneuvers
    assert maneuver.result.success
    # The committed report was made from this bag by this analysis.
    committed = json.loads((SAMPLE / 'analysis' / 'analysis.json').read_text())['maneuvers'][0]
    assert maneuver.result.completion_wingbeats == pytest.approx(
        committed['completion_wingbeats'], abs=1e-9)
    assert maneuver.result.settle_wingbeats == pytest.approx(committed['settle_wingbeats'],
                                                             abs=1e-9)
    assert {r.topic for r in analysis.topics if r.count} >= {
        '/imu/data_raw', '/imu/mag', '/mocap/pose', '/odom', '/imu/data', '/wingbeat_cmd',
        '/policy/residual', '/controller/state', '/sim/ground_truth', '/sim/wing_state'}
