"""diffren runtime: numpy + onnxruntime only (never torch or mitsuba).

Holds the one definition of every convention (clip format, buffer encodings, env-map
encodings, EDM sigma schedules) that the torch side (train/, export/) imports.
"""
__version__ = "0.1.0"
