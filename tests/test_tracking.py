"""a2si_core.tracking: constant-velocity motion model, TRACKING/LOST/SEARCHING, PnP seeding."""
import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from a2si_core.geometry import invert_transform, make_transform
from a2si_core.motion_model import ConstantVelocityModel, se3_exp, se3_log
from a2si_core.tracking import (PnPSeeding, Tracker, TrackingConfig, TrackingState, pnp_seeding,
                                prior_agreement)

# A screw motion: 0.9 rad/s about a tilted axis while moving 0.6 m/s forward and sideways in
# the camera's own axes; a constant body twist, i.e. the motion the model assumes.
TWIST = np.array([0.3, -0.8, 0.25, 0.5, -0.1, 0.6])
P_START = make_transform(Rotation.from_euler("xyz", [0.2, -1.1, 0.4]).as_matrix(),
                         np.array([1.5, -0.3, 2.0]))


def pose_at(t: float) -> np.ndarray:
    """T_cam_from_map of the constant-twist trajectory at time t (s)."""
    return invert_transform(P_START @ se3_exp(TWIST * t))


def test_se3_exp_log_round_trip_including_tiny_angles():
    rng = np.random.default_rng(0)
    for scale in (1e-9, 1e-5, 1e-3, 0.3, 2.5):
        xi = rng.normal(size=6) * np.r_[scale, scale, scale, 1, 1, 1]
        np.testing.assert_allclose(se3_log(se3_exp(xi)), xi, atol=1e-10)
    np.testing.assert_allclose(se3_exp(np.zeros(6)), np.eye(4), atol=0)


def test_motion_model_predicts_a_constant_velocity_trajectory_exactly():
    model = ConstantVelocityModel(max_velocity_gap_s=1.0)
    # uneven gaps between accepted poses, and predictions at uneven distances ahead
    stamps = [10.0, 10.033, 10.1, 10.45, 10.52]
    for t in stamps:
        model.update(t, pose_at(t))
    for ahead in (0.0, 0.01, 0.2, 0.9, -0.05):
        t = stamps[-1] + ahead
        T_pred = model.predict(t)
        T_true = pose_at(t)
        np.testing.assert_allclose(T_pred[:3, 3], T_true[:3, 3], atol=1e-9)
        np.testing.assert_allclose(T_pred[:3, :3], T_true[:3, :3], atol=1e-9)
    # the motion really turns and translates, so a constant-position guess would be far off
    assert np.linalg.norm(model.predict(stamps[-1] + 0.5)[:3, 3] - pose_at(stamps[-1])[:3, 3]) > 0.2


def test_motion_model_with_no_pose_one_pose_and_a_stale_velocity():
    model = ConstantVelocityModel(max_velocity_gap_s=0.5)
    assert model.predict(1.0) is None and not model.has_pose
    model.update(1.0, pose_at(0.0))
    np.testing.assert_allclose(model.predict(1.3), pose_at(0.0), atol=1e-12)
    assert not model.has_velocity
    model.update(3.0, pose_at(2.0))           # 2 s after the first: no velocity from them
    assert not model.has_velocity
    np.testing.assert_allclose(model.predict(3.1), pose_at(2.0), atol=1e-12)
    model.update(3.2, pose_at(2.2))
    np.testing.assert_allclose(model.predict(3.3), pose_at(2.3), atol=1e-9)
    # no further ahead than the velocity's own horizon (0.5 s)
    np.testing.assert_allclose(model.predict(9.0), pose_at(2.7), atol=1e-9)
    with pytest.raises(ValueError, match="increasing stamps"):
        model.update(3.2, pose_at(2.2))
    with pytest.raises(ValueError, match="finite"):
        model.update(4.0, np.full((4, 4), np.nan))
    model.reset()
    assert model.predict(5.0) is None


