"""a2si_core.node_params: register_node's parameter table and its checks, without ROS.

One table serves the node (a2si_ros.register_node declares every entry with a
ParameterDescriptor built from it) and the offline evaluator (bags/evaluate_offline.py reads
the defaults and ranges to accept ``-p name:=value`` the way the node would), so offline
evaluation needs no rclpy. Every entry is documented again, with its default, in
config/register_node.yaml (a test holds the two equal). Over 400 lines on purpose: the
table holds every parameter with its description, and splitting it would give the node
two places to look a parameter up.
"""
from __future__ import annotations

import re

from a2si_core import frames
from a2si_core.flow_tracking import FlowConfig
from a2si_core.frames import OPTICAL_RPY
from a2si_core.map_alignment import AlignConfig
from a2si_core.map_paint import PaintConfig
from a2si_core.pose_filter import PoseFilterConfig
from a2si_core.tracking import PRIOR_USES, TrackingConfig
from a2si_core.view_search import ViewSearchConfig

# The choices of a switch parameter. YAML, and so ROS's -p name:=value, reads on/off (and
# true/false, yes/no) as booleans: ``normalize_value`` takes those as "on"/"off".
SWITCH = ("model", "on", "off")

# name -> (default, description, range (lo, hi) or choices tuple or None, read_only)
PARAMETERS: dict[str, tuple] = {
    "mode": ("fragment", "fragment (image+camera_info+local cloud) or map (latched map + prior)",
             ("fragment", "map"), True),
    "checkpoint": ("", "model checkpoint path; empty = the shipped default "
                   "(a2si_core/weights), random weights with a warning if none is shipped",
                   None, True),
    "preset": ("", "empty = use the checkpoint; live/paper = build that preset with RANDOM "
               "weights (tests and benchmarks only)", ("", "live", "paper"), True),
    "variant": ("M8", "paper variant used with preset", ("M1", "M2", "M3", "M4", "M5", "M6",
                                                          "M7", "M8"), True),
    "device": ("cpu", "torch device: cpu, cuda or cuda:N", None, True),
    "autostart": (True, "configure and activate at start-up (plain use); false = stay "
                  "unconfigured for a lifecycle manager (nav2's lifecycle_manager)", None, True),
    "image_topic": ("image", "sensor_msgs/Image input", None, True),
    "image_transport": ("raw", "raw: sensor_msgs/Image on image_topic; compressed: "
                        "sensor_msgs/CompressedImage (jpeg/png) on <image_topic>/compressed",
                        ("raw", "compressed"), True),
    "image_rect": (False, "the image is already rectified (image_proc's image_rect): "
                   "intrinsics from CameraInfo P, no undistortion", None, True),
    "camera_info_topic": ("camera_info", "sensor_msgs/CameraInfo input", None, True),
    "cloud_topic": ("cloud", "fragment mode: local sensor_msgs/PointCloud2", None, True),
    "map_topic": ("map_cloud", "map mode: latched (transient-local) map PointCloud2", None, True),
    "map_file": ("", "map mode: read the map from this PLY/PCD file at configure (in "
                 "frame_id, else map_frame; its colours if it has them and use_cloud_color) "
                 "instead of subscribing to map_topic; empty = map_topic", None, True),
    "prior_pose_topic": ("prior_pose", "map mode: geometry_msgs/PoseStamped prior camera pose",
                         None, True),
    "initialpose_topic": ("initialpose", "map mode: PoseWithCovarianceStamped prior (RViz)",
                          None, True),
    "pose_topic": ("pose", "geometry_msgs/PoseStamped output", None, True),
    "pose_cov_topic": ("pose_with_covariance", "PoseWithCovarianceStamped output", None, True),
    "match_image_topic": ("match_image", "match visualisation output", None, True),
    "painted_map_topic": ("painted_map", "map mode, paint_map: the painted points with their "
                          "colours (PointCloud2 x, y, z, rgb; latched), the map of a later run",
                          None, True),
    "frame_id": ("", "frame of the published poses; empty = the cloud's/map's header frame; "
                 "non-empty = clouds/maps/priors in another (non-empty) frame are rejected",
                 None, True),
    "camera_frame_id": ("", "expected image/camera_info frame; empty = accept any", None, True),
    "pose_convention": ("optical", "pose of the optical frame (z forward, x right, y down) "
                        "or of the REP-103 body frame (x forward, y left, z up) at the same "
                        "origin; priors are read in the same convention", ("optical", "body"),
                        False),
    "initialpose_frame": ("base_link", "initialpose is the pose of: base_link (RViz's 2D Pose "
                          "Estimate; the camera prior goes through base_from_camera_xyz_rpy "
                          "and camera_height) or camera (read like prior_pose)",
                          ("base_link", "camera"), False),
    "camera_height": (1.0, "m the camera is lifted above base_link, on top of the extrinsic's "
                      "z (for users without a measured extrinsic)", (-100.0, 100.0), False),
    "base_from_camera_xyz_rpy": ([0.0, 0.0, 0.0, *OPTICAL_RPY], "camera optical frame in "
                                 "base_link: x, y, z (m), roll, pitch, yaw (rad, URDF order); "
                                 "default: looking along base +x", None, False),
    "publish_tf": (False, "broadcast the localization on /tf (REP-105): map_frame -> odom_frame "
                   "(through the odom_frame -> base_frame transform on /tf) or, with odom_frame "
                   "empty, map_frame -> base_frame", None, True),
    "map_frame": ("map", "parent frame of the broadcast transform; a pose computed in another "
                  "frame (a fragment's) goes through /tf_static to it", None, True),
    "odom_frame": ("odom", "odometry frame (REP-105); empty = broadcast map_frame -> "
                   "base_frame directly", None, True),
    "base_frame": ("base_link", "the robot base frame (REP-105)", None, True),
    "camera_extrinsic": ("auto", "where T_base_from_camera comes from: tf (base_frame -> the "
                         "image's frame_id on /tf_static or /tf), parameter "
                         "(base_from_camera_xyz_rpy + camera_height), auto (tf when known, "
                         "else parameter)", ("auto", "tf", "parameter"), True),
    "pose_of": ("camera", "what pose / pose_with_covariance are the pose of: camera (its "
                "optical frame, or body with pose_convention) or base (base_frame, composed "
                "with the camera extrinsic, covariance carried over)", ("camera", "base"),
                False),
    "transform_tolerance": (0.0, "s added to the broadcast transform's stamp (nav2 amcl's "
                            "convention: the correction stays valid until the next one)",
                            (0.0, 10.0), False),
    "max_tf_age": (1.0, "s: a dynamic transform (odom -> base_link) older than this against "
                   "the image stamp is not used (the broadcast is skipped with a diagnostic)",
                   (0.0, 3600.0), False),
    "sync_slop": (0.05, "max stamp spread (s) within one synchronised set", (0.0, 10.0), False),
    "sync_queue_size": (10, "messages kept per input stream while waiting for a match",
                        (1, 100), True),
    "sync_camera_info": (True, "true: CameraInfo is part of the synchronised set; false: the "
                         "latest CameraInfo is used with every image", None, True),
    "max_image_age": (1.0, "images, clouds and synchronised CameraInfo older than this many "
                      "seconds against the node clock are rejected; 0 disables", (0.0, 3600.0),
                      False),
    "max_busy_wait": (0.0, "an image still waiting for a busy inference this many seconds "
                      "after its stamp (node clock) is answered as dropped then, instead of "
                      "when the next image replaces it (at 6 Hz 167 ms later); the next "
                      "image is registered instead; 0 = wait to be replaced (the default: "
                      "0.1 answered more images in time on unseen rooms at 6 Hz but posed "
                      "fewer within 10 cm, docs/experiments.md)",
                      (0.0, 10.0), False),
    "max_future_stamp": (0.1, "messages stamped more than this many seconds ahead of the node "
                         "clock are rejected (a clock fault; as the order reference they would "
                         "hold back every later message); 0 disables", (0.0, 3600.0), False),
    "max_image_pixels": (4096 * 4096, "larger images are rejected", (1, 1 << 28), False),
    "max_cloud_points": (2_000_000, "larger clouds (height*width) are rejected", (1, 1 << 28),
                         False),
    "min_cloud_points": (50, "clouds/crops with fewer finite points are rejected",
                         (1, 1 << 28), False),
    "min_inliers": (20, "fewer PnP inliers: rejected (diagnostic only)", (0, 1_000_000), False),
    "min_inlier_ratio": (0.0, "lower inlier ratio: rejected", (0.0, 1.0), False),
    "max_translation_jump": (1.0, "metres the camera may move between accepted poses within "
                             "jump_timeout; 0 disables", (0.0, 1000.0), False),
    "max_rotation_jump": (45.0, "degrees the camera may turn between accepted poses within "
                          "jump_timeout; 0 disables", (0.0, 180.0), False),
    "max_speed": (1.0, "m/s: besides max_translation_jump, the camera may move at most "
                  "max_speed x (time between the poses) + jump_noise between accepted poses; "
                  "0 disables", (0.0, 1000.0), False),
    "jump_noise": (0.2, "metres a pose estimate may be off by itself, allowed on top of "
                   "max_speed x time", (0.0, 1000.0), False),
    "jump_timeout": (2.0, "an accepted pose older than this (s, by image stamp) no longer "
                     "constrains jumps", (0.0, 3600.0), False),
    "crop_depth_min": (0.1, "map mode: nearest kept depth (m) of the prior frustum",
                       (0.0, 1000.0), False),
    "crop_depth_max": (6.0, "map mode: farthest kept depth (m)", (0.01, 1000.0), False),
    "crop_margin": (0.25, "map mode: frustum margin as a fraction of the image size per side",
                    (0.0, 5.0), False),
    "global_search": (True, "map mode without prior (or an empty prior crop): search map crops",
                      None, False),
    "network_search": (False, "map mode, global_search: when the map cannot be searched by "
                       "its views (no colours and no map_paint_file, or too large to index), "
                       "true = search it with the network over global_crop_size crops; false "
                       "(default since 2026-12-25) = no pose until a prior arrives: in 4 unseen "
                       "rooms the network's search put no image within 10 cm and most > 0.5 m "
                       "off (docs/experiments.md)", None, False),
    "global_crop_size": (4.0, "global search cube side (m)", (0.1, 1000.0), False),
    "global_stride": (2.0, "global search crop-centre pitch (m)", (0.05, 1000.0), False),
    "global_max_crops": (50, "global search: at most this many crops (most populated)",
                         (1, 100_000), False),
    "view_search": (True, "map mode, a map with colours and the view step on: the global "
                    "search renders the map at candidate viewpoints once per map and camera "
                    "(a2si_core/view_search.py; minutes for a room on a 2-core CPU, on a worker "
                    "thread) and registers the image at the views that look like it; false = "
                    "the network's crop search (global_crop_size ...), as for a colourless map",
                    None, False),
    "map_up": ([0.0, 0.0, 1.0], "map mode: the map frame's up axis (REP 103: z up), around "
               "which the view search turns its viewpoints", None, False),
    "view_search_max_views": (1000, "view search: at most this many viewpoints (each costs a "
                              "rendering once, ~0.2 s here, and ~270 KB)", (1, 100_000), False),
    "view_index_cache": ("default", "folder where view search indices are kept between runs "
                         "(keyed by the map's content, the camera and the settings; ~270 MB "
                         "for a kitchen); default = $XDG_CACHE_HOME/a2si/view_index (else "
                         "~/.cache/a2si/view_index); empty = none", None, False),
    "view_index_cache_mb": (2000.0, "view_index_cache: after an index is saved, the least "
                            "recently used ones are removed until the folder's indices take at "
                            "most this many MB; 0 = no limit", (0.0, 1e9), False),
    "max_rejections": (5, "map mode: consecutive frames without an accepted pose while "
                       "TRACKING before the node is LOST (recovery, then the global search)",
                       (1, 1_000_000), False),
    "recovery_frames": (10, "map mode, LOST: frames registered around the last accepted poses "
                        "(in turn) before the global search; 0 = search at once; without the "
                        "global search the recovery goes on", (0, 1_000_000), False),
    "smoothing_position_sigma": (0.0, "map mode: noise (m) of one registered camera position for "
                                 "smoothing the published poses (a2si_core/pose_filter.py); 0 = "
                                 "publish each pose as registered", (0.0, 10.0), False),
    "smoothing_acceleration_sigma": (2.0, "map mode: the camera's acceleration (m/s^2, one sigma) "
                                     "the smoothing allows for; larger follows faster, smooths "
                                     "less", (0.001, 1000.0), False),
    "prior_gate": (True, "map mode: the first registration after an external prior (prior_pose, "
                   "initialpose) must lie within the jump limits of that prior (widened by an "
                   "initialpose's covariance); false = a prior resets the jump check", None, False),
    "flow_tracking": (True, "map mode: after an accepted pose, follow its map points into the "
                      "next images by optical flow (a2si_core/flow_tracking.py; ~10 ms an image "
                      "instead of ~0.5 s); the network registers an image only when the flow "
                      "gives no pose", None, False),
    "catch_up_images": (30, "map mode, optical flow: after the node was busy with one image "
                        "for more than 0.25 s (a registration, or catching up before it) "
                        "the flow follows up to this many of the images dropped meanwhile "
                        "(evenly spread; see publish_caught_up), so that the next image "
                        "is tracked from where the camera is now (on 16 live runs of unseen "
                        "rooms at 10 Hz: 10 posed 568 instead of 421 of 800 images within "
                        "10 cm; on 24 more from rough starts, 30 posed 1,061 instead of 968 "
                        "of 1,200, docs/experiments.md); 0 = off", (0, 1000), False),
    "publish_caught_up": (True, "map mode, with catch_up_images: also publish the pose of "
                          "each dropped image the flow follows, stamped with that image and "
                          "before the newest image's pose (stamp order kept); late, 0.1-1 s "
                          "after the image, which was answered as dropped at once (on 16 live "
                          "runs of unseen rooms at 10 Hz: 695 instead of 578 of 800 images "
                          "within 10 cm, docs/experiments.md); false = no late poses",
                          None, False),
    "trust_initial_pose": (False, "map mode: when the image after an initial pose "
                           "(prior_pose_topic, /initialpose) gets no registration, that pose "
                           "is accepted as its own and the optical flow follows from it (on a "
                           "map without colours with paint_map, it is the pose at once and "
                           "paints the map); for a map without colours (a lidar's) and an "
                           "exact start, e.g. a robot at its dock: a wrong initial pose is "
                           "then followed as given", None, False),
    "flow_predict": (True, "map mode, optical flow: start each track where the motion "
                     "model's predicted pose moves it, not where it was (for images far "
                     "apart, as after a slow registration; on unseen rooms at 6 Hz 162 "
                     "instead of 153 of 240 images within 10 cm); false = where it was",
                     None, False),
    "flow_check_interval": (10, "map mode, optical flow: one image in this many is also "
                            "registered, and the flow's anchor is corrected by the registrations "
                            "that agree (a2si_core/flow_tracking.py AnchorCorrection); 0 = never",
                            (0, 1_000_000), False),
    "flow_correction_radius": (0.2, "m: check registrations whose cameras lie this close agree",
                               (0.001, 100.0), False),
    "flow_correction_support": (2, "agreeing registrations (the anchor's counts) the flow's "
                                "correction needs", (1, 1000), False),
    "map_alignment": (True, "map mode, maps with colours: refine each registration, and one "
                      "optical-flow pose in map_alignment_interval (on the worker thread), by "
                      "aligning the image to the map rendered at the pose "
                      "(a2si_core/map_alignment.py); an aligned registration's inliers count "
                      "for min_inliers, with no pose from the network the prediction is aligned, "
                      "and a recovery or search result must align", None, False),
    "paint_map": (True, "map mode, a map without colours (a lidar's), with "
                  "trust_initial_pose: the initial pose is the first image's pose and paints "
                  "the map points that image sees with its colours, later accepted poses paint "
                  "the points not yet painted (a point keeps its first colour), map_alignment "
                  "aligns the optical flow's poses to them, and a network pose they do not "
                  "confirm is refused (a2si_core/map_paint.py; on 8 unseen rooms from starts "
                  "exact or 2 cm / 0.5 deg off: 711 instead of 396 of 800 images within 10 cm, "
                  "none > 0.5 m off instead of 55, docs/experiments.md); the poses are as good "
                  "as the start: a start a few degrees off stays off", None, False),
    "align_initial_pose": (True, "map mode, maps with colours, map_alignment: the image "
                           "after an initial pose (prior_pose_topic, /initialpose) is first "
                           "aligned to the map rendered at that pose; when the alignment moves "
                           "it less than 0.15 m and 5 deg, the aligned pose is the image's at "
                           "once (0.1-0.3 s instead of a 0.5-1.2 s registration, during which a "
                           "camera drops images; on 8 unseen rooms from the true start the "
                           "first pose 1,013 ms sooner, the same poses, docs/experiments.md), "
                           "else the image is registered around it as when false", None, False),
    "confirm_initial_pose": (False, "map mode, maps with colours: until a pose is accepted "
                             "after an initial pose, a network registration around it that "
                             "the alignment to the map's colours does not confirm is refused "
                             "(as a recovery's or a search's is) and the map is searched by "
                             "its views at once (from RViz's 0.5 m / 15 deg start a look-alike "
                             "0.6-1.8 m off was otherwise followed in 1 of 32 runs on 16 "
                             "unseen rooms, 4 of 32 rooms before the view step's widened "
                             "rendering; two rules did not make it the default, "
                             "docs/experiments.md)",
                             None, False),
    "map_alignment_interval": (10, "map mode, map_alignment: one optical-flow pose in this many "
                               "is aligned; 0 = only the network's registrations",
                               (0, 1_000_000), False),
    "pnp_seeded_iterations": (100, "map mode: RANSAC iterations when the matches agree with the "
                              "predicted pose (it then seeds PnP); 0 = always full RANSAC",
                              (0, 1_000_000), False),
    "prior_use": ("seed", "map mode: what a predicted pose the matches disagree with is used "
                  "for: seed = nothing (full RANSAC, the model's second hypothesis), hypothesis "
                  "= it competes with PnP's pose, direct = guided re-matching starts from it "
                  "without PnP (a2si_core/tracking.py)", PRIOR_USES, False),
    "pnp_reprojection_error": (0.0, "PnP RANSAC threshold in network-input pixels; 0 = the "
                               "model config's", (0.0, 100.0), True),
    "pnp_iterations": (0, "PnP RANSAC iterations; 0 = the model config's", (0, 1_000_000), True),
    "pnp_confidence": (0.0, "PnP RANSAC confidence; 0 = the model config's", (0.0, 1.0), True),
    "pnp_guided": ("model", "guided re-matching after PnP (more accurate on scenes unlike the "
                   "training data, costs CPU time): on, off, or model = the model config's",
                   SWITCH, True),
    "pnp_global_hypothesis": ("model", "a second pose from fine matches over the whole image, the "
                              "one the image features agree with best kept (registers more on "
                              "unseen views, costs CPU time; a2si_core/verification.py): on, "
                              "off, or model = the model config's", SWITCH, True),
    "view_matching": ("model", "clouds and maps with colours: the view step "
                      "(a2si_core/view_matching.py: the cloud rendered from its own frame, or "
                      "the map crop at the prior, then at the network's pose, matched to the "
                      "image by pretrained ALIKED keypoints; registers far more images in "
                      "rooms the model never saw; tried before the network, which runs "
                      "only when it fails): on, off, or "
                      "model = the model config's (on in the shipped checkpoint)",
                      SWITCH, False),
    "use_cloud_color": (True, "pass the rgb/rgba colour of clouds and the map to the model "
                        "(colour models use it, others ignore it) and to map_alignment",
                        None, True),
    "covariance_min_pixel_sigma": (1.0, "floor of the pixel noise used for the covariance",
                                   (0.01, 100.0), False),
    "publish_match_image": (False, "publish the match visualisation", None, False),
    "diagnostics_period": (1.0, "seconds between periodic /diagnostics", (0.05, 60.0), True),
    "log_throttle": (5.0, "seconds between terminal WARN lines of one rejection reason or "
                     "bad-input kind (the rest are counted in the next line); 0 = every one",
                     (0.0, 3600.0), False),
    "map_paint_file": ("", "map mode, a map without colours: the colours an earlier run "
                       "painted on it (its painted_map_file), put on the map's points when it "
                       "arrives; the global search runs on them, and paint_map paints on from "
                       "the poses found; empty = none", None, True),
    "painted_map_file": ("", "map mode, paint_map: also write the painted map to this PLY/PCD "
                         "file (atomically) when it is published; a later run's map_file; "
                         "empty = none", None, True),
    "painted_map_period": (5.0, "seconds between publications of the painted map on "
                           "painted_map_topic, when it changed since the last; 0 = none",
                           (0.0, 3600.0), True),
    "status_log_period": (5.0, "seconds between one-line INFO status reports (rates, "
                          "counts, drops); 0 = none", (0.0, 3600.0), True),
}

