"""diffren: neural inverse and forward rendering (DiffusionRenderer, arXiv 2501.18590) on numpy +
onnxruntime.

    import diffren
    renderer = diffren.Renderer(diffren.load_bundle())
    clip = diffren.read_clip("runtime/assets/sample_clip")
    gbuffers = renderer.decompose(clip.buffers["rgb"], det=True, cameras=clip.cameras)
    relit = renderer.render(gbuffers, diffren.read_env("runtime/assets/envs/studio.exr"), clip.cameras)

The options-based calls take one options dataclass and return an output dataclass with the buffers,
the post-stages' records and the call's timings::

    out = renderer.run_decompose(clip.buffers["rgb"], diffren.DecomposeOptions(det=True), cameras=clip.cameras)
    out.buffers, out.records, out.timings

The packages: ``diffren.runtime`` (numpy + onnxruntime: what users run), ``diffren.train`` (torch
training), ``diffren.export`` (torch → ONNX), ``diffren.synth`` (Mitsuba 3 training data).
"""
from diffren.runtime import __version__
from diffren.runtime.io.footage import read_footage
from diffren.runtime.io.formats import Camera, Clip, read_clip, read_env, write_clip, write_env
from diffren.runtime.models.bundle import Bundle, load_bundle
from diffren.runtime.pipelines.clips import ClipOutput
from diffren.runtime.pipelines.decompose import DecomposeOptions, DecomposeOutput
from diffren.runtime.pipelines.relight import RelightOptions, RelightOutput
from diffren.runtime.pipelines.render import RenderOptions, RenderOutput
from diffren.runtime.pipelines.renderer import Renderer

__all__ = ["__version__", "Renderer", "load_bundle", "Bundle", "Clip", "Camera", "read_clip", "write_clip", "read_env",
           "write_env", "read_footage", "DecomposeOptions", "DecomposeOutput", "RenderOptions", "RenderOutput",
           "RelightOptions", "RelightOutput", "ClipOutput"]
