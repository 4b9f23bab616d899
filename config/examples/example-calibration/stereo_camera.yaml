# EXAMPLE stereo calibration, not your camera: the OpenCV sample stereo pair (640x480 views,
# 8.3 cm baseline; edge calibrate stereo on its 13 chessboard pairs), so that
# greenhouse_stereo.yaml runs and checks as shipped. Ranges made with it are only as right as your
# rig is like that one. Replace it with your rig's own calibration:
#   edge calibrate stereo --left 'calib/left*.jpg' --right 'calib/right*.jpg' --board 9x6 --square 0.025 --out stereo_camera.yaml
# and set camera.stereo.calibration: stereo_camera.yaml in greenhouse_stereo.yaml (docs/calibration.md).
example: true
image_size_wh: [640, 480]
camera_matrix:
- [533.0209737222152, 0.0, 342.27890964921795]
- [0.0, 533.1218408693724, 234.05273050567047]
- [0.0, 0.0, 1.0]
dist_coeffs: [-0.2847759440929248, 0.05778325157881368, 0.001060180888856936, -5.3235107148873244e-05, 0.09284558992758148]
rms_px: 0.1947
source: chessboard_stereo
board:
  inner_corners_cols_rows: [9, 6]
  square_m: 0.025
left:
  image_size_wh: [640, 480]
  camera_matrix:
  - [533.0209737222152, 0.0, 342.27890964921795]
  - [0.0, 533.1218408693724, 234.05273050567047]
  - [0.0, 0.0, 1.0]
  dist_coeffs: [-0.2847759440929248, 0.05778325157881368, 0.001060180888856936, -5.3235107148873244e-05, 0.09284558992758148]
  rms_px: 0.17650564476753017
right:
  image_size_wh: [640, 480]
  camera_matrix:
  - [537.1544108908503, 0.0, 327.15692732390727]
  - [0.0, 536.7472776967597, 249.1608785853852]
  - [0.0, 0.0, 1.0]
  dist_coeffs: [-0.296551041341545, 0.14818204245093472, -0.0006935955096952811, 0.00037424794021988683, -0.0659659971177751]
  rms_px: 0.18052618155930034
R:
- [0.9999843742181043, 0.00369613103421397, 0.0041940356465306255]
- [-0.00366656039753397, 0.9999685210905103, -0.007036559024771053]
- [-0.004219911667047633, 0.007021071388027029, 0.9999664478881712]
T: [-0.08317604027250691, 0.000933964193176234, 0.00019860927800798575]
baseline_m: 0.083182
rotation_deg: 0.5146
R1:
- [0.9999697322925136, -0.0075485479561518114, 0.0018851850287255466]
- [0.007555108761478084, 0.9999653427428448, -0.0034976627606498737]
- [-0.0018587174183000176, 0.003511799672344075, 0.999992106185154]
R2:
- [0.9999341130944213, -0.011228024970971502, -0.0023876610572780765]
- [0.011236324321142837, 0.999930775172208, 0.003491400758652778]
- [0.0023482942369507298, -0.0035179992550692, 0.9999910545576987]
P1:
- [516.1341179794254, 0.0, 340.208065032959, 0.0]
- [0.0, 516.1341179794254, 243.52881622314453, 0.0]
- [0.0, 0.0, 1.0, 0.0]
P2:
- [516.1341179794254, 0.0, 340.208065032959, -42.93282089378798]
- [0.0, 516.1341179794254, 243.52881622314453, 0.0]
- [0.0, 0.0, 1.0, 0.0]
Q:
- [1.0, 0.0, 0.0, -340.208065032959]
- [0.0, 1.0, 0.0, -243.52881622314453]
- [0.0, 0.0, 0.0, 516.1341179794254]
- [0.0, 0.0, 12.021900896200039, -0.0]
epipolar_error_px: 0.1016
epipolar_error_max_px: 0.6173
pairs_used:
- [left01.jpg, right01.jpg]
- [left02.jpg, right02.jpg]
- [left03.jpg, right03.jpg]
- [left04.jpg, right04.jpg]
- [left05.jpg, right05.jpg]
- [left06.jpg, right06.jpg]
- [left07.jpg, right07.jpg]
- [left08.jpg, right08.jpg]
- [left09.jpg, right09.jpg]
- [left11.jpg, right11.jpg]
- [left12.jpg, right12.jpg]
- [left13.jpg, right13.jpg]
- [left14.jpg, right14.jpg]
rejected: []
warnings: ['left: views cover the image poorly: move the board to the top-left corner, the left edge, the bottom-left corner', 'right: views cover the image poorly: move the board to the top-right corner,
    the right edge, the bottom-right corner']
