"""The flight-stack node shells' logic without DDS: tick assembly, residual choice, conversions.

`TickAssembler` must hand the MARG filter exactly the samples the plant produced in each tick,
whatever order the executor serves the two topics in (cross-topic order is not guaranteed), and
must keep going when one stream dies. `ResidualInbox` must pick the residual the ROS-free loop
would use. The imu/data and odom conversions must carry the stack's numbers bit for bit, so the
controller reads back exactly `flapping_flight.stack.estimate_from`.
"""

import itertools
import math
import random

from flapping_flight.control import Residual
from flapping_flight.nodes.stack_nodes import (ns_seconds, ResidualInbox, seconds_ns,
                                               stack_period, TickAssembler)
from flapping_flight.stack import estimate_from, FlightStack, load_stack_config, stamp_seconds
import numpy as np
import pytest
from sim_node.lockstep import quantize_batch
from sim_node.plant import load_plant_config, Plant

PERIOD = stack_period()
P_NS = seconds_ns(PERIOD)
MS = 1_000_000


def _stream(ticks: int, per_tick: int, name: str) -> list[tuple[str, int]]:
    """Return samples at k * P + i * P / per_tick: the plant's [t_k, t_(k+1)) schedule."""
    return [(name, k * P_NS + i * P_NS // per_tick) for k in range(ticks)
            for i in range(per_tick)]


def _feed(asm: TickAssembler, events) -> list[tuple[int, dict]]:
    closed = []
    for name, t in events:
        closed += asm.add(name, t, (name, t))
    return closed


def test_ns_grid_matches_the_stack_stamp_rounding():
    assert PERIOD == load_stack_config().controller.supervisor.nominal_dt
    assert PERIOD == load_plant_config().sim.control_period
    for k in (0, 1, 7, 499, 123_457, 10_000_000):
        assert ns_seconds((k + 1) * P_NS) == stamp_seconds((k + 1) * PERIOD)


def test_ticks_close_on_their_last_sample_in_any_interleaving():
    imu, mag = _stream(6, 2, 'imu'), _stream(6, 2, 'mag')
    orders = {
        'imu first per tick': [s for k in range(6)
                               for s in imu[2 * k:2 * k + 2] + mag[2 * k:2 * k + 2]],
        # the executor hands over the next tick's IMU before this tick's magnetometer
        'imu one tick ahead': imu[:2] + [s for k in range(5) for s in
                                         imu[2 * k + 2:2 * k + 4] + mag[2 * k:2 * k + 2]]
        + mag[10:],
        'alternating': [s for pair in zip(imu, mag) for s in pair],
    }
    for label, events in orders.items():
        asm = TickAssembler(PERIOD, ('imu', 'mag'))
        closed = _feed(asm, events)
        assert [k for k, _ in closed] == list(range(6)), label
        for k, samples in closed:
            assert [t for _, t in samples['imu']] == [k * P_NS, k * P_NS + MS], label
            assert [t for _, t in samples['mag']] == [k * P_NS, k * P_NS + MS], label
        assert asm.counters == {'late': 0, 'out_of_order': 0, 'stalls': 0, 'skipped': 0}
        # Two 1 kHz samples of each stream in a 2 ms tick (marg_fusion_node takes them in one
        # wake-up of its executor).
        assert asm.samples_per_tick('imu') == asm.samples_per_tick('mag') == 2
        assert asm.tick_end(3) == stamp_seconds(4 * PERIOD)
    assert TickAssembler(PERIOD, ('imu',)).samples_per_tick('imu') is None


def test_random_interleavings_give_every_tick_exactly_its_samples():
    rng = random.Random(3)
    streams = {'imu': _stream(40, 2, 'imu'), 'mag': _stream(40, 1, 'mag')}
    for _ in range(20):
        # A random merge, each stream in its own order, under the lockstep guarantee: the
        # samples of tick k + 2 exist only once the stack has closed tick k (the pipelined
        # plant runs one tick ahead at most).
        pos = dict.fromkeys(streams, 0)
        asm = TickAssembler(PERIOD, ('imu', 'mag'))
        closed = []
        while any(pos[n] < len(streams[n]) for n in streams):
            limit = (-1 if asm.last_closed is None else asm.last_closed) + 2
            name = rng.choice([n for n in streams if pos[n] < len(streams[n])
                               and streams[n][pos[n]][1] // P_NS <= limit])
            closed += _feed(asm, [streams[name][pos[name]]])
            pos[name] += 1
        assert [k for k, _ in closed] == list(range(40))
        for k, samples in closed:
            for name, stream in streams.items():
                assert [t for _, t in samples[name]] == [
                    t for _, t in stream if t // P_NS == k], (k, name)
        assert asm.counters == {'late': 0, 'out_of_order': 0, 'stalls': 0, 'skipped': 0}


def test_a_dead_stream_delays_ticks_by_two_periods_and_late_samples_are_dropped():
    asm = TickAssembler(PERIOD, ('imu', 'mag'))
    closed = _feed(asm, _stream(2, 2, 'imu') + _stream(2, 2, 'mag'))
    assert [k for k, _ in closed] == [0, 1]
    # The magnetometer dies: tick 2 waits until the IMU is two ticks further.
    imu = _stream(8, 2, 'imu')[4:]
    assert _feed(asm, imu[:4]) == []
    out = _feed(asm, imu[4:5])                   # first sample of tick 4 closes tick 2
    assert [k for k, _ in out] == [2] and out[0][1]['mag'] == []
    assert asm.counters['stalls'] == 1
    # A sample of a closed tick is late; an out-of-order one is dropped.
    assert _feed(asm, [('mag', 2 * P_NS + MS)]) == [] and asm.counters['late'] == 1
    assert _feed(asm, [('imu', 3 * P_NS)]) == [] and asm.counters['out_of_order'] == 1
    # A gap of both streams: the empty ticks are skipped, not emitted.
    asm2 = TickAssembler(PERIOD, ('imu',))
    _feed(asm2, _stream(2, 2, 'imu'))
    out = _feed(asm2, [('imu', 9 * P_NS), ('imu', 9 * P_NS + MS)])
    assert [k for k, _ in out] == [9] and asm2.counters['skipped'] == 7


@pytest.mark.parametrize('epoch', [0.0, 1798155816.0])
def test_residual_inbox_follows_the_arming_window_and_the_staleness_limit(epoch):
    # epoch: sim time from 0, and the hardware graph's wall clock, where a float stamp is good
    # to 238 ns only (ticks 2 ms apart come 2,000,128 ns apart): matched by tick either way.
    max_age = load_stack_config().controller.arc.residual.max_age
    inbox = ResidualInbox(PERIOD, max_age)

    def t(k):
        return stamp_seconds(epoch + k * PERIOD)

    assert inbox.pick(t(5)) is None and not inbox.waiting(t(5))
    assert not inbox.add(Residual(t(5), (1.0, 0.0, 0.0, 0.0)))      # disarmed: ignored
    inbox.arm(t(10))
    assert not inbox.add(Residual(t(9), (1.0, 0.0, 0.0, 0.0)))      # before the arming
    assert inbox.waiting(t(11)) and inbox.pick(t(11)) is None       # wants t(10)
    assert inbox.add(Residual(t(10), (1.5, 0.0, 0.0, 0.0)))
    assert not inbox.waiting(t(11)) and inbox.pick(t(11)).values[0] == 1.5
    assert inbox.waiting(t(12))                                     # wants t(11)
    inbox.add(Residual(t(11), (2.0, 0.0, 0.0, 0.0)))
    inbox.add(Residual(t(12), (3.0, 0.0, 0.0, 0.0)))                # the policy ran ahead
    assert not inbox.waiting(t(12)) and inbox.pick(t(12)).values[0] == 2.0
    assert inbox.pick(t(13)).values[0] == 3.0
    # The stream stops: the newest residual keeps being offered until it is too old.
    ages = itertools.count(14)
    while not inbox.lost(t(k := next(ages))):
        assert inbox.waiting(t(k)) and inbox.pick(t(k)).values[0] == 3.0
    assert (k - 1 - 12) * PERIOD > max_age - 1e-12 and not inbox.waiting(t(k))
    assert inbox.counters['ignored'] == 2 and inbox.counters['missing'] >= 1
    inbox.disarm()
    assert inbox.pick(t(20)) is None and not inbox.waiting(t(20))


@pytest.mark.ros
def test_fused_topics_carry_the_stack_values_exactly():
    from flapping_flight.nodes import convert
    from rclpy.serialization import deserialize_message, serialize_message
    cfg = load_stack_config()
    plant = Plant(load_plant_config(), seed=4)
    plant.reset()
    stack = FlightStack(cfg)
    for _ in range(300):
        r = plant.step(np.zeros(4))
        t = stamp_seconds(round(plant.t / PERIOD) * PERIOD)
        batch = quantize_batch(r.sensors)
        att, tick_imu = stack.attitude_step(t, batch.imu, batch.mag)
        pos = stack.position_step(t, tick_imu, att.quat, batch.mocap)
    est = estimate_from(pos, att)
    assert att.healthy and pos.healthy
    for healthy in itertools.product((True, False), repeat=2):
        e = type(est)(est.t, est.position, est.velocity, est.quat, est.omega, *healthy)
        msg = convert.estimate_msg(e, pos.covariance)
        msg = deserialize_message(serialize_message(msg), type(msg))
        back = convert.estimate_fields(msg)
        for name in ('t', 'position', 'velocity', 'quat', 'omega'):
            assert np.array_equal(getattr(back, name), getattr(e, name)), name
        assert (back.position_healthy, back.attitude_healthy) == healthy
        cov = np.array(msg.pose.covariance).reshape(6, 6)
        assert np.array_equal(cov[1:3, :3], pos.covariance[1:3, :3])
        assert np.array_equal(np.array(msg.twist.covariance).reshape(6, 6)[:3, :3],
                              pos.covariance[3:, 3:])
    imu_nan = np.array([math.nan, 0.0, 9.8])
    for accel, healthy in ((tick_imu.accel, True), (imu_nan, False)):
        msg = convert.fused_imu_msg(t, att.quat, att.omega, accel, healthy)
        msg = deserialize_message(serialize_message(msg), type(msg))
        t2, quat, sample, ok = convert.fused_imu_fields(msg)
        assert t2 == t and np.array_equal(quat, att.quat) and ok is healthy
        assert np.array_equal(sample.gyro, att.omega)
        assert np.array_equal(sample.accel, accel, equal_nan=True)
    frame, p, yaw = convert.setpoint_fields(convert.setpoint_msg(t, (0.1, -0.2, 0.4), 0.7))
    assert frame == 'world' and p == (0.1, -0.2, 0.4) and yaw == pytest.approx(0.7, abs=1e-15)
