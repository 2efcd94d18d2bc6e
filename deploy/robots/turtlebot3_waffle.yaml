# ROBOTIS TurtleBot3 Waffle and Waffle Pi (same drive geometry): a differential-drive robot.
# Sources: ROBOTIS-GIT/turtlebot3 on GitHub, turtlebot3_bringup/param/waffle.yaml and waffle_pi.yaml
# (wheels: separation 0.287, radius 0.033), turtlebot3_description/urdf/turtlebot3_waffle.urdf
# (joints wheel_left_joint / wheel_right_joint, imu_joint rpy 0 0 0) and turtlebot3_teleop
# (WAFFLE_MAX_LIN_VEL 0.26 m/s, WAFFLE_MAX_ANG_VEL 1.82 rad/s).
name: turtlebot3_waffle
wheel_radius: 0.033                 # m
track: 0.287                        # m, wheel separation
wheel_separation_multiplier: 1.0
wheel_radius_multiplier: 1.0
imu_mount: {rpy_deg: [0, 0, 0]}
wheel_joints:
  left: [wheel_left_joint]
  right: [wheel_right_joint]
limits: {v_max: 0.26, w_max: 1.82}
