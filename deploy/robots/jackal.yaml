# Clearpath Jackal: the robot of the paper. One description for every consumer (the model's prior,
# wheel odometry, the EKF, bag import, the simulator's nominal calibration): common/odometry/robot.py.
# Sources: jackal/jackal on GitHub, jackal_description/urdf/jackal.urdf.xacro (wheel radius, track,
# wheelbase, joint names, IMU joint) and jackal_control/config/control.yaml (diff-drive controller:
# wheel_separation_multiplier, limits).
name: jackal
wheel_radius: 0.098                 # m, URDF wheel radius (what the encoders are scaled with)
track: 0.37559                      # m, left–right wheel distance (URDF)
wheelbase: 0.262                    # m, front–rear wheel distance (URDF)
# Stock calibration of the diff-drive controller: the effective track for yaw is
# wheel_separation_multiplier × track (Clearpath's correction for skid-steer turning).
wheel_separation_multiplier: 1.5
wheel_radius_multiplier: 1.0
imu_mount: {rpy_deg: [0, 0, 0]}     # IMU frame in base_link (imu_link is aligned with base_link)
wheel_joints:
  left: [front_left_wheel_joint, rear_left_wheel_joint]
  right: [front_right_wheel_joint, rear_right_wheel_joint]
limits: {v_max: 2.0, w_max: 4.0}    # m/s, rad/s (controller limits; the paper drives ≤ 0.4 m/s, 1 rad/s)
ekf: jackal.ekf.json                # EKF baseline noise, written by `odomlearn tune-ekf` (relative to this file)