_DEVICE = re.compile(r"^(cpu|cuda(:\d+)?)$")


def defaults() -> dict:
    """{name: default} of every parameter."""
    return {name: entry[0] for name, entry in PARAMETERS.items()}


def normalize_value(name: str, value):
    """``value`` as the table types it: a switch parameter given as a boolean (``off``,
    ``false``, ... parsed by YAML) becomes "on" / "off"; every other value is returned as is."""
    if PARAMETERS[name][2] == SWITCH and isinstance(value, bool):
        return "on" if value else "off"
    return value


def check_value(name: str, value) -> str:
    """'' when ``value`` is acceptable for ``name`` beyond what a ROS descriptor enforces
    (types, numeric ranges): string choices, the device pattern, the extrinsic's form."""
    default, _, spec, _ = PARAMETERS[name]
    if isinstance(default, str) and isinstance(spec, tuple) and value not in spec:
        return f"{name}={value!r} is not one of {list(spec)}"
    if name == "device" and not _DEVICE.match(value):
        return f"device={value!r} is not cpu, cuda or cuda:N"
    if name == "map_up":
        up = list(value) if isinstance(value, (list, tuple)) else []
        if len(up) != 3 or not all(isinstance(c, (int, float)) for c in up) \
                or sum(float(c) ** 2 for c in up) < 1e-12:
            return f"map_up must be three numbers, not all zero, got {value!r}"
    if name == "base_from_camera_xyz_rpy":
        try:
            frames.xyz_rpy_to_matrix(value)
        except ValueError as exc:
            return f"{name}: {exc}"
    return ""


