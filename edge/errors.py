"""The one error tree of edgerange.

Every error the application raises on purpose is an :class:`EdgeError`. Vendor exceptions
(OpenCV, onnxruntime, pyserial, depthai) are translated at the driver boundary with
``raise SomeEdgeError(...) from exc`` so callers only ever catch this tree::

    EdgeError                  base; ``exit_code`` is what the CLI returns for it
    ├── ConfigError            bad YAML, unknown key, impossible value (exit 2)
    ├── CameraError            a frame source cannot be opened or read
    ├── ModelError             a model file is missing, corrupt or does not match the config
    ├── CalibrationError       a calibration file is missing or inconsistent, or calibration failed
    ├── LinkError              the serial link cannot be opened or parsed
    └── ProtocolError          bytes on the wire do not decode (bad COBS, CRC or length)

Messages name what and where: ``robot.yaml: detector.confidence: 1.7 is not between 0 and 1``.
"""

from __future__ import annotations


class EdgeError(Exception):
    """Base of every edgerange error."""

    exit_code: int = 1


class ConfigError(EdgeError):
    """A configuration file or command-line value is invalid. Usage errors exit with 2."""

    exit_code = 2


class CameraError(EdgeError):
    """A frame source could not be opened, or stopped delivering frames."""

    exit_code = 2


class CameraUnavailableError(CameraError):
    """A camera device that is not there (yet): its device node is absent. A camera that may come
    up later (``service.wait_for_camera``) is waited for."""


class CameraSetupError(CameraError):
    """A frame source that cannot work on this machine whatever is plugged in (its driver's
    package missing or too old): waiting for the camera would not help."""


class ModelError(EdgeError):
    """A detector model is missing, unreadable, or inconsistent with the configuration."""

    exit_code = 2


class CalibrationError(EdgeError):
    """A calibration file is missing or inconsistent, or a calibration could not be computed."""

    exit_code = 2


class LinkError(EdgeError):
    """The serial link URL is invalid or the port cannot be used."""

    exit_code = 2


class ProtocolError(EdgeError):
    """Bytes received on the wire are not a valid packet."""
