# odomlearn topic map: which topic of a bag is which sensor (docs/bags.md).
# Use with:  odomlearn import BAG --topic-map this.yaml -o fused.mcap
#            odomlearn bridge --source bag BAG --topic-map this.yaml
# `odomlearn import BAG --propose` writes one of these for your bag. TOML works too (same keys).
# These values are those of a Clearpath Jackal with a RealSense T265 (and of the example bag from
# `odomlearn import --make-example-bag`).

imu:
  topic: /imu/data                # sensor_msgs/msg/Imu (specific force, gravity reads +9.81 on "up")
  # Orientation of the IMU in base_link, i.e. the static tf base_link -> imu_link (the URDF joint's
  # rpy): v_base = R v_imu. One of:
  #   rpy_deg: [roll, pitch, yaw]   degrees, R = Rz(yaw) Ry(pitch) Rx(roll)
  #   rpy: [roll, pitch, yaw]       radians
  #   quaternion: [x, y, z, w]
  rotation: {rpy_deg: [180, 0, 90]}   # mounted upside down and turned 90° (the example bag)
  # (without rotation: the robot description's imu_mount)
  # accel_scale: 1.0              # × linear_acceleration: 9.80665 for an IMU in g, -1 for a driver that
  #                               # reports acceleration (-9.81 on up at rest) instead of specific force
  # gyro_scale: 1.0               # × angular_velocity: 0.0174533 for a gyro that reports deg/s
  # time_offset_s: 0.0            # added to the IMU's header stamps (odomlearn calibrate measures it)

wheels:
  topic: /joint_states            # sensor_msgs/msg/JointState, or nav_msgs/msg/Odometry (type: odometry)
  type: joint_state
  field: velocity                 # velocity, or position: the positions differentiated on the message stamps
                                  # (a velocity field that is not rad/s, or empty; an odometry twist in the
                                  # wrong frame: then its pose increments)
  radius: 0.098                   # m, nominal wheel radius: ground speed = joint velocity × radius
  # Two or four wheels; velocities are averaged per side. sign -1 for a joint that turns backwards
  # when the robot drives forward (a mirrored motor).
  joints:
    - {name: front_left_wheel_joint, side: left, sign: 1}
    - {name: rear_left_wheel_joint, side: left, sign: 1}
    - {name: front_right_wheel_joint, side: right, sign: -1}
    - {name: rear_right_wheel_joint, side: right, sign: -1}
  # With type: odometry the twist (v, ω) gives v_l,r = v ∓ ω·track/2, using the effective track of
  # the controller that published it (Jackal: wheel_separation_multiplier 1.5 × 0.37559 m):
  # track: 0.563385
  # mirror: false                 # type odometry: true for a left-handed odometry frame (y and yaw negated:
  #                               # its pose and twist are mirrored back before anything else)
  # twist_frame: child            # type odometry: parent when the twist's linear part is in the odom frame
  #                               # (then v = vx·cos ψ + vy·sin ψ, ψ the pose's own yaw)

labels:                           # optional: inference runs without, training and metrics need labels
  topic: /vio/pose                # nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped or PoseWithCovarianceStamped
  extrinsic: [0.15, 0.0, 0.0]     # pose of the label sensor in base_link: x [m], y [m], yaw [deg]
  # scale: 1.0                    # the label's length unit against metres (positions are divided by it)
  # time_offset_s: 0.0            # added to the label header stamps
  # rotation: {rpy_deg: [-90, 0, -90]}  # the label sensor's frame in base_link when its poses are not
  #                               # REP-103 (here a camera optical frame): its 3D motion is then turned
  #                               # into base_link's (extrinsic yaw must be 0 with it)
  # mirror: false                 # true for label poses in a left-handed frame (y and yaw negated):
  #                               # mirrored back first, then scale, extrinsic and rotation apply
  # gnss:                         # sensor_msgs/msg/NavSatFix labels (recordings only; extrinsic = the
  #   half_window_s: 1.0          # antenna's x, y): heading = the chord between the fixes this far
  #   min_chord_m: null           # before and after each fix; no label for a shorter chord than this
  #   max_heading_sigma_rad: 0.05 # (null: the one whose heading error is this for the fixes' covariance)

fusion:
  label_gap_s: 0.2                # labels further apart than this are invalid in between (never bridged)
  wheel_gap_s: 0.2                # wheel messages further apart than this: the samples in between are skipped
  imu_gap_s: 0.1                  # IMU messages further apart than this: skipped (closer ones are interpolated)

stamps: header                    # header stamps (sensor time); "receive" for drivers that leave them empty