def cross_check(values: dict) -> tuple[str, str]:
    """(parameter, problem) of the first rule between parameters that ``values`` breaks, or
    ("", "")."""
    if values["crop_depth_min"] >= values["crop_depth_max"]:
        return "crop_depth_min", (f"crop_depth_min {values['crop_depth_min']} must be < "
                                  f"crop_depth_max {values['crop_depth_max']}")
    return "", ""


def tracking_config(values: dict) -> TrackingConfig:
    """The map-mode tracker's configuration from the parameters."""
    return TrackingConfig(max_rejections=values["max_rejections"],
                          recovery_frames=values["recovery_frames"],
                          seeded_iterations=values["pnp_seeded_iterations"],
                          prior_use=values["prior_use"])


def flow_config(values: dict) -> FlowConfig:
    """The map-mode optical-flow tracking's configuration from the parameters."""
    return FlowConfig(enabled=values["flow_tracking"],
                      check_interval=values["flow_check_interval"],
                      predict=values["flow_predict"],
                      correction_radius=values["flow_correction_radius"],
                      correction_support=values["flow_correction_support"])


def paint_config(values: dict) -> PaintConfig:
    """The painting of a map without colours from the parameters."""
    return PaintConfig(enabled=values["paint_map"])


def base_from_camera(values: dict):
    """T_base_from_camera (4, 4) as the parameters give it (``base_from_camera_xyz_rpy``,
    ``camera_height``): the camera extrinsic without TF."""
    return frames.base_from_camera(values["base_from_camera_xyz_rpy"], values["camera_height"])


