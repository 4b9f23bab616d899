# edgerange: the embedded default configuration.
#
# `edge run` uses this file when no --config is given. It runs the whole loop with no hardware:
# a simulated greenhouse camera, the bundled detector model, mono ranging, and the link on an
# in-memory loopback port. Copy it, change source.url, camera.intrinsics and link.url, and you
# have a config for a real robot (see config/examples/ and docs/config.md for every key).
# Check a config with `edge check-config FILE`. Relative paths are relative to this file's folder.
# Units are SI: metres, seconds, degrees for angles.

source:
  # Where frames come from: sim://warehouse or sim://greenhouse (simulated scenes with ground
  # truth), /dev/video0 or a camera index (0), a video file, an image folder, rtsp://..., oak://,
  # or a GStreamer pipeline ending in appsink. Here: a 4 s drive along a simulated tomato row at
  # 15 fps, rendered once and then replayed (cache=1), so the CPU goes to detection, not to
  # rendering. sim://warehouse?period=4&cache=1 shows boxes and shelf labels instead.
  url: sim://greenhouse?period=4&cache=1
  # Requested capture size (width and height together; one view's size for stereo) and rate;
  # null keeps the device's (or the scene's) own.
  width: null
  height: null
  fps: null
  # Requested pixel format as four characters (MJPG, YUYV); null keeps the device's.
  fourcc: null
  # The right camera of a stereo pair made of two devices (needs camera.stereo); null for mono.
  right_url: null

camera:
  # Calibration YAML (image_size_wh, camera_matrix, dist_coeffs) from `edge calibrate intrinsics`.
  # May be null only for sim:// and oak:// sources, which bring their own calibration: here the
  # simulator's camera, packaged with edgerange (sim_camera.yaml), so a copy of this file works
  # from any folder. A real camera needs its own file.
  intrinsics: null
  # Where the camera sits on the robot, in the robot frame (REP-103: x forward, y left, z up,
  # origin on the floor below the robot's reference point).
  mount:
    x_m: 0.0         # forward of the robot origin
    y_m: 0.0         # left of the robot origin
    z_m: 0.6         # height of the lens above the floor (ground_plane ranging needs it > 0)
    roll_deg: 0.0    # > 0 turns the image clockwise, seen from behind the camera
    pitch_deg: 8.0   # > 0 tilts the camera down
    yaw_deg: 0.0     # > 0 turns the camera to the left
  # A stereo pair (null: mono). See docs/config.md for its keys.
  stereo: null

detector:
  # YOLO ONNX model file; null uses the bundled model (detectors/models/).
  model: null
  # Minimum detection confidence, 0..1.
  confidence: 0.25
  # IoU above which overlapping boxes of one class are merged by NMS, 0..1.
  iou: 0.45
  # Per-class confidence overrides, e.g. {label: 0.4}.
  class_confidence: {}
  # At most this many detections per frame (1..1000).
  max_detections: 100
  # Network input size [h, w] (or one number for square); null reads it from the model.
  imgsz: null
  # Class names in model order; null reads them from the model.
  names: null
  # onnxruntime intra-op threads; null: all cores but one with pipeline.overlap (the
  # ranging thread has the last one), else onnxruntime's choice.
  threads: null
  # Output layout (v5, v8, end2end); null detects it from the output shape and metadata.
  # Only a one-class model whose output is [1, N, 6] may need it.
  layout: null

# How each class is ranged: class name -> method and the object's real size.
# Methods: known_size, ground_plane, row_curve, stereo, depth_map; a list of several is
# fused by inverse variance. Shapes: plate (default, a flat upright rectangle facing the robot),
# sphere (width_m is the diameter), cuboid (width_m x height_m front face, depth_m deep).
ranging:
  tomato:              # sim://greenhouse
    method: known_size
    shape: sphere
    width_m: 0.065     # a typical round tomato, 6.5 cm across
  label:               # the printed code (barcode or QR) of a shelf label, 10 x 5 cm: set your code size
    method: known_size
    shape: plate
    width_m: 0.10
    height_m: 0.05
  box:                 # boxes vary in size, but they stand on the floor
    method: ground_plane

link:
  # Serial port or pyserial URL: /dev/ttyACM0, loop:// (in-memory, for trying things out),
  # socket://host:port, spy:///dev/ttyACM0 (logs the traffic).
  url: loop://
  # Serial speed; ignored by loop:// and socket://.
  baudrate: 115200
  # binary (COBS + CRC-32C, docs/protocol.md), text (one line per frame, for humans and sketches)
  # or mavlink (MAVLink 2 for an ArduPilot/PX4 autopilot; pip install 'edgerange[mavlink]').
  protocol: binary
  # Binary version sent: 2, or 1 for an MCU whose decoder reads only v1 (CRC-16, weaker).
  wire_version: 2
  # HEARTBEAT packets per second, 0.1 to 100; null: the protocol's rate (2, or 1 with mavlink:
  # what autopilots expect).
  heartbeat_hz: null
  # At most this many targets per TARGETS packet, nearest first (0..255).
  max_targets: 8
  # Packets queued for a slow link before the oldest TARGETS packet is dropped.
  queue_packets: 8
  # A queued TARGETS packet older than this is dropped instead of sent.
  max_age_s: 0.5

pipeline:
  # Cap on the processing rate in frames per second; null: as fast as frames arrive.
  max_fps: null
  # Detect the next frame in a second thread while this one is ranged and sent (true), or
  # one frame at a time (false).
  overlap: true
  # Track ids on the wire: a target keeps its id while its box overlaps its last one (same
  # class, IoU >= iou_min) or its 3D position agrees with the track's prediction; what is sent
  # is the track's 3D filter (position, range, sigma), a missed track predicted for up to
  # max_missed frames. enabled: false sends track_id 0 (untracked), every value as measured.
  # Every key: docs/config.md, pipeline.tracking.
  tracking:
    enabled: true
    iou_min: 0.2
    max_missed: 3

service:
  # Send systemd watchdog pings while the loop makes progress (under Type=notify units).
  watchdog: true
  # Seconds between status summaries (systemd STATUS= and an INFO log line).
  status_interval_s: 10.0
  # Watchdog pings stop when no frame has been processed end to end for this long while the
  # camera is up (a stuck inference, a detector failing on every frame): systemd restarts us.
  stall_s: 5.0
  # The camera is declared lost after this long without a frame (or at once on a read error or
  # end of file) and reopened with back-off from 0.2 s up to reconnect_max_s.
  camera_stall_s: 2.0
  reconnect_max_s: 5.0

preview:
  # The live preview page (http://HOST:PORT/; `edge run --preview HOST:PORT` also sets it): null
  # is off; "8080" listens on 127.0.0.1 only; "0.0.0.0:8080" on every interface, for anyone on
  # the robot's network.
  listen: null
  # Annotated JPEG frames per second at most, and their quality (10..100).
  max_fps: 10.0
  jpeg_quality: 80

log:
  # DEBUG, INFO, WARNING or ERROR.
  level: INFO

record:
  # Record every processed frame and its targets (docs/recording.md): null records nothing; a
  # folder receives one recording folder per run (`edge run --record DIR` records into DIR).
  dir: null
  # The recordings under dir stay below this many MiB: the oldest segments are deleted first.
  max_mb: 4096
  # lossless (PNG, replays exactly) or mjpeg (JPEG, several times smaller, for long recordings).
  format: lossless
  # MiB the disk keeps free: below it the oldest segments go, then frames are not recorded.
  min_free_mb: 1024
