"""Experiments around the detector's training, outside the installed packages (see README.md).

Run from the repository root, e.g. ``python -m research.from_onnx --help``.
"""
