# Calibration of the default simulated camera (the simulator, sim/, renders through exactly this
# model, so it is the ground truth: rms_px 0). 640x480, about 70 deg horizontal field of view
# (fx = 320 / tan(35 deg)), barrel distortion in OpenCV order k1 k2 p1 p2 k3.
image_size_wh: [640, 480]
camera_matrix:
  - [457.0, 0.0, 319.5]
  - [0.0, 457.0, 239.5]
  - [0.0, 0.0, 1.0]
dist_coeffs: [-0.25, 0.07, 0.0008, -0.0005, -0.008]
rms_px: 0.0
