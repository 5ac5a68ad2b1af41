"""Post-stages of a decomposition, each ``stage(buffers, ctx) -> (buffers, record)`` (``base``): in order,
``ensemble`` (mirror), ``material_head``, ``refine`` (edges), ``ground`` (level floor), ``temporal`` (static
scene), then, after the coverage, ``albedo_gain``. Each module holds the stage's algorithm (a part with its
own parameters) and the stage that runs it under its option and records what it did.
"""
