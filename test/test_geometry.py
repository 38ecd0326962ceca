"""Rotation conventions of flapping_flight.geometry against independent constructions.

scipy's Rotation is the reference: it stores quaternions x-y-z-w (scalar last), and
``from_euler('ZYX', [yaw, pitch, roll])`` (upper case: intrinsic axes) is
R = Rz(yaw) Ry(pitch) Rx(roll).
"""

import math

from flapping_flight import geometry as geo
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

N = 200
ATOL = 1e-12


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


def _random_quats(rng: np.random.Generator, n: int = N) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _scipy(q_wxyz: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.roll(q_wxyz, -1))


def _axis_rot(axis: int, angle: float) -> np.ndarray:
    # Elementary active rotation built by hand, independent of both libraries.
    c, s = math.cos(angle), math.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    m = np.eye(3)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    if axis == 1:  # about y the cyclic order is z, x
        m[i, j], m[j, i] = s, -s
    return m


def test_quat_to_rot_matches_scipy_and_is_a_rotation(rng: np.random.Generator) -> None:
    for q in _random_quats(rng):
        rot = geo.quat_to_rot(q)
        np.testing.assert_allclose(rot, _scipy(q).as_matrix(), atol=ATOL)
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=ATOL)
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=ATOL)
    # Not normalised on input: the same rotation.
    np.testing.assert_allclose(geo.quat_to_rot(3.0 * q), geo.quat_to_rot(q), atol=ATOL)


def test_quaternion_rotates_body_into_world() -> None:
    # 90 deg about world z: the body x axis points along world y.
    q = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(geo.quat_to_rot(q) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0],
                               atol=ATOL)


def test_rot_to_quat_round_trip_with_positive_w(rng: np.random.Generator) -> None:
    for q in _random_quats(rng):
        back = geo.rot_to_quat(geo.quat_to_rot(q))
        assert back[0] >= 0.0
        assert np.linalg.norm(back) == pytest.approx(1.0, abs=ATOL)
        np.testing.assert_allclose(back, q if q[0] >= 0 else -q, atol=1e-10)


@pytest.mark.parametrize('axis', [0, 1, 2])
@pytest.mark.parametrize('angle', [math.pi, math.pi - 1e-6, 0.75 * math.pi, 1e-9, 0.0])
def test_rot_to_quat_every_shepperd_branch(axis: int, angle: float) -> None:
    # Rotations near pi about each axis make the trace negative and exercise every branch.
    rot = _axis_rot(axis, angle)
    q = geo.rot_to_quat(rot)
    np.testing.assert_allclose(geo.quat_to_rot(q), rot, atol=ATOL)
    expected = np.zeros(4)
    expected[0], expected[1 + axis] = math.cos(angle / 2), math.sin(angle / 2)
    np.testing.assert_allclose(q, expected, atol=1e-9)


def test_elementary_rotations_match_euler_construction() -> None:
    # Independent check of the hand-built helper, then of the Z-Y-X composition order.
    a = 0.3
    np.testing.assert_allclose(_axis_rot(0, a), geo.euler_to_rot(a, 0.0, 0.0), atol=ATOL)
    np.testing.assert_allclose(_axis_rot(1, a), geo.euler_to_rot(0.0, a, 0.0), atol=ATOL)
    np.testing.assert_allclose(_axis_rot(2, a), geo.euler_to_rot(0.0, 0.0, a), atol=ATOL)
    roll, pitch, yaw = 0.2, -0.4, 2.5
    np.testing.assert_allclose(
        geo.euler_to_rot(roll, pitch, yaw),
        _axis_rot(2, yaw) @ _axis_rot(1, pitch) @ _axis_rot(0, roll), atol=ATOL)


def test_euler_zyx_matches_scipy(rng: np.random.Generator) -> None:
    for _ in range(N):
        roll, yaw = rng.uniform(-math.pi, math.pi, size=2)
        pitch = rng.uniform(-0.5 * math.pi, 0.5 * math.pi)
        ref = Rotation.from_euler('ZYX', [yaw, pitch, roll])
        np.testing.assert_allclose(geo.euler_to_rot(roll, pitch, yaw), ref.as_matrix(),
                                   atol=ATOL)
        q = geo.euler_to_quat(roll, pitch, yaw)
        assert geo.quat_angle(q, np.roll(ref.as_quat(), 1)) < 1e-7
        np.testing.assert_allclose(geo.rot_to_euler(ref.as_matrix()), [roll, pitch, yaw],
                                   atol=1e-9)


def test_euler_round_trip_from_random_rotations(rng: np.random.Generator) -> None:
    for q in _random_quats(rng):
        roll, pitch, yaw = geo.quat_to_euler(q)
        assert -math.pi <= roll <= math.pi and -math.pi / 2 <= pitch <= math.pi / 2
        assert -math.pi < yaw <= math.pi
        ref_yaw, ref_pitch, ref_roll = _scipy(q).as_euler('ZYX')
        np.testing.assert_allclose([roll, pitch, yaw], [ref_roll, ref_pitch, ref_yaw],
                                   atol=1e-9)
        assert geo.quat_angle(geo.euler_to_quat(roll, pitch, yaw), q) < 1e-7
        assert geo.heading(geo.quat_to_rot(q)) == pytest.approx(yaw, abs=1e-12)