def align_config(values: dict) -> AlignConfig:
    """The map-mode alignment to the map's colours from the parameters."""
    return AlignConfig(enabled=values["map_alignment"],
                       interval=values["map_alignment_interval"])


def view_search_config(values: dict) -> ViewSearchConfig:
    """The map-mode view search's configuration from the parameters."""
    return ViewSearchConfig(up=tuple(float(c) for c in values["map_up"]),
                            max_views=values["view_search_max_views"])


def pose_filter_config(values: dict) -> PoseFilterConfig:
    """The map-mode pose smoothing's configuration from the parameters."""
    return PoseFilterConfig(position_sigma_m=values["smoothing_position_sigma"],
                            acceleration_sigma=values["smoothing_acceleration_sigma"])


def pnp_overrides(values: dict) -> dict:
    """The ``PnPConfig`` fields the ``pnp_*`` parameters override (0 / "model" = keep the
    model config's), for ``dataclasses.replace`` on the registrar's ``cfg.pnp``."""
    pnp = {k: v for k, v in (("reprojection_error", values["pnp_reprojection_error"]),
                             ("iterations", values["pnp_iterations"]),
                             ("confidence", values["pnp_confidence"])) if v}
    if values["pnp_guided"] != "model":
        pnp["guided"] = values["pnp_guided"] == "on"
    if values["pnp_global_hypothesis"] != "model":
        pnp["global_hypothesis"] = values["pnp_global_hypothesis"] == "on"
    return pnp
