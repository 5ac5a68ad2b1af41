"""torch → ONNX export of every deployed graph (runtime/contract.py) and the bundle manifest.

Entry points: :func:`export.bundle.export_bundle` (what ``diffren export`` runs) and
:func:`export.bundle.make_tiny_checkpoints` (tiny random models for fast tests).

Both are imported on first use (PEP 562), not with the package: ``export.bench`` (``diffren
bench``) runs without torch, which only :mod:`export.bundle` needs.
"""
from __future__ import annotations

__all__ = ["export_bundle", "make_tiny_checkpoints"]


def __getattr__(name: str):
    if name in __all__:
        try:
            from . import bundle
        except ImportError as e:  # AttributeError, so that hasattr(export, name) is False without torch
            raise AttributeError(f"export.{name} needs the [train] extras ({e})") from e
        return getattr(bundle, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