def test_state_machine_lost_after_n_rejections_searching_on_request_tracking_on_success():
    tracker = Tracker(TrackingConfig(max_rejections=3))
    assert tracker.state is TrackingState.LOST and tracker.wants_global_search
    assert tracker.prior(0.0) is None
    assert tracker.begin_search() is TrackingState.SEARCHING
    assert tracker.on_rejected() is TrackingState.SEARCHING          # the search goes on
    assert tracker.on_accepted(0.0, pose_at(0.0)) is TrackingState.TRACKING
    tracker.on_accepted(0.1, pose_at(0.1))
    np.testing.assert_allclose(tracker.prior(0.2), pose_at(0.2), atol=1e-9)
    with pytest.raises(ValueError, match="relocalize"):
        tracker.begin_search()

    assert tracker.on_rejected() is TrackingState.TRACKING
    assert tracker.on_rejected() is TrackingState.TRACKING
    tracker.on_accepted(0.2, pose_at(0.2))                            # a success resets the count
    states = [tracker.on_rejected() for _ in range(3)]
    assert states == [TrackingState.TRACKING, TrackingState.TRACKING, TrackingState.LOST]
    assert tracker.wants_global_search and tracker.prior(0.5) is None
    assert not tracker.motion.has_pose                                 # its prior led to them
    assert tracker.begin_search() is TrackingState.SEARCHING
    assert tracker.on_accepted(1.0, pose_at(1.0)) is TrackingState.TRACKING

    # the service forces a search from TRACKING and drops the motion model
    assert tracker.relocalize() is TrackingState.SEARCHING
    assert tracker.prior(1.1) is None and not tracker.motion.has_pose
    assert tracker.on_accepted(1.2, pose_at(1.2)) is TrackingState.TRACKING
    # an external prior re-initialises: tracking from it, without the earlier velocity
    tracker.on_accepted(1.3, pose_at(1.3))
    assert tracker.seed(1.4, pose_at(0.0)) is TrackingState.TRACKING
    np.testing.assert_allclose(tracker.prior(1.6), pose_at(0.0), atol=1e-12)
    # a pose at the seed's own stamp (the node seeds at the image's stamp) or older restarts
    # the motion model instead of failing on a non-increasing stamp
    assert tracker.on_accepted(1.4, pose_at(1.4)) is TrackingState.TRACKING
    assert tracker.on_accepted(0.5, pose_at(0.5)) is TrackingState.TRACKING
    assert not tracker.motion.has_velocity and tracker.motion.last_stamp == 0.5
    with pytest.raises(ValueError, match="max_rejections"):
        TrackingConfig(max_rejections=0)


def test_pnp_seeding_policy():
    cfg = TrackingConfig(agree_min_inliers=30, agree_min_inlier_ratio=0.1,
                         seeded_iterations=100)
    assert pnp_seeding(None, 500, cfg, 1000) == PnPSeeding(1000, False, "no prior")
    agree = pnp_seeding(120, 1000, cfg, 1000)
    assert (agree.iterations, agree.use_prior) == (100, True)
    assert pnp_seeding(120, 1000, cfg, 50).iterations == 50          # never above the full count
    assert pnp_seeding(29, 100, cfg, 1000).iterations == 1000         # too few inliers
    assert pnp_seeding(60, 1000, cfg, 1000).iterations == 1000        # 6 % < 10 %
    assert pnp_seeding(0, 0, cfg, 1000).iterations == 1000
    with pytest.raises(ValueError, match="prior_inliers"):
        pnp_seeding(11, 10, cfg, 1000)
    with pytest.raises(ValueError, match="full_iterations"):
        pnp_seeding(None, 10, cfg, 0)
    with pytest.raises(ValueError, match="seeded_iterations"):
        TrackingConfig(seeded_iterations=-1)
    # 0: never seeded, however well the matches agree (the prior still sets the frame)
    off = pnp_seeding(900, 1000, dataclasses.replace(cfg, seeded_iterations=0), 1000)
    assert off.iterations == 1000 and not off.use_prior and off.reason == "seeding off"


def test_prior_agreement_counts_reprojections_at_the_prior():
    rng = np.random.default_rng(3)
    K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
    T = pose_at(0.0)
    cam = np.c_[rng.uniform(-1, 1, (200, 2)), rng.uniform(2, 5, 200)]
    points = (invert_transform(T) @ np.c_[cam, np.ones(200)].T).T[:, :3]
    pixels = (cam @ K.T)[:, :2] / cam[:, 2:]
    pixels[:50] += 20.0                                                # 50 outliers
    assert prior_agreement(T, pixels, points, K, threshold_px=4.0) == 150
    far = T @ make_transform(np.eye(3), np.array([0.5, 0, 0]))         # a prior 0.5 m off
    assert prior_agreement(far, pixels, points, K, threshold_px=4.0) < 10
    behind = make_transform(Rotation.from_euler("y", np.pi).as_matrix(), np.zeros(3)) @ T
    assert prior_agreement(behind, pixels, points, K, threshold_px=1e9) == 0


