# The ackermann_msgs definition (ROS 2), registered here because rosbags'
# typestores do not ship it.
float32 steering_angle
float32 steering_angle_velocity
float32 speed
float32 acceleration
float32 jerk
