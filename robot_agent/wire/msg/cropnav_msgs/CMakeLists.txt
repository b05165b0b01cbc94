# The cropnav_msgs interface package: `colcon build` in a ROS 2 workspace that
# holds this folder (ackermann_msgs from the distribution: ros-<distro>-ackermann-msgs).
cmake_minimum_required(VERSION 3.8)
project(cropnav_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(ackermann_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/AgentStatus.msg"
  "msg/Control.msg"
  "msg/Identify.msg"
  "msg/Plan.msg"
  "msg/Recording.msg"
  "msg/Reply.msg"
  "msg/Reset.msg"
  "msg/SetMode.msg"
  "msg/TeleopCommand.msg"
  "srv/Goal.srv"
  "srv/Recording.srv"
  "srv/Reset.srv"
  "srv/SetMode.srv"
  DEPENDENCIES std_msgs geometry_msgs ackermann_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
