# anomalynav ingest config for an ANYmal-like legged robot (ROS1 or ROS2 bag).
#
#   anomalynav ingest run.bag --config examples/topics_anymal.yaml --out sorties/run
#
# Poses come from TF (the state estimator's odom -> base and the static camera mount);
# footholds from the foot frames in TF at each touchdown, found from contact-force topics.
# Topic and frame names follow ANYmal's conventions; check yours with
# `rosbag info run.bag` (ROS1) or `ros2 bag info run` and adapt.

# Colour image: sensor_msgs/Image (rgb8, bgr8, mono8) or CompressedImage (jpeg, png).
colour:
  topic: /depth_camera_front/color/image_raw

# Depth *aligned to the colour image* (same size and intrinsics): sensor_msgs/Image 16UC1
# (millimetres, 0 = no return) or 32FC1 (metres, NaN = no return), or the
# compressedDepth variant (CompressedImage "16UC1; compressedDepth png").
depth:
  topic: /depth_camera_front/aligned_depth_to_color/image_raw
  scale: 0.001          # metres per 16UC1 unit (RealSense: 0.001 = mm)
  max_range: 8.0        # metres; farther depth is dropped as invalid (omit to keep all)

# The colour camera's calibration (K is used; images must be rectified).
camera_info:
  topic: /depth_camera_front/color/camera_info

# The gravity-aligned odometry frame (z up): poses and footholds are expressed in it.
odom_frame: odom
# The colour camera's optical frame (x right, y down, z forward). Default: the
# frame_id of the CameraInfo messages.
camera_frame: depth_camera_front_color_optical_frame

# Colour and depth messages are paired by header stamp within this many seconds;
# unpaired ones are counted in the summary, never mixed.
pair_tolerance: 0.005

# Where TF lives (these are the defaults).
tf_topics: [/tf]
tf_static_topics: [/tf_static]

poses:
  source: tf            # chain odom -> ... -> camera_frame, interpolated at each image stamp
  max_gap: 0.1          # seconds; a frame whose TF samples are further apart is skipped

footholds:
  source: contacts      # foot frames in TF + one contact topic per foot
  frames:               # foot name (as written to footholds.csv) -> TF frame of the foot
    LF: LF_FOOT
    RF: RF_FOOT
    LH: LH_FOOT
    RH: RH_FOOT
  contacts:             # foot name -> contact topic: std_msgs/Bool (true = contact), or
    LF: /state_estimator/contact_force_lf_foot   # geometry_msgs/WrenchStamped or
    RF: /state_estimator/contact_force_rf_foot   # std_msgs/Float32/Float64 compared with
    LH: /state_estimator/contact_force_lh_foot   # force_threshold
    RH: /state_estimator/contact_force_rh_foot
  force_threshold: 40.0 # newtons; |force| above it = foot in contact (not used for Bool)
  foot_radius: 0.03     # metres: the *_FOOT frames sit at the centre of the foot sphere;
                        # the foothold is this far below it (0 if your frame is at the sole)

# Free-form description copied into sortie.json.
robot:
  name: ANYmal-like quadruped
  camera: front RealSense D435
