# EXAMPLE calibration, not your camera: a nominal lens (about 70 deg across, no distortion) at
# 1280x720, so that greenhouse.yaml runs and checks as shipped. Ranges made with it are off by
# as much as your lens differs from it. Replace it with your camera's own calibration:
#   edge calibrate intrinsics --images 'calib/*.jpg' --board 9x6 --square 0.025 --out greenhouse_camera.yaml
# and set camera.intrinsics: greenhouse_camera.yaml in greenhouse.yaml (docs/calibration.md).
example: true
image_size_wh: [1280, 720]
camera_matrix:
  - [914.0, 0.0, 639.5]
  - [0.0, 914.0, 359.5]
  - [0.0, 0.0, 1.0]
dist_coeffs: [0.0, 0.0, 0.0, 0.0, 0.0]
