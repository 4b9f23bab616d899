# EXAMPLE calibration, not your camera: a nominal lens (about 70 deg across, no distortion) at
# 640x480, so that warehouse_agv.yaml runs and checks as shipped. Ranges made with it are off by
# as much as your lens differs from it. Replace it with your camera's own calibration:
#   edge calibrate intrinsics --images 'calib/*.jpg' --board 9x6 --square 0.025 --out agv_camera.yaml
# and set camera.intrinsics: agv_camera.yaml in warehouse_agv.yaml (docs/calibration.md).
example: true
image_size_wh: [640, 480]
camera_matrix:
  - [457.0, 0.0, 319.5]
  - [0.0, 457.0, 239.5]
  - [0.0, 0.0, 1.0]
dist_coeffs: [0.0, 0.0, 0.0, 0.0, 0.0]