def test_seeded_pnp_runs_fewer_ransac_iterations_only_with_an_agreeing_prior(monkeypatch):
    """The iterations OpenCV is asked for, spied: the seeded count with a prior the matches
    agree with, the full count with a wrong one or none; the pose is right in every case."""
    import cv2 as cv2_mod

    from a2si_core.config import PnPConfig
    from a2si_core.geometry import rotation_error_deg
    from a2si_core.tracking import seeded_pnp
    rng = np.random.default_rng(5)
    K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
    T = invert_transform(pose_at(0.3))
    cam = np.c_[rng.uniform(-1, 1, (300, 2)), rng.uniform(2, 5, 300)]
    points = (invert_transform(T) @ np.c_[cam, np.ones(300)].T).T[:, :3]
    pixels = (cam @ K.T)[:, :2] / cam[:, 2:] + rng.normal(0, 0.5, (300, 2))
    pixels[:120] = rng.uniform(0, 320, (120, 2))                        # 40 % outliers
    asked = []
    real = cv2_mod.solvePnPRansac

    def spy(*args, **kwargs):
        asked.append(kwargs["iterationsCount"])
        return real(*args, **kwargs)
    monkeypatch.setattr(cv2_mod, "solvePnPRansac", spy)
    pnp_cfg = PnPConfig(iterations=1000, reprojection_error=4.0)
    cfg = TrackingConfig(seeded_iterations=50)
    near = make_transform(Rotation.from_rotvec([0.002, 0, 0]).as_matrix(), [0.01, 0, 0]) @ T
    wrong = make_transform(Rotation.from_rotvec([0, 0.5, 0]).as_matrix(), [0.8, 0, 0]) @ T
    outcomes = {name: seeded_pnp(pixels, points, K, pnp_cfg, prior, cfg)
                for name, prior in (("near", near), ("wrong", wrong), ("none", None))}
    assert asked == [50, 1000, 1000]
    assert outcomes["near"][1].use_prior and not outcomes["wrong"][1].use_prior
    for res, _ in outcomes.values():
        assert res.registered and rotation_error_deg(res.T_cam_from_cloud[:3, :3], T[:3, :3]) < 0.5
    # a seed that beats what RANSAC finds is kept: with one iteration RANSAC alone is a gamble
    one = seeded_pnp(pixels, points, K, pnp_cfg, near, TrackingConfig(seeded_iterations=1))[0]
    assert one.registered and rotation_error_deg(one.T_cam_from_cloud[:3, :3], T[:3, :3]) < 0.5


def test_recovery_anchors_are_spaced_accepted_poses_in_turn_then_the_search():
    cfg = TrackingConfig(max_rejections=2, recovery_frames=4, recovery_anchors=3,
                         recovery_spacing_s=0.5)
    tracker = Tracker(cfg)
    assert tracker.recovery_anchors() == []                            # no pose yet: search
    for t in np.arange(0.0, 2.05, 0.1):                                # 10 Hz for 2 s
        tracker.on_accepted(t, pose_at(t))
    assert tracker.recovery_anchors() == []                            # TRACKING: no recovery
    # newest, then the newest >= 0.5 s older than the one before, three at most
    stamps = [s for s, _ in tracker.anchors()]
    np.testing.assert_allclose(stamps, [2.0, 1.5, 1.0], atol=1e-9)
    assert len(tracker.history) <= 20                                  # not every pose kept
    tracker.on_rejected()
    assert tracker.on_rejected() is TrackingState.LOST
    got = []
    for _ in range(4):                                                 # recovery_frames
        order = tracker.recovery_anchors()
        assert len(order) == 3
        stamp, T = order[0]
        got.append(stamp)
        np.testing.assert_allclose(T, pose_at(stamp), atol=1e-12)
        assert tracker.on_rejected() is TrackingState.LOST
    np.testing.assert_allclose(got, [2.0, 1.5, 1.0, 2.0], atol=1e-9)   # one per image, in turn
    assert tracker.recovery_anchors() == []                            # spent: the search
    assert tracker.recovery_anchors(unlimited=True)[0][0] == pytest.approx(1.5)  # no search
    # an accepted pose ends the recovery and restarts its count
    tracker.on_accepted(3.0, pose_at(3.0))
    tracker.on_rejected(), tracker.on_rejected()
    assert tracker.recovery_anchors()[0][0] == pytest.approx(3.0)
    # a prediction that sees none of the map loses the track at once, the anchors kept
    tracker.on_accepted(3.1, pose_at(3.1))
    assert tracker.lose() is TrackingState.LOST and not tracker.motion.has_pose
    assert tracker.recovery_anchors()[0][0] == pytest.approx(3.1)


def test_recovery_forgets_its_anchors_on_relocalize_and_seed_and_is_off_at_zero():
    tracker = Tracker(TrackingConfig(max_rejections=1))
    tracker.on_accepted(0.0, pose_at(0.0))
    tracker.relocalize()                                               # the pose was wrong
    assert tracker.anchors() == [] and tracker.recovery_anchors() == []
    tracker.on_accepted(1.0, pose_at(1.0))
    tracker.seed(2.0, pose_at(2.0))                                    # a re-initialisation
    assert [s for s, _ in tracker.anchors()] == [2.0]
    tracker.on_accepted(1.5, pose_at(1.5))                             # the clock went back
    assert [s for s, _ in tracker.anchors()] == [1.5]
    off = Tracker(TrackingConfig(max_rejections=1, recovery_frames=0))
    off.on_accepted(0.0, pose_at(0.0))
    assert off.on_rejected() is TrackingState.LOST and off.recovery_anchors() == []
    with pytest.raises(ValueError, match="recovery_frames"):
        TrackingConfig(recovery_frames=-1)
    with pytest.raises(ValueError, match="recovery_anchors"):
        TrackingConfig(recovery_anchors=0)
