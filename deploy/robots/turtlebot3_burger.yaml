# ROBOTIS TurtleBot3 Burger: a differential-drive robot (two wheels, a caster; no skid-steer slip).
# Sources: ROBOTIS-GIT/turtlebot3 on GitHub, turtlebot3_bringup/param/burger.yaml (wheels:
# separation 0.160, radius 0.033), turtlebot3_description/urdf/turtlebot3_burger.urdf (joints
# wheel_left_joint / wheel_right_joint, imu_joint rpy 0 0 0) and turtlebot3_teleop
# (BURGER_MAX_LIN_VEL 0.22 m/s, BURGER_MAX_ANG_VEL 2.84 rad/s).
name: turtlebot3_burger
wheel_radius: 0.033                 # m
track: 0.160                        # m, wheel separation
wheel_separation_multiplier: 1.0    # a differential drive: the geometric track is the effective one
wheel_radius_multiplier: 1.0
imu_mount: {rpy_deg: [0, 0, 0]}     # imu_link aligned with base_footprint
wheel_joints:
  left: [wheel_left_joint]
  right: [wheel_right_joint]
limits: {v_max: 0.22, w_max: 2.84}
