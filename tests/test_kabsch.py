import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from formctl.formations import FormationSet, template
from formctl.kabsch import formation_error, kabsch_align, kabsch_align_numpy, kabsch_project


def _set():
    return FormationSet.from_templates([template("triangle"), template("square"), template("x", 1.3)])


def _svd_kabsch(p, r):
    """Reference: SVD Kabsch with reflection correction (the textbook algorithm)."""
    c = p.mean(0)
    h = r.T @ (p - c)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, d]) @ u.T
    return r @ rot.T + c


seeds = st.integers(0, 2**32 - 1)


@given(seeds)
def test_matches_svd_reference(seed):
    rng = np.random.default_rng(seed)
    fs = _set()
    pos = rng.normal(scale=3.0, size=(4, fs.n_robots, 2))
    fit = kabsch_align(pos, fs)
    for b in range(4):
        for m in range(fs.n_formations):
            idx = fs.group == m
            ref = _svd_kabsch(pos[b, idx], fs.offsets[idx])
            np.testing.assert_allclose(fit.slots[b, idx], ref, atol=1e-9)


@given(seeds, st.floats(-np.pi, np.pi), st.floats(-20, 20), st.floats(-20, 20))
def test_rigid_motion_has_zero_error(seed, angle, tx, ty):
    fs = _set()
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    rng = np.random.default_rng(seed)
    shifts = rng.uniform(-5, 5, size=(fs.n_formations, 2))
    pos = (fs.offsets @ rot.T + np.array([tx, ty]) + shifts[fs.group])[None]
    err = formation_error(pos, fs)
    np.testing.assert_allclose(err, 0.0, atol=1e-9)
    fit = kabsch_align(pos, fs)
    np.testing.assert_allclose(np.cos(fit.angle - angle), 1.0, atol=1e-9)


@given(seeds, st.floats(0.0, 1.0))
def test_projection_contracts_error_by_one_minus_alpha(seed, alpha):
    rng = np.random.default_rng(seed)
    fs = _set()
    poses = np.concatenate([rng.normal(scale=2.0, size=(3, fs.n_robots, 2)), rng.uniform(-3, 3, (3, fs.n_robots, 1))], -1)
    before = formation_error(poses, fs)
    fit0 = kabsch_align(poses, fs)
    after_poses = kabsch_project(poses, fs, alpha)
    after = formation_error(after_poses, fs)
    np.testing.assert_allclose(after, (1 - alpha) * before, atol=1e-9)
    fit1 = kabsch_align(after_poses, fs)
    if alpha < 1.0:  # the optimal alignment does not move
        np.testing.assert_allclose(fit1.centroid, fit0.centroid, atol=1e-9)
        np.testing.assert_allclose(np.cos(fit1.angle - fit0.angle), 1.0, atol=1e-9)
    np.testing.assert_array_equal(after_poses[..., 2], poses[..., 2])


def test_error_is_rms_metres():
    fs = FormationSet.from_templates([template([[0, 0], [2, 0]])])
    # pull both robots 0.5 m outward along the axis: RMS = 0.5
    pos = np.array([[[-1.5, 0.0], [1.5, 0.0]]])
    np.testing.assert_allclose(formation_error(pos, fs), [[0.5]])


@given(seeds)
def test_compiled_and_numpy_paths_agree(seed):
    rng = np.random.default_rng(seed)
    fs = _set()
    pos = rng.normal(scale=4.0, size=(5, fs.n_robots, 3))
    a, b = kabsch_align(pos, fs), kabsch_align_numpy(pos, fs)
    np.testing.assert_allclose(a.slots, b.slots, atol=1e-12)
    np.testing.assert_allclose(a.centroid, b.centroid, atol=1e-12)
    np.testing.assert_allclose(np.cos(a.angle - b.angle), 1.0, atol=1e-12)
    # a non-contiguous formation set takes the numpy path and gives the same slots
    perm = rng.permutation(fs.n_robots)
    shuffled = FormationSet(offsets=fs.offsets[perm], group=fs.group[perm], names=fs.names)
    assert shuffled.starts is None
    np.testing.assert_allclose(kabsch_align(pos[:, perm], shuffled).slots, a.slots[:, perm], atol=1e-12)


def test_projection_refuses_alpha_outside_unit_interval():
    import pytest

    from formctl.errors import ConfigError
    from formctl.kabsch import KabschProjection

    with pytest.raises(ConfigError, match="alpha: must be in"):
        KabschProjection(1.2)
