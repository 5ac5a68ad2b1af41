"""Synthetic data: procedural scenes (scene.py), HDR env maps (envmaps.py), Mitsuba 3 path
tracing of frames + G-buffers (render.py) and the ``diffren synth`` dataset CLI (cli.py)."""
