# Clearpath Husky A200: a skid-steer robot like the Jackal, larger (common/odometry/robot.py).
# Sources: husky/husky on GitHub, husky_description/urdf/husky_macro.urdf.xacro (wheel_radius 0.1651,
# track 0.5708, wheelbase 0.5120, joint names, imu_joint rpy 0 0 0 by default, hardware max_speed
# 1.0 m/s) and husky_control/config/control.yaml (diff-drive controller: wheel_separation_multiplier
# 1.875, wheel_radius_multiplier 1.0, angular max_velocity 2.0 rad/s).
name: husky
wheel_radius: 0.1651                # m, URDF wheel radius (13 in tyres)
track: 0.5708                       # m, left–right wheel distance (URDF)
wheelbase: 0.512                    # m, front–rear wheel distance (URDF)
# Stock calibration of the diff-drive controller: effective track for yaw = 1.875 × track
# (Clearpath's skid-steer correction on their reference ground).
wheel_separation_multiplier: 1.875
wheel_radius_multiplier: 1.0
imu_mount: {rpy_deg: [0, 0, 0]}     # CPR_IMU_RPY default: imu_link aligned with base_link
wheel_joints:
  left: [front_left_wheel_joint, rear_left_wheel_joint]
  right: [front_right_wheel_joint, rear_right_wheel_joint]
limits: {v_max: 1.0, w_max: 2.0}    # m/s (hardware max_speed), rad/s (controller)
