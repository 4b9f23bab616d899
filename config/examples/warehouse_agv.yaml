# Make agv_camera.yaml next to this file: edge calibrate intrinsics --images 'calib/*.jpg' --square 0.025 --out agv_camera.yaml
# (until then camera.intrinsics is example-calibration/agv_camera.yaml: an EXAMPLE lens, not your camera).
#
# A warehouse AGV with a forward camera on /dev/video0 and its motor controller (an MCU that
# decodes the binary protocol, see mcu/) on /dev/ttyACM0. Boxes standing on the floor are ranged
# from their floor contact point (ground_plane); shelf labels of a known size by their size.
#
# Before use: calibrate the camera (above), set camera.intrinsics: agv_camera.yaml, measure the
# mount pose (height and pitch matter most for ground_plane), and check with
# `edge check-config warehouse_agv.yaml`.

source:
  url: /dev/video0
  width: 640
  height: 480
  fps: 30
  fourcc: MJPG

camera:
  intrinsics: example-calibration/agv_camera.yaml  # EXAMPLE: yours is agv_camera.yaml (relative to this file)
  mount:
    x_m: 0.35        # at the front bumper, 35 cm ahead of the robot origin
    y_m: 0.0
    z_m: 0.45        # lens height above the floor: measure it to the millimetre
    pitch_deg: 12.0  # tilted down so the floor from 0.8 m on is in view
    roll_deg: 0.0
    yaw_deg: 0.0

detector:
  model: null        # the bundled model (boxes, labels)
  confidence: 0.3
  class_confidence:
    label: 0.45      # labels are small: demand more confidence
  imgsz: null       # the model's own input size (the bundled model's is 448x608, for 4:3 frames)

ranging:
  box:
    method: ground_plane
    sigma_px: 2.0    # the bottom edge of a box on a shiny floor is blurred by reflections
    max_range_m: 20  # an aisle's length: a contact point farther than this is no floor box (a box
                     # on a shelf seen as if it stood on the floor) and gets no range (above_horizon)
  label:
    method: known_size
    shape: plate
    width_m: 0.10
    height_m: 0.05

link:
  url: /dev/ttyACM0
  baudrate: 115200
  protocol: binary
  heartbeat_hz: 5
  max_targets: 8
  queue_packets: 4
  max_age_s: 0.2     # the controller wants fresh data or none

pipeline:
  max_fps: 15        # leave CPU for the navigation stack

service:
  watchdog: true
  status_interval_s: 30

log:
  level: INFO
