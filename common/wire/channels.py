"""The fused sample layout that the model, the simulator, the bridge and the codec agree on."""

RATE_HZ = 25.0
DT = 1.0 / RATE_HZ  # 40 ms between fused samples (the paper's δt)

# Order of the C = 8 model input channels (paper eq. 2), REP-103 base frame (x forward, y left, z up);
# units m/s (wheels), m/s² (accelerometer), rad/s (gyro).
CHANNELS = ("v_l", "v_r", "ax", "ay", "az", "wx", "wy", "wz")
N_CHANNELS = len(CHANNELS)