@pytest.mark.parametrize('yaw', [math.pi, -math.pi])
def test_yaw_at_the_cut_is_plus_pi(yaw: float) -> None:
    rot = geo.euler_to_rot(0.0, 0.0, yaw)
    assert geo.rot_to_euler(rot)[2] == math.pi
    assert geo.heading(rot) == math.pi
    # Exactly antiparallel body x, with the signed zero that makes atan2 return -pi.
    rot = np.array([[-1.0, 0.0, 0.0], [-0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
    assert geo.heading(rot) == math.pi and geo.rot_to_euler(rot)[2] == math.pi


def test_gimbal_lock_keeps_the_rotation() -> None:
    for pitch in (0.5 * math.pi, -0.5 * math.pi):
        rot = geo.euler_to_rot(0.3, pitch, -1.1)
        roll_b, pitch_b, yaw_b = geo.rot_to_euler(rot)
        assert pitch_b == pytest.approx(pitch, abs=1e-7)
        np.testing.assert_allclose(geo.euler_to_rot(roll_b, pitch_b, yaw_b), rot, atol=1e-7)


def test_quat_multiply_is_matrix_product(rng: np.random.Generator) -> None:
    qs = _random_quats(rng, 2 * N)
    for a, b in zip(qs[:N], qs[N:]):
        ab = geo.quat_multiply(a, b)
        np.testing.assert_allclose(geo.quat_to_rot(ab),
                                   geo.quat_to_rot(a) @ geo.quat_to_rot(b), atol=ATOL)
        ref = np.roll((_scipy(a) * _scipy(b)).as_quat(), 1)
        assert min(np.abs(ab - ref).max(), np.abs(ab + ref).max()) < ATOL  # q and -q agree
        np.testing.assert_allclose(geo.quat_multiply(a, geo.quat_conjugate(a)),
                                   [1.0, 0.0, 0.0, 0.0], atol=ATOL)


def test_quat_multiply_hamilton_units() -> None:
    one, i, j, k = np.eye(4)
    np.testing.assert_array_equal(geo.quat_multiply(i, j), k)
    np.testing.assert_array_equal(geo.quat_multiply(j, i), -k)
    np.testing.assert_array_equal(geo.quat_multiply(i, i), -one)


def test_quat_from_rotvec_matches_scipy(rng: np.random.Generator) -> None:
    for rv in rng.normal(scale=1.5, size=(N, 3)):
        q = geo.quat_from_rotvec(rv)
        ref = np.roll(Rotation.from_rotvec(rv).as_quat(), 1)
        assert geo.quat_angle(q, ref) < 1e-7
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=ATOL)
    for rv in ([0.0, 0.0, 0.0], [1e-14, -2e-14, 3e-15]):
        np.testing.assert_allclose(geo.quat_from_rotvec(rv), [1.0, *(0.5 * np.array(rv))],
                                   atol=1e-20)


def test_quat_angle_matches_scipy(rng: np.random.Generator) -> None:
    qs = _random_quats(rng, 2 * N)
    for a, b in zip(qs[:N], qs[N:]):
        ref = (_scipy(a).inv() * _scipy(b)).magnitude()
        assert geo.quat_angle(a, b) == pytest.approx(ref, abs=1e-7)
        assert geo.quat_angle(a, -b) == pytest.approx(ref, abs=1e-7)  # q and -q agree
    assert geo.quat_angle([1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]) == pytest.approx(math.pi)


@pytest.mark.parametrize('angle, expected', [
    (0.0, 0.0), (0.1, 0.1), (math.pi, math.pi), (-math.pi, math.pi), (3 * math.pi, math.pi),
    (-3 * math.pi, math.pi), (1.5 * math.pi, -0.5 * math.pi), (-1.5 * math.pi, 0.5 * math.pi),
    (2 * math.pi, 0.0), (-2 * math.pi + 1e-3, 1e-3), (101 * math.pi + 0.25, -math.pi + 0.25),
])
def test_wrap_angle_known_values(angle: float, expected: float) -> None:
    assert geo.wrap_angle(angle) == pytest.approx(expected, abs=1e-12)


def test_wrap_angle_range_and_equivalence(rng: np.random.Generator) -> None:
    for angle in rng.uniform(-50.0, 50.0, size=N):
        wrapped = geo.wrap_angle(angle)
        assert -math.pi < wrapped <= math.pi
        turns = (angle - wrapped) / (2 * math.pi)
        assert turns == pytest.approx(round(turns), abs=1e-9)
        assert geo.wrap_angle(wrapped) == wrapped  # exact on its own range
