"""The user-facing jobs, each written as numbered steps, with an options dataclass validated when made and an
output dataclass carrying buffers, the post-stages' records and timings.

On arrays: ``decompose`` (``Decompose``: ``DecomposeOptions`` → ``DecomposeOutput``), ``render``
(``Render``: ``RenderOptions`` → ``RenderOutput``), ``relight`` (``RelightOptions`` → ``RelightOutput``),
behind the façade ``renderer`` (``Renderer``). On clips, what the commands run (footage or a clip directory
in, a ``ClipOutput`` out, written by runtime/outputs/write.py): ``clips`` (decompose, render, relight),
``edit`` (material edits, object insertion), ``demo``.
"""
