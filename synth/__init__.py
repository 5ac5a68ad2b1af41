"""Synthetic data: procedural scenes (scene.py; meshes.py, textures.py), HDR env maps
(envmaps.py), Mitsuba 3 path tracing of frames + G-buffers (render.py), the ``diffren
synth`` dataset CLI (cli.py) with its ``stats`` (stats.py) and ``preview`` (preview.py)
sub-commands, and the throughput benchmark (bench.py). See synth/README.md."""
