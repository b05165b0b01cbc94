# The agent's state, published at 2 Hz.
std_msgs/Header header
string robot
# idle, teleop, collect, navigate or estop.
string mode
# Forward speed from odometry, m/s.
float32 speed
# base_link in odom (from VIO).
geometry_msgs/Pose pose
# The command last sent to the driver.
ackermann_msgs/AckermannDrive last_command
# Active faults, e.g. stale_camera, deadman, termination:stuck.
string[] faults
bool recording
# Path of the episode being recorded, empty when not recording.
string episode
# Commands rejected as malformed, non-finite or stale since start.
uint32 rejected_commands
# Client holding teleop control, empty when none.
string controller
# The navigation goal in odom, valid when has_goal.
bool has_goal
geometry_msgs/Point goal
# Bumpiness over the last second, m^2/s^4.
float32 bumpiness
# Last plan's latency, s (0 when not navigating).
float32 plan_latency
uint32 world_seed
# Episodes recorded by this agent since start.
uint32 episodes
# Health, counted by the agent over the last 2 s of its clock (wall time live):
# camera frames, IMU samples and control ticks per second delivered.
# Logs recorded before these fields existed read 0.
float32 camera_hz
float32 imu_hz
float32 tick_hz
# Navigate: seconds since the observation of the plan in force (or since there
# has been none); 0 outside navigate. The car stops when it exceeds the limit.
float32 plan_age
