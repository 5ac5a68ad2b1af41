"""``diffren bench SPLIT --out DIR``: the speed/accuracy ladder, measured (DESIGN §1, §5).

Lives in export/ (not runtime/) because it also runs the graphs under torch eager for the
comparison the issue asks for; the runtime itself never imports torch.

On a bundle and an eval split (clip directories with path-traced ground truth, e.g. what
``diffren synth`` writes for eval), for every combination of precision × resolution ×
sampler × steps (plus the one-step det. model and the zero-step classic renderers):

* **decompose** — latency of estimating all five G-buffers; albedo PSNR / si-PSNR, normal
  angular error, roughness / metallic RMSE against the ground truth;
* **render** — latency of forward rendering the ground-truth G-buffers under the clip's
  env map; PSNR / SSIM against the path-traced frames;
* **relight** — decompose + render under the env map of the clip's ``.relit`` twin (the
  same scene path-traced under another light), PSNR against it; a clip without a twin is
  relit under its own env map (target = its own frames; the table says which). Its latency
  is the decompose latency plus the render latency under the new light (what
  :meth:`Renderer.relight` runs).

Protocol as ``diffren eval`` (runtime/evaluate.py): frames compared after
:func:`runtime.encodings.tonemap`, PSNR over surface pixels (GT A > 0.5). Resolution R
means every buffer of the clip area-resampled to height R (width in proportion).

Then, on one denoiser step (forward_unet, B = 1, F = the clip's frames, at the first
resolution), with the inputs the pipeline really feeds it:

* achieved GFLOP/s per precision: 2 × the graph's Conv/MatMul/Gemm MACs (counted from
  tensor shapes given by ONNX shape inference; needs the ``onnx`` package) ÷ the step's
  median time, against this machine's measured fp32 GEMM peak (numpy and onnxruntime on a
  large square matmul);
* onnxruntime vs torch eager on the *same graph* (the ONNX graph executed op by op with
  torch functions, same weights; torch is optional, skipped with a note; imported only
  here, never by the runtime proper) and vs OpenVINO on the same ONNX files (optional);
* true fp16 compute (the graph converted to fp16 ops) vs fp32 and fp16w: the DESIGN's
  claim that fp16 is a storage format on this provider, measured;
* session tuning: free-dimension overrides, IO binding, spinning on/off;
* peak RSS of the process after each section.

Writes BENCH.md, bench.json and bench.png (latency vs quality per task; matplotlib when
installed, else drawn with OpenCV) into --out. ``--quick``: one clip, its first 2 frames,
resolution 64, Euler 1 and 2 steps, every available precision, the full and the tiny VAE
(seconds on the tiny test bundle). ``--vaes``: the VAE choices (runtime/pipeline.py
VAE_CHOICES) crossed with the precisions; rows of a non-full VAE are labelled
``precision+vae``. A last table times each VAE graph against one denoiser step.

Torch is optional (the torch eager row is left out with a note without it, as are the FLOP
counts and the true-fp16 row without ``onnx``); nothing here imports torch at module level.

Modules, one job each:

* :mod:`.cli` — the argument parser, :func:`run_bench` (all sections in order), :func:`main`;
* :mod:`.cases` — eval clips loaded, cut and resampled, with their relight targets;
* :mod:`.ladder` — the ladder (:func:`run_ladder`) and its mean over clips;
* :mod:`.races` — head-to-head races, settings interleaved (:func:`bench_targets`);
* :mod:`.feeds` — the denoiser inputs the pipeline feeds, recorded (:func:`record_step_feeds`);
* :mod:`.step` — one denoiser step: precisions, true fp16, session tuning, torch, OpenVINO;
* :mod:`.torch_ref` — torch eager on the ONNX graph (imported only when that row runs);
* :mod:`.graphs` — VAE graph table and the G-buffer batch table;
* :mod:`.macs` — Conv / MatMul / Gemm MACs of a graph (needs ``onnx``);
* :mod:`.op_profile` — onnxruntime profiler, time per op type;
* :mod:`.peak` — measured fp32 / bf16 GEMM peaks;
* :mod:`.sessions` — onnxruntime sessions as the bench configures them;
* :mod:`.timing` — timing and peak-RSS primitives;
* :mod:`.report` — BENCH.md; :mod:`.plots` — bench.png.
"""
from __future__ import annotations

from .cli import build_parser, main, run_bench
from .feeds import record_step_feeds
from .graphs import bench_buffer_batch, bench_vae_graphs
from .ladder import run_ladder
from .macs import count_macs
from .op_profile import profile_ops
from .peak import gemm_peak
from .plots import plot
from .races import bench_targets
from .report import to_markdown
from .step import bench_step

__all__ = ["bench_buffer_batch", "bench_step", "bench_targets", "bench_vae_graphs", "build_parser", "count_macs",
           "gemm_peak", "main", "plot", "profile_ops", "record_step_feeds", "run_bench", "run_ladder", "to_markdown"]
