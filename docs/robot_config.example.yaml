# cropnav agent --driver ros2 --robot-config docs/robot_config.example.yaml
#
# A robot whose own ROS 2 stack (on rmw_zenoh) publishes its camera, IMU and
# odometry and takes drive commands. Topic names are as the robot's stack
# publishes them (relative names are under `namespace`). Each topic entry is
# either the topic name (its usual type) or {topic: ..., type: ...}.
# docs/ROS2.md explains every key.

name: rover                 # the driver's name in the status and the logs
namespace: /                # the driver node's namespace (/cropnav_driver)
# domain: 0                 # ROS domain id (--ros-domain-id wins; default $ROS_DOMAIN_ID, else 0)
# connect: [tcp/127.0.0.1:7447]   # the rmw_zenohd router (--ros2-connect wins)

camera:
  color:
    topic: /camera/color/image_raw/compressed
    type: sensor_msgs/msg/CompressedImage     # or sensor_msgs/msg/Image (rgb8, bgr8, rgba8, bgra8, mono8)
  depth: /camera/aligned_depth_to_color/image_raw   # sensor_msgs/Image, 16UC1 (mm) or 32FC1 (m); optional
  info: /camera/color/camera_info             # sensor_msgs/CameraInfo; its frame_id places the camera
  intrinsics: k                               # k, or p for a rectified image (distortion is not applied)
  sync_slop: 0.05                             # s: a depth image pairs with the colour image this close in stamp

imu: /imu/data                                # sensor_msgs/Imu, rotated into base_link by its frame
odom: /odom                                   # nav_msgs/Odometry: odom -> base_link (or a child placed by tf)
tf_static: /tf_static                         # tf2_msgs/TFMessage, latched; null: the config's transforms only

frames:
  base: base_link
  odom: odom

# Transforms the robot does not publish on /tf_static (those it does win).
# rpy in radians (roll, pitch, yaw) or quaternion [x, y, z, w]; optical: true
# turns a body-frame mount (x forward) into the camera's optical frame (z forward).
static_transforms:
  - {parent: base_link, child: camera_color_optical_frame, xyz: [0.2, 0.0, 0.45], rpy: [0.0, 0.2, 0.0], optical: true}
  # - {parent: base_link, child: imu_link, xyz: [0.0, 0.0, 0.1], quaternion: [0.0, 0.0, 0.0, 1.0]}

command:
  topic: /drive
  type: ackermann_msgs/msg/AckermannDriveStamped   # or geometry_msgs/msg/Twist (or TwistStamped)
wheelbase: 0.5              # m: the Twist mapping, angular.z = speed * tan(steering) / wheelbase

limits:                     # the agent clamps and slew-limits its commands to these
  max_speed: 1.5            # m/s
  min_speed: -0.5           # m/s (0: no reverse)
  max_steering: 0.4         # rad
  max_accel: 1.5            # m/s^2
  max_steering_rate: 1.5    # rad/s

stamps: header              # header: the messages' stamps (clocks in sync); arrival: when they arrived
startup_timeout: 10         # s to wait for the CameraInfo and the camera's transform
