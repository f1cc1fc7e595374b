"""ros2-bridge: teleassist over ROS 2 (rmw_zenoh), without a ROS installation."""
