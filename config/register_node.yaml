# register_node parameters (a2si_ros). Load with
#   register_node --ros-args --params-file config/register_node.yaml
# Every value below is the built-in default; ranges are enforced (out-of-range values are
# refused at start-up and on `set_parameters`). "read-only" parameters can only be set at
# start-up. See docs/ros.md for topics, frames and the covariance definition.
register_node:
  ros__parameters:
    # ---------------------------------------------------------------- model (read-only)
    # fragment: Image + CameraInfo + local PointCloud2 paired by time; map: latched map + prior.
    mode: fragment
    # Checkpoint path; "" = the shipped a2si_core/weights/a2si_live.pt (random weights and a
    # warning while none is shipped).
    checkpoint: ""
    # "" = use the checkpoint; live / paper = that preset with RANDOM weights (tests, benchmarks).
    preset: ""
    # Paper variant M1..M8, used only together with preset.
    variant: M8
    # Torch device: cpu, cuda or cuda:N (refused at start-up when CUDA is unavailable).
    device: cpu
    # Lifecycle (read-only): true = the node configures (loads the model, subscribes to the map)
    # and activates (subscribes to the camera) by itself; false = it stays unconfigured until a
    # lifecycle manager (nav2's lifecycle_manager, bond_timeout 0) drives it.
    autostart: true
    # ---------------------------------------------------------------- topics (read-only)
    # sensor_msgs/Image input (rgb8, bgr8, rgba8, bgra8, mono8, mono16 and the OpenCV names
    # 8UC1, 8UC3 / 8UC4 = bgr8 / bgra8, 16UC1 = mono16), sensor-data QoS.
    image_topic: image
    # raw: sensor_msgs/Image on image_topic; compressed: sensor_msgs/CompressedImage (jpeg/png,
    # decoded with OpenCV) on <image_topic>/compressed, as image_transport names it.
    image_transport: raw
    # true: the image is already rectified (image_proc's image_rect): its intrinsics are
    # CameraInfo P's 3x3 and it is not undistorted again; the pose is the rectified camera's.
    image_rect: false
    # sensor_msgs/CameraInfo input (K; D undistorted with OpenCV), sensor-data QoS.
    camera_info_topic: camera_info
    # Fragment mode: the local sensor_msgs/PointCloud2, sensor-data QoS.
    cloud_topic: cloud
    # Map mode: the map PointCloud2, reliable + transient-local (latched), depth 1.
    map_topic: map_cloud
    # Map mode: read the map from this PLY/PCD file at configure (in frame_id, else map_frame;
    # its colours if it has them and use_cloud_color) instead of subscribing to map_topic;
    # a file that cannot be read fails configure. "" = map_topic.
    map_file: ""
    # Map mode: geometry_msgs/PoseStamped prior camera pose in the map frame.
    prior_pose_topic: prior_pose
    # Map mode: geometry_msgs/PoseWithCovarianceStamped prior (RViz "2D Pose Estimate").
    initialpose_topic: initialpose
    # Output geometry_msgs/PoseStamped: camera pose in the cloud's/map's frame.
    pose_topic: pose
    # Output geometry_msgs/PoseWithCovarianceStamped (covariance from the PnP inliers).
    pose_cov_topic: pose_with_covariance
    # Output sensor_msgs/Image (rgb8) with inliers green, outliers red (publish_match_image).
    match_image_topic: match_image
    # Output sensor_msgs/PointCloud2 (x, y, z, rgb; latched) of a map without colours painted
    # from the images (paint_map): the painted points only, in the map's frame. Record it
    # (ros2 bag record) and give it as the map of a later run, which then has a coloured
    # map's view step, alignment and search from no start where it was painted.
    painted_map_topic: painted_map
    # Also write the painted map to this PLY/PCD file (atomically: a complete file or the one
    # before) each time it is published; give it as map_file to a later run. "" = none.
    painted_map_file: ""
    # Map mode, a map without colours: the colours an earlier run painted on it (its
    # painted_map_file), put on the map's points when it arrives. The global search (from no
    # start) runs on them as on a coloured map, and paint_map paints on from the poses found.
    # A file that cannot be read, or has no colours, fails configure. "" = none.
    map_paint_file: ""
    # ---------------------------------------------------------------- frames (read-only)
    # Frame of the published poses; "" = the cloud's/map's header frame_id. When set, clouds,
    # maps and priors stamped with another non-empty frame are rejected (diagnostic).
    frame_id: ""
    # Expected frame_id of images and CameraInfo; "" = accept any (they must still agree).
    camera_frame_id: ""
    # optical: pose of the camera optical frame (z forward, x right, y down); body: of a REP-103
    # body frame at the same origin (x forward, y left, z up). Priors are read the same way.
    pose_convention: optical
    # What initialpose (RViz "2D Pose Estimate": planar, z = 0, yaw only) is the pose of:
    # base_link = the robot base; the camera prior is that pose composed with
    # base_from_camera_xyz_rpy lifted by camera_height, and the message's x, y, yaw variances
    # widen crop_margin (2 sigma) until a pose is accepted. camera = read like prior_pose.
    initialpose_frame: base_link
    # Metres the camera is lifted above base_link, added to base_from_camera_xyz_rpy's z: the
    # height is what a user without a URDF knows; with a measured extrinsic put its z there
    # and set this to 0.
    camera_height: 1.0
    # Camera optical frame in base_link: x, y, z (m), roll, pitch, yaw (rad, URDF /
    # static_transform_publisher order). Default: at base_link's origin (plus camera_height),
    # looking along base +x, upright (the standard optical rotation -pi/2, 0, -pi/2).
    base_from_camera_xyz_rpy: [0.0, 0.0, 0.0, -1.5707963267948966, 0.0, -1.5707963267948966]
    # ---------------------------------------------------------------- TF (REP-105)
    # Broadcast the localization on /tf (read-only): map_frame -> odom_frame, computed through
    # the odom_frame -> base_frame transform the odometry publishes on /tf, or, with odom_frame
    # "", map_frame -> base_frame. Off by default: another localizer may own map -> odom.
    publish_tf: false
    # Parent of the broadcast transform; a pose computed in another frame (a fragment's cloud
    # frame) is carried to it through /tf_static (read-only).
    map_frame: map
    # Odometry frame; "" = broadcast map_frame -> base_frame directly (read-only).
    odom_frame: odom
    # The robot base (read-only).
    base_frame: base_link
    # Camera extrinsic T_base_from_camera (read-only): tf = base_frame -> the image's frame_id
    # from /tf_static or /tf (a URDF through robot_state_publisher); parameter =
    # base_from_camera_xyz_rpy + camera_height; auto = tf when it is known, else parameter.
    camera_extrinsic: auto
    # pose / pose_with_covariance are the pose of: camera (pose_convention applies) or base
    # (base_frame: the camera pose composed with the extrinsic, covariance carried over).
    pose_of: camera
    # Seconds added to the broadcast transform's stamp (nav2 amcl's transform_tolerance).
    transform_tolerance: 0.0
    # Seconds: a dynamic transform (odom -> base_link) older than this against the image stamp
    # is not used; the broadcast is then skipped with a diagnostic.
    max_tf_age: 1.0
    # ---------------------------------------------------------------- synchronisation
    # Max stamp spread (s) inside one image/camera_info/cloud set, [0, 10].
    sync_slop: 0.05
    # Messages kept per stream while waiting for a partner (read-only), [1, 100].
    sync_queue_size: 10
    # true: CameraInfo joins the synchronised set; false: the latest CameraInfo is used (read-only).
    sync_camera_info: true
    # Images, clouds and synchronised CameraInfo older than this (s, node clock) are
    # rejected; 0 = off.
    max_image_age: 1.0
    # Messages stamped further than this (s) ahead of the node clock are rejected: a clock
    # fault, which as the stream's order reference would hold back every later message; 0 = off.
    max_future_stamp: 0.1
    # An image still waiting for a busy inference this long (s) after its stamp is answered
    # "dropped" then, not when the next image replaces it (at 6 Hz that is 167 ms later); the
    # next image is registered instead. 0 = it waits until it is replaced (the default: at
    # 6 Hz, 0.1 answered 86 % instead of 61 % of the images within 150 ms on unseen rooms,
    # but posed 11 fewer of 240 within 10 cm).
    max_busy_wait: 0.0
    # ---------------------------------------------------------------- input limits
    # Larger images are rejected with a diagnostic.
    max_image_pixels: 16777216
    # Larger clouds/maps (height*width) are rejected with a diagnostic.
    max_cloud_points: 2000000
    # Clouds, maps and map crops with fewer finite points are rejected.
    min_cloud_points: 50
    # ---------------------------------------------------------------- acceptance
    # Fewer PnP inliers: rejected, only a diagnostic is published. 20 since 2026-12-24 (15
    # before): over 14 unseen rooms in map mode, 26 % fewer poses > 0.5 m off, no fewer
    # within 10 cm (docs/experiments.md).
    min_inliers: 20
    # Lower inlier ratio (inliers / correspondences): rejected, [0, 1].
    min_inlier_ratio: 0.0
    # Metres the camera may move between accepted poses (within jump_timeout); 0 = off.
    max_translation_jump: 1.0
    # Degrees the camera may turn between accepted poses (within jump_timeout); 0 = off.
    max_rotation_jump: 45.0
    # m/s: the camera may also move at most max_speed x (time between the poses) + jump_noise
    # between accepted poses (a wrong pose 0.1 s after a good one is refused); 0 = off. 1 m/s
    # since 2026-12-24 (map mode: half the poses > 0.5 m off gone, docs/experiments.md): a
    # hand-held camera or an indoor robot; raise it for a faster platform.
    max_speed: 1.0
    # Metres a pose estimate may be off by itself, allowed on top of max_speed x time.
    jump_noise: 0.2
    # An accepted pose older than this (s, by image stamp) no longer constrains jumps.
    jump_timeout: 2.0
    # ---------------------------------------------------------------- map mode
    # Nearest camera depth (m) kept in the prior-frustum crop.
    crop_depth_min: 0.1
    # Farthest camera depth (m) kept; must exceed crop_depth_min.
    crop_depth_max: 6.0
    # Frustum margin per side as a fraction of the image size (absorbs prior error).
    crop_margin: 0.25
    # Without a prior (or with an empty prior crop): register against map crops, best inliers win.
    global_search: true
    # When the map cannot be searched by its views (no colours and no map_paint_file, or
    # too large to index): true = search it with the network over global_crop_size crops;
    # false (the default since 2026-12-25) = no pose until a prior arrives: in 4 unseen rooms
    # the network's search put no image within 10 cm and most > 0.5 m off
    # (docs/experiments.md).
    network_search: false
    # Global search: side (m) of each cubic map crop.
    global_crop_size: 4.0
    # Global search: pitch (m) of the crop-centre grid (< crop size gives overlap).
    global_stride: 2.0
    # Global search: at most this many crops (the most populated), i.e. this many inferences.
    # Crop centres are laid over the map's occupied cells only, so the cost is bounded by this
    # whatever the map's extent (a stray far point adds one candidate, not a grid).
    global_max_crops: 50
    # Global search of a map with colours (and the view step on): the map is rendered at
    # candidate viewpoints over its free space once per map and camera (on a worker thread;
    # images meanwhile are rejected with "indexing the map's views"), and the image is
    # registered at the views that look most like it (a2si_core/view_search.py). false = the
    # network's crop search above, which is what a colourless map gets.
    view_search: true
    # The map frame's up axis: viewpoints turn around it, the camera upright (REP 103: z up).
    map_up: [0.0, 0.0, 1.0]
    # At most this many viewpoints (each a rendering once, ~0.2 s on this CPU, ~270 KB).
    view_search_max_views: 1000
    # Folder for view indices kept between runs (keyed by map content, camera, settings;
    # ~270 MB for a kitchen); default = $XDG_CACHE_HOME/a2si/view_index, else
    # ~/.cache/a2si/view_index; "" = rebuilt each run.
    view_index_cache: "default"
    # After an index is saved there, the least recently used are removed until the folder's
    # indices take at most this many MB (0 = no limit).
    view_index_cache_mb: 2000.0
    # ---------------------------------------------------------------- tracking (map mode)
    # Consecutive images without an accepted pose while TRACKING before the node is LOST;
    # ~/relocalize (std_srvs/Trigger) forces the global search (SEARCHING) at once.
    max_rejections: 5
    # LOST: this many images are registered around the last accepted poses (in turn; the
    # newest, then ones >= 0.5 s older) before the node runs the global search by itself
    # (SEARCHING). 0 = search at once. With global_search off the recovery goes on.
    recovery_frames: 10
    # Smoothing of the published poses (a2si_core/pose_filter.py, an alpha-beta filter on
    # SE(3)): the noise (m) of one registered position; 0 = publish each pose as registered.
    # The tracker uses the registered poses either way.
    smoothing_position_sigma: 0.0
    # The camera's acceleration (m/s^2, one sigma) the smoothing allows for: larger follows
    # turns and stops sooner and smooths less.
    smoothing_acceleration_sigma: 2.0
    # The first registration after an external prior (prior_pose, initialpose) must lie
    # within the jump limits (max_speed, jump_noise, ...) of that prior, widened by an
    # initialpose's covariance at 2 sigma; false = a prior resets the jump check.
    prior_gate: true
    # After an accepted pose, follow its map points into the next images by optical flow
    # (a2si_core/flow_tracking.py: ~10 ms an image instead of ~0.5 s); the network registers
    # an image only when the flow gives no pose (the first, or its tracks lost).
    flow_tracking: true
    # After the node was busy with one image for more than 0.25 s (a registration: the
    # first, a search, a recovery; or catching up through many images before it), the flow
    # follows up to this many of the images dropped meanwhile (evenly spread; their poses:
    # publish_caught_up), so the next image is tracked from where the camera is. On 16 live
    # runs of unseen rooms at 10 Hz, 10 posed 568 instead of 421 of 800 images within 10 cm,
    # and none > 0.5 m off instead of 7 (docs/experiments.md, 2026-12-25 tenth session). On
    # 24 live runs of 12 more rooms from rough starts, whose first registrations took up to
    # 3 s (~30 images dropped), 30 posed 1,061 instead of 968 of 1,200 images within 10 cm
    # and 33 instead of 67 > 0.5 m off: 10 kept them 0.3 s apart, too far for the flow
    # (fourteenth session). 0 = off.
    catch_up_images: 30
    # With catch_up_images, also publish the pose of each dropped image the flow follows,
    # stamped with that image and before the newest image's pose (stamps stay in order). It
    # comes late (0.1-1 s after the image, which got its "dropped" answer at once). On 16
    # live runs of unseen rooms at 10 Hz: 695 instead of 578 of 800 images within 10 cm,
    # none > 0.5 m off (docs/experiments.md, 2026-12-25 tenth session). false = no late poses.
    publish_caught_up: true
    # Optical flow: one image in this many is also registered by the network; the flow keeps
    # the error of the registration that anchored it, and the registrations that agree with
    # each other correct it (one alone never moves the pose). 0 = never.
    flow_check_interval: 10
    # When the image after an initial pose (prior_pose_topic, /initialpose) gets no
    # registration, accept that pose as its own and follow it by optical flow (on a map
    # without colours with paint_map, it is the pose at once and paints the map): for a map
    # without colours and an exact start (a robot at its dock). A wrong initial pose is then
    # followed as given.
    trust_initial_pose: false
    # Optical flow: start each track where the motion model's predicted pose moves it, not
    # where it was (images far apart, as after a slow registration: on eight unseen rooms at
    # 6 Hz, 162 instead of 153 of 240 images within 10 cm).
    flow_predict: true
    # Check registrations whose cameras lie within this many metres of each other agree ...
    flow_correction_radius: 0.2
    # ... and the correction needs this many that agree (the anchor counts as one).
    flow_correction_support: 2
    # Maps with colours: refine each registration, and one optical-flow pose in
    # map_alignment_interval, by aligning the image to the map rendered at the pose
    # (a2si_core/map_alignment.py, 40-100 ms); a flow pose's alignment runs on the worker
    # thread and its correction replaces the flow anchor's; an aligned registration's
    # inliers count for min_inliers; with no pose from the network (or one the gate refuses),
    # the prediction aligned; a recovery or search result must align to be accepted.
    map_alignment: true
    # A map without colours (a lidar's), with trust_initial_pose: the initial pose is the
    # first image's pose and paints the map points that image sees with its colours; later
    # accepted poses paint the points not yet painted (a point keeps its first colour);
    # map_alignment aligns the optical flow's poses to them, and a network pose they do not
    # confirm is refused (a2si_core/map_paint.py). On 8 unseen rooms from starts exact or
    # 2 cm / 0.5 deg off: 711 instead of 396 of 800 images within 10 cm, none > 0.5 m off
    # instead of 55 (docs/experiments.md). The poses are as good as the start: a start a
    # few degrees off stays off.
    paint_map: true
    # One optical-flow pose in this many is aligned; 0 = only the network's registrations.
    map_alignment_interval: 10
    # Maps with colours: until a pose is accepted after an initial pose, a network
    # registration around it that the alignment to the map's colours does not confirm is
    # refused (as a recovery's or a search's is), and the map is searched by its views at
    # once. From RViz's rough start (0.5 m / 15 deg), the default took a look-alike 0.6-1.8 m
    # off as its first pose and followed it in 1 of 32 runs on 16 unseen rooms (4 of 32
    # rooms before the view step's rendering was widened by the start's covariance); with
    # it, none did offline (40 rooms). Live on four rooms it put 8 images > 0.5 m off (the
    # default then 43). Off by default: two rules asked for more evidence
    # (docs/experiments.md, 2026-12-25 thirteenth and fourteenth sessions).
    confirm_initial_pose: false
    # Maps with colours, map_alignment: the image after an initial pose (prior_pose_topic,
    # /initialpose) is first aligned to the map rendered at that pose. When the alignment
    # moves it less than 0.15 m and 5 deg (a third of RViz's 0.5 m / 15 deg), the aligned
    # pose is the image's at once: 0.1-0.3 s instead of a 0.5-1.2 s registration, during
    # which a camera drops images (on 8 unseen rooms from the true start, the first pose
    # 1,013 ms sooner, the same poses; docs/experiments.md, 2026-12-25 thirteenth session).
    # Else the image is registered around the pose, as when false.
    align_initial_pose: true
    # RANSAC iterations when the matches agree with the pose the motion model predicts (the
    # prediction then seeds PnP); otherwise full RANSAC (pnp_iterations). 0 = always full RANSAC.
    pnp_seeded_iterations: 100
    # What a predicted pose the matches do not agree with is used for: seed = nothing (full
    # RANSAC and the model's second hypothesis, as without a prediction); hypothesis = it
    # competes with PnP's pose, the one the image features agree with best kept; direct =
    # guided re-matching starts from it without PnP, kept when the matches agree with the
    # refined pose (else as seed). docs/experiments.md, 2026-12-24.
    prior_use: seed
    # ---------------------------------------------------------------- PnP (read-only)
    # RANSAC reprojection threshold in network-input pixels; 0 = the model config's.
    pnp_reprojection_error: 0.0
    # RANSAC iterations; 0 = the model config's.
    pnp_iterations: 0
    # RANSAC confidence; 0 = the model config's.
    pnp_confidence: 0.0
    # Guided re-matching after PnP (a2si_core/guided.py): on, off, or model (the checkpoint's).
    pnp_guided: model
    # A second pose hypothesis from fine matches over the whole image, the one the image
    # features agree with best kept (a2si_core/verification.py): on, off, or model.
    pnp_global_hypothesis: model
    # Clouds and maps with colours: the view step (a2si_core/view_matching.py): the cloud
    # rendered from its own frame (map mode: the crop at the prior), then from the network's
    # pose, matched to the image by pretrained ALIKED keypoints, PnP over the rendering's
    # depths; tried before the network, which runs only when it fails. model = the
    # checkpoint's setting (on in the shipped one); on / off force it.
    view_matching: model
    # ---------------------------------------------------------------- point colour (read-only)
    # Pass the rgb/rgba field of clouds and the map to the model; models trained with colour
    # use it, colourless models ignore it. false: the colour field is not even read.
    use_cloud_color: true
    # ---------------------------------------------------------------- outputs
    # Floor (px) of the reprojection noise in the pose covariance (no over-confident poses).
    covariance_min_pixel_sigma: 1.0
    # Publish the match visualisation image.
    publish_match_image: false
    # Seconds between publications of the painted map (painted_map_topic), each only when
    # more was painted since the last; 0 = never published (read-only).
    painted_map_period: 5.0
    # Seconds between periodic /diagnostics (events are reported at once too; read-only).
    diagnostics_period: 1.0
    # Terminal: at most one WARN/ERROR line per this many seconds for each kind of bad input
    # and each rejection reason (the next says how many were held back); 0 = every one.
    log_throttle: 5.0
    # Terminal: one INFO status line (rates, registered/rejected/bad-input counts, drops) per
    # this many seconds; 0 = none (read-only).
    status_log_period: 5.0
