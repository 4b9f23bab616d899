# Make stereo_camera.yaml next to this file: edge calibrate stereo --left 'calib/left*.jpg' --right 'calib/right*.jpg' --board 9x6 --square 0.025 --out stereo_camera.yaml
# (until then camera.intrinsics and camera.stereo.calibration are both
# example-calibration/stereo_camera.yaml: an EXAMPLE rig, not yours).
#
# A greenhouse harvesting robot with a side-by-side stereo USB camera (two 640x480 views in one
# 1280x480 frame) on the arm, looking to the right at the plant row. Tomatoes are ranged from the
# disparity inside their boxes (docs/ranging.md, stereo), with their known size as a second
# method: fused where both agree, the known size alone where the disparity is unusable (a leaf
# in front, too little texture). The arm controller reads the text protocol over USB serial.
#
# Before use: calibrate the rig (above; docs/calibration.md): print a 9x6 chessboard, photograph
# it 15-25 times at different positions and angles with any capture tool, and save the left and
# right halves of each side-by-side frame as calib/leftNN.jpg and calib/rightNN.jpg. Then set
# both camera.intrinsics and camera.stereo.calibration to stereo_camera.yaml (relative paths
# resolve against this file's folder: a copy of this file elsewhere needs its paths set too),
# measure the mount pose, and check with `edge check-config greenhouse_stereo.yaml`.

source:
  url: /dev/video0?sbs=1   # one device, left view in the left half of each frame
  width: 640               # of ONE view
  height: 480
  fps: 30
  fourcc: MJPG

camera:
  intrinsics: example-calibration/stereo_camera.yaml   # the left camera (the stereo calibration holds it)
  stereo:
    calibration: example-calibration/stereo_camera.yaml   # EXAMPLE: yours is stereo_camera.yaml
    rectified: false       # rectified once at start from the calibration
    max_disparity_px: 128  # nearest range f·B/d: 533 px x 0.083 m / 128 = 0.35 m
  mount:
    x_m: 0.20
    y_m: -0.15
    z_m: 0.90
    pitch_deg: 5.0
    yaw_deg: -90.0          # looking right, at the row

detector:
  model: null
  confidence: 0.35
  iou: 0.5
  max_detections: 50
  threads: 2

ranging:
  tomato:
    method: [stereo, known_size]
    shape: sphere
    width_m: 0.065
    size_sigma_rel: 0.10   # produce varies: about 10 % in diameter
    sigma_px: 1.5

link:
  url: /dev/ttyUSB0
  baudrate: 57600
  protocol: text
  heartbeat_hz: 1
  max_targets: 4

log:
  level: INFO
