"""Simulated scenes with ground truth: a greenhouse with tomatoes, a warehouse with boxes and labels.

A small deterministic (per seed) ray caster in numpy, used by the ``sim://`` frame source
(:mod:`drivers.sim`), synthetic training data, evaluation, benchmarks and tests. It imports
only numpy, OpenCV and the shared vocabulary of ``edge`` (types, camera model).

Modules: :mod:`sim.rays` (pixel rays and projection through the lens distortion),
:mod:`sim.textures` and :mod:`sim.codes` (EAN-13 and QR code regions), :mod:`sim.primitives`
(spheres, plates, cuboids, the light), :mod:`sim.render` (:class:`SimScene`: mono, depth and
stereo renders), :mod:`sim.truth` (analytic ground truth, ``edge.types.TruthObject``),
:mod:`sim.scenes` (the greenhouse and warehouse builders, :func:`make_scene`; labels turned to the camera, :func:`turned_labels_scene`),
:mod:`sim.samples` (training samples), :mod:`sim.chessboard` (calibration targets),
:mod:`sim.sequences` (a moving robot's frames with truth: an AGV in an aisle, a harvester along a
row; ``Sequence``, ``MOTIONS``).

The public names are importable from the package: :func:`make_scene`, :class:`SimScene`
(``render``, ``render_depth``, ``render_stereo``), :func:`default_mount`, ``SCENE_KINDS``,
``CLASS_IDS``, :func:`training_sample`, :func:`render_chessboard`, :func:`camera_rays`.
"""

from sim.chessboard import render_chessboard
from sim.codes import code_texture, ean13_check_digit, ean13_modules
from sim.rays import camera_rays, project_outline, valid_radius
from sim.render import SimScene
from sim.samples import training_sample, training_sample_with_ignore
from sim.scenes import SCENE_KINDS, default_mount, make_scene, turned_labels_scene
from sim.textures import chessboard_texture
from sim.truth import CLASS_IDS

__all__ = [
    "CLASS_IDS", "SCENE_KINDS", "SimScene", "camera_rays", "chessboard_texture", "code_texture",
    "default_mount", "ean13_check_digit", "ean13_modules", "make_scene", "project_outline",
    "render_chessboard", "training_sample", "training_sample_with_ignore", "turned_labels_scene", "valid_radius",
]
