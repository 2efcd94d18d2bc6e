"""ROS 2 at the edges: nav_msgs/sensor_msgs as CDR (rosbags), without ROS installed."""
