# anomalynav ingest config for a generic Intel RealSense rig (realsense2_camera driver)
# on any robot with an odometry topic (ROS1 or ROS2 bag, or MCAP).
#
#   anomalynav ingest walk.mcap --config examples/topics_realsense.yaml --out sorties/walk
#
# Record with `align_depth` enabled so that the aligned depth topic exists. Poses come from
# the odometry topic plus the fixed camera mount below; footholds from a PointStamped topic
# (e.g. published by your controller at each touchdown).

colour:
  topic: /camera/color/image_raw          # rgb8 from realsense2_camera
depth:
  topic: /camera/aligned_depth_to_color/image_raw   # 16UC1, millimetres, 0 = no return
camera_info:
  topic: /camera/color/camera_info

odom_frame: odom                          # the Odometry messages' header.frame_id
camera_frame: camera_color_optical_frame
pair_tolerance: 0.005                     # seconds

poses:
  source: topic
  topic: /odom            # nav_msgs/Odometry (or PoseStamped / PoseWithCovarianceStamped):
                          # the body (child_frame_id) pose in odom_frame
  max_gap: 0.1            # seconds between odometry messages around an image stamp
  # The camera on the body: translation (m) and rotation of the camera *link*
  # (x forward, y left, z up) in the body frame; `optical: true` adds the fixed
  # link -> optical-frame rotation. Give `quaternion: [x, y, z, w]` instead of `rpy_deg`
  # if you have one. Omit `extrinsic` to read body -> camera_frame from /tf_static.
  extrinsic:
    translation: [0.30, 0.0, 0.45]
    rpy_deg: [0.0, 20.0, 0.0]             # roll, pitch (positive = looking down), yaw
    optical: true

footholds:
  source: points          # geometry_msgs/PointStamped, one message per touchdown
  topics:
    foot: /footholds      # foot name -> topic (list one topic per foot if you have them)
  # Points in another frame than odom_frame are transformed with TF at their stamp.

robot:
  name: RealSense rig
