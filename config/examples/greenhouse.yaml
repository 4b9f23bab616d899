# Make greenhouse_camera.yaml next to this file: edge calibrate intrinsics --images 'calib/*.jpg' --square 0.025 --out greenhouse_camera.yaml
# (until then camera.intrinsics is example-calibration/greenhouse_camera.yaml: an EXAMPLE lens, not your camera).
#
# A greenhouse harvesting robot with one (mono) camera on the arm, looking to the right at the
# plant row, ranging ripe tomatoes by their known size. The arm controller is an Arduino-class
# board that reads the text protocol (docs/protocol.md) over USB serial.
#
# Before use: calibrate the camera (above), set camera.intrinsics: greenhouse_camera.yaml,
# measure the mount pose, and check with `edge check-config greenhouse.yaml`.

source:
  url: /dev/video0
  width: 1280
  height: 720
  fps: 30
  fourcc: MJPG

camera:
  intrinsics: example-calibration/greenhouse_camera.yaml   # EXAMPLE: yours is greenhouse_camera.yaml (relative to this file)
  mount:
    x_m: 0.20        # on the arm's base, 20 cm ahead of the robot origin
    y_m: -0.15       # 15 cm to the right of the centre line
    z_m: 0.90
    pitch_deg: 5.0   # slightly down
    yaw_deg: -90.0   # looking right, at the row

detector:
  model: null       # the bundled model (tomatoes, labels, boxes); a model trained on your tomatoes:
  #   model: models/tomato_yolo11n.onnx   (relative to this file)
  #   names: [tomato]                     (its class names, when the file does not carry them)
  confidence: 0.35
  iou: 0.5
  max_detections: 50
  threads: 2

ranging:
  tomato:
    method: known_size
    shape: sphere
    width_m: 0.065   # the variety's typical diameter; measure a few fruits and take the median
    sigma_px: 1.5    # leaves cut into the outline: allow a looser box edge

link:
  url: /dev/ttyUSB0
  baudrate: 57600
  protocol: text
  heartbeat_hz: 1
  max_targets: 4

log:
  level: INFO
