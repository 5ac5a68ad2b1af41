"""torch → ONNX export of every deployed graph (runtime/contract.py) and the bundle manifest.

Entry points: :func:`export.bundle.export_bundle` (what ``diffren export`` runs) and
:func:`export.bundle.make_tiny_checkpoints` (tiny random models for fast tests).
"""
from .bundle import export_bundle, make_tiny_checkpoints

__all__ = ["export_bundle", "make_tiny_checkpoints"]
