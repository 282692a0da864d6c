"""a2si_core.pose_filter: the SE(3) alpha-beta filter that smooths map-mode poses."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from a2si_core.geometry import invert_transform, make_transform
from a2si_core.pose_filter import PoseFilter, PoseFilterConfig, steady_state_gains
from a2si_core.motion_model import se3_exp

TWIST = np.array([0.2, -0.5, 0.1, 0.4, 0.05, 0.3])       # rad/s and m/s in the camera's axes
P_START = make_transform(Rotation.from_euler("xyz", [0.1, -0.7, 0.3]).as_matrix(),
                         np.array([1.0, 0.5, 1.2]))


def pose_at(t):
    """T_cam_from_map of a constant-twist trajectory."""
    return invert_transform(P_START @ se3_exp(TWIST * t))


def test_gains_are_the_converged_kalman_filters():
    dt, sm, sa = 0.1, 0.05, 2.0
    A = np.array([[1.0, dt], [0.0, 1.0]])
    G = np.array([[dt * dt / 2], [dt]])
    Q, R, H = G @ G.T * sa ** 2, sm ** 2, np.array([[1.0, 0.0]])
    P = np.eye(2)
    for _ in range(2000):                                   # the filter run until it settles
        K = P @ H.T / (H @ P @ H.T + R)
        P = A @ ((np.eye(2) - K @ H) @ P) @ A.T + Q
    K = P @ H.T / (H @ P @ H.T + R)
    alpha, beta = steady_state_gains(dt, sm, sa)
    assert alpha == pytest.approx(K[0, 0], rel=1e-9) and beta == pytest.approx(K[1, 0] * dt, rel=1e-9)
    # a lower frame rate trusts the measurement more
    assert steady_state_gains(0.5, sm, sa)[0] > alpha > steady_state_gains(0.033, sm, sa)[0]
    with pytest.raises(ValueError):
        steady_state_gains(0.0, sm, sa)


def test_off_publishes_the_registered_pose_and_bad_settings_are_refused():
    f = PoseFilter()
    T = pose_at(0.3)
    assert f.update(0.3, T) is not None and np.array_equal(f.update(0.4, T), T)
    with pytest.raises(ValueError, match="position_sigma_m"):
        PoseFilterConfig(position_sigma_m=-1.0)
    with pytest.raises(ValueError, match="acceleration_sigma"):
        PoseFilterConfig(position_sigma_m=0.05, acceleration_sigma=0.0)
    with pytest.raises(ValueError, match="finite"):
        PoseFilter(PoseFilterConfig(position_sigma_m=0.05)).update(0.0, np.full((4, 4), np.nan))


def test_a_constant_twist_passes_unchanged_and_noise_is_reduced():
    f = PoseFilter(PoseFilterConfig(position_sigma_m=0.05, acceleration_sigma=2.0))
    for t in np.arange(0.0, 2.0, 0.1):                      # noise-free: nothing to correct
        np.testing.assert_allclose(f.update(t, pose_at(t)), pose_at(t), atol=1e-9)
    rng = np.random.default_rng(0)
    f.reset()
    raw, smooth = [], []
    for t in np.arange(0.0, 6.0, 0.1):
        T = pose_at(t).copy()
        truth = invert_transform(T)[:3, 3]
        P = invert_transform(T)
        P[:3, 3] += rng.normal(scale=0.05, size=3)          # 5 cm of position noise
        out = invert_transform(f.update(t, invert_transform(P)))
        raw.append(np.linalg.norm(P[:3, 3] - truth))
        smooth.append(np.linalg.norm(out[:3, 3] - truth))
    assert np.mean(smooth[10:]) < 0.8 * np.mean(raw[10:])


def test_the_filter_restarts_on_a_gap_a_jump_and_an_old_stamp():
    f = PoseFilter(PoseFilterConfig(position_sigma_m=0.05, acceleration_sigma=2.0,
                                    max_gap_s=1.0, reset_translation_m=0.5))
    for t in (0.0, 0.1, 0.2):
        f.update(t, pose_at(t))
    off = pose_at(0.3) @ make_transform(np.eye(3), [0.02, 0.0, 0.0])
    assert not np.allclose(f.update(0.3, off), off)                    # blended
    far = pose_at(0.4) @ make_transform(np.eye(3), [2.0, 0.0, 0.0])
    np.testing.assert_allclose(f.update(0.4, far), far)                # a jump: taken as is
    np.testing.assert_allclose(f.update(2.0, off), off)                # a gap: taken as is
    np.testing.assert_allclose(f.update(1.0, far), far)                # older: taken as is
