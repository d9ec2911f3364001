"""The slot-tracking design: casadi linearisation vs finite differences, LQR stability."""

import casadi as ca
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from formctl.dynamics import unicycle_step
from formctl.guidance.design import design_tracking_gains, error_step, linearize_tracking
from formctl.guidance.virtual_structure import track_slots

angles = st.floats(-np.pi, np.pi)
speeds = st.floats(0.0, 1.2)
LOOK = 0.2


def fd_jacobians(x, w, r, dt, look, h=1e-6):
    f = lambda x_, w_: error_step(x_, w_, r, dt, look)  # noqa: E731
    a = np.column_stack([(f(x + h * e, w) - f(x - h * e, w)) / (2 * h) for e in np.eye(3)])
    b = np.column_stack([(f(x, w + h * e) - f(x, w - h * e)) / (2 * h) for e in np.eye(2)])
    return a, b


@given(angles, speeds, st.floats(0.05, 0.5), st.floats(0.05, 0.3))
def test_linearisation_matches_finite_differences(theta0, speed, lookahead, dt):
    a, b = linearize_tracking(dt, lookahead, theta0, speed)
    r = speed * np.array([np.cos(theta0), np.sin(theta0)])
    a_fd, b_fd = fd_jacobians(np.array([0.0, 0.0, theta0]), np.zeros(2), r, dt, lookahead)
    np.testing.assert_allclose(a, a_fd, atol=1e-7)
    np.testing.assert_allclose(b, b_fd, atol=1e-7)
    # Look-ahead point decoupled from the heading; heading zero dynamics 1 - dt v / l.
    np.testing.assert_allclose(a[:2, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(a[2, 2], 1.0 - dt * speed / lookahead, atol=1e-12)


@given(st.lists(st.floats(-2, 2), min_size=3, max_size=3), st.lists(st.floats(-1, 1), min_size=4, max_size=4))
def test_numpy_and_casadi_maps_agree_off_equilibrium(x, wr):
    x, w, r = np.array(x), np.array(wr[:2]), np.array(wr[2:])
    sym = np.array(error_step(ca.DM(x), ca.DM(w), ca.DM(r), 0.2, 0.2, lib=ca)).ravel()
    np.testing.assert_allclose(error_step(x, w, r, 0.2, 0.2), sym, atol=1e-12)


def test_error_map_is_the_unicycle_step():
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = rng.uniform(-1, 1, 3)
        w, r, dt = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2), 0.2
        c, s = np.cos(pose[2]), np.sin(pose[2])
        u = np.array([c * (r + w)[0] + s * (r + w)[1], (-s * (r + w)[0] + c * (r + w)[1]) / LOOK])
        nxt = unicycle_step(pose[None], u[None], dt)[0]
        p_ref = np.array([0.3, -0.2])
        look = lambda q: q[:2] + LOOK * np.array([np.cos(q[2]), np.sin(q[2])])  # noqa: E731
        e0 = look(pose) - p_ref
        e1 = error_step(np.array([*e0, pose[2]]), w, r, dt, LOOK)
        np.testing.assert_allclose(e1[:2], look(nxt) - (p_ref + dt * r), atol=1e-12)


@given(st.floats(0.05, 0.5), st.floats(0.02, 0.5), st.floats(0.05, 2.0), st.floats(0.0, 1.2))
def test_lqr_closed_loop_is_stable_and_matches_riccati(dt, e_max, w_max, speed):
    d = design_tracking_gains(dt=dt, lookahead=0.2, e_max=e_max, w_max=w_max, speed=speed)
    assert d.stable
    np.testing.assert_allclose(np.sort(np.abs(d.eigenvalues)), np.sort(np.abs(np.linalg.eigvals(d.A - d.B @ d.K))))
    # Scalar discrete Riccati in closed form (A = I, B = dt I for this plant).
    q, r = 1 / e_max**2, 1 / w_max**2
    p = (q * dt**2 + np.sqrt(q**2 * dt**4 + 4 * dt**2 * q * r)) / (2 * dt**2)
    np.testing.assert_allclose(d.K, np.eye(2) * dt * p / (r + dt**2 * p), rtol=1e-6)
    assert np.all(np.abs(d.eigenvalues) < 1)


def test_default_gain_value():
    d = design_tracking_gains()
    assert abs(d.gain - 2.2321) < 1e-3 and abs(abs(d.eigenvalues[0]) - 0.5536) < 1e-3


def test_tracking_law_feedforward_is_exact_and_errors_decay():
    # On its slot, aligned with the slot velocity: exactly the feed-forward.
    poses = np.array([[[1.0, 2.0, 0.3]]])
    vel = 0.7 * np.array([[[np.cos(0.3), np.sin(0.3)]]])
    u = track_slots(poses, poses[..., :2], vel, 2.0, 0.2, 1.4, 2.2)
    np.testing.assert_allclose(u, [[[0.7, 0.0]]], atol=1e-12)
    # Off the slot: the closed loop converges to a slot moving at 0.6 m/s.
    p = np.array([[[0.0, 0.5, 1.0]]])
    slot = np.array([[[0.0, 0.0]]])
    v = np.array([[[0.6, 0.0]]])
    for _ in range(100):
        u = track_slots(p, slot, v, design_tracking_gains().gain, 0.2, 1.4, 2.2)
        p = unicycle_step(p, u, 0.2)
        slot = slot + 0.2 * v
    assert np.linalg.norm(p[0, 0, :2] - slot[0, 0]) < 1e-3
    assert abs(p[0, 0, 2]) < 1e-2


@given(st.floats(0.05, 0.5), st.floats(0.02, 0.5), st.floats(0.05, 2.0), st.floats(0.0, 1.2))
def test_lqr_gain_equals_python_control_dlqr(dt, e_max, w_max, speed):
    control = pytest.importorskip("control")
    d = design_tracking_gains(dt=dt, lookahead=0.2, e_max=e_max, w_max=w_max, speed=speed)
    k, _, eig = control.dlqr(d.A, d.B, np.eye(2) / e_max**2, np.eye(2) / w_max**2)
    np.testing.assert_allclose(d.K, k, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.sort_complex(d.eigenvalues), np.sort_complex(eig), rtol=1e-9, atol=1e-12)


def test_building_a_virtual_structure_does_not_import_python_control():
    import subprocess
    import sys

    code = ("import sys; from formctl.guidance.virtual_structure import default_track_gain; default_track_gain(); "
            "print('control' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
