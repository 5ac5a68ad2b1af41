"""The decompose stage (inverse rendering): HDR frames → G-buffers in the clip convention.

Encode once, reuse (DESIGN §5): the RGB latent of a clip is computed once and serves
every step of every buffer's sampling.

Buffers sampled together: the requested buffers of a decomposition share the RGB
latent and differ only in their domain embedding and noise, so they are integrated as
one batch ``[n, F, 4, h, w]`` (``buffer_batch`` buffers per denoiser call, default all
five): one network call per step instead of n, with the GEMMs n times taller. Every
sampler here is deterministic and acts on each batch item alone, so a buffer's trajectory
is the one it has sampled alone up to the graph's float rounding across batch sizes
(tested: ≤ 1e-5 of the output range).

Constant buffers: ``constants={"metallic": 0.0}`` declares a buffer known (e.g. a scene
without metals); it is written as that value, premultiplied by the coverage like every
buffer, and its sampling pass is skipped entirely. When every requested buffer is constant
the RGB latent is not even computed.

Coverage (DESIGN §3.2): with a coverage ``alpha`` (given, or estimated from the decoded
normal's length) every returned buffer is premultiplied by A (:func:`apply_coverage`):
0 where A = 0, normal = A × unit normal, depth = A × Z, and albedo / roughness / metallic
(decoded or constant, surface values) × A at partially covered pixels.

Test-time mirror ensemble (``ensemble="mirror"``, runtime/ensemble.py): the networks' pass
(:meth:`Decompose._estimate`) runs again on the mirrored frames, that estimate is mirrored back and
averaged with the direct one, before the post-stages (level floor, static scene) and the coverage.

Material head (``materials="auto"``, the default; runtime/materials.py): with the det. model (the head
was trained on its estimates), where the bundle has the ``material_head`` graph and every buffer is
decoded, albedo, roughness and metallic are re-estimated by it from the frames and the whole estimate
(each buffer's pass sees no other buffer); after the networks' pass (and the ensemble), before the edge
refinement. ``materials="none"``: the networks' pass as decoded. The shipped bundle has no head.

Edge refinement (``refine="edges"``, the default; runtime/refine.py): the estimate's albedo, normal,
roughness and metallic are refined on the exposure-normalised frames by a confidence-weighted joint
bilateral filter, so outlines follow the frames' edges; after the networks' pass (and the ensemble),
before the post-stages. ``refine="none"``: the networks' estimate as decoded.

Depth is *relative* (:data:`runtime.decoders.RELATIVE_DEPTH`, Z ∈ [1, 2] on surfaces, 0
where the coverage A is 0).
"""
from __future__ import annotations

from typing import Callable, Iterable

import numpy as np

from diffren.runtime.models.bundle import Bundle
from diffren.runtime.checks import check_frames, finite
from diffren.runtime.contract import LATENT_CHANNELS
from diffren.runtime.models.codec import LatentCodec
from diffren.runtime.models.gbuffer_decoders import RELATIVE_DEPTH, make_gbuffer_decoder
from diffren.runtime.diffusion.denoiser import Sampling, det_input, stream_seed
from diffren.runtime.diffusion.edm import get_sampler
from diffren.runtime.stages.ensemble import ENSEMBLES, mean_coverage, mean_estimates, mirror_buffer, mirror_frames
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import BUFFER_CHANNELS, GBUFFERS
from diffren.runtime.shading.hints import frame_exposure_scale
from diffren.runtime.models.materials import HEAD_READS, MATERIAL_MODES, MaterialHead
from diffren.runtime.stages.refine import REFINES, EdgeRefine
from diffren.runtime.stages.ground import LEVEL_FLOOR_MODES, FloorPlaneDepth, LevelFloor
from diffren.runtime.geometry import camera_rotations
from diffren.runtime.stages.temporal import STATIC_SCENE_MODES, StaticScene
from diffren.runtime.geometry import cameras_static
from diffren.runtime.timing import StageTimer

#: Buffers that may be declared constant, with their number of values (DESIGN §3.2 ranges [0, 1]).
CONSTANT_BUFFERS = {"albedo": 3, "roughness": 1, "metallic": 1}
#: The one-step model and the sampled one (bundle graph names).
DET_GRAPH, SAMPLED_GRAPH = "inverse_unet_det", "inverse_unet"


def parse_constants(constants) -> dict[str, np.ndarray]:
    """``{"metallic": 0, "albedo": (0.8, 0.2, 0.1), …}`` → buffer → float32 values of its channels.

    Only material buffers may be constant (a constant normal or depth is geometry, not a
    scene property); values must lie in [0, 1]; a scalar albedo is grey.
    """
    out: dict[str, np.ndarray] = {}
    for name, value in dict(constants or {}).items():
        shown = "/".join(map(str, value)) if isinstance(value, (tuple, list)) else str(value)
        if name not in CONSTANT_BUFFERS:
            raise DiffrenError(f"buffer '{name}' cannot be declared constant; only {', '.join(CONSTANT_BUFFERS)} can")
        try:
            v = np.asarray(value, np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise DiffrenError(f"constant {name}={shown}: not a number") from None
        n = CONSTANT_BUFFERS[name]
        if v.size == 1:
            v = np.repeat(v, n)
        if v.size != n or not np.all(np.isfinite(v)) or np.any(v < 0) or np.any(v > 1):
            raise DiffrenError(f"constant {name}={shown}: needs {'1 or 3 values' if n == 3 else 'one value'} in [0, 1]")
        out[name] = v.astype(np.float32)
    return out


def apply_coverage(name: str, buf: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Impose DESIGN §3.2 on a buffer of surface values, in place: every buffer is
    premultiplied by the coverage A. 0 where A = 0; normal = A × unit normal; depth = A × Z;
    albedo, roughness, metallic × A where 0 < A < 1 (at A = 1 they are left as they are)."""
    if name in ("normal", "depth"):
        np.multiply(buf, alpha, out=buf)
    else:  # untouched where A ≥ 1 (and zeroed below where A ≤ 0): hard-edged clips keep their bytes
        partial = (alpha > 0) & (alpha < 1)
        np.multiply(buf, alpha, out=buf, where=np.broadcast_to(partial, buf.shape))
    buf[np.broadcast_to(alpha <= 0, buf.shape)] = 0.0
    return buf


class Decompose:
    """Estimate G-buffers of HDR frames with the inverse model of ``bundle``.

    Parts: ``codec`` (the RGB latent), ``sampling`` (denoisers, samplers), ``decoder`` (a
    G-buffer decoder of :mod:`runtime.decoders`; default per :func:`runtime.decoders.make_gbuffer_decoder`).
    ``buffer_batch``: buffers sampled together in one denoiser batch (1: one at a time, the
    smallest memory). ``guard(frames, height, width, what)``: refuses an input too large
    before any work (e.g. :meth:`runtime.pipeline.Renderer.check_size`).
    """

    def __init__(self, bundle: Bundle, codec: LatentCodec, sampling: Sampling, decoder=None,
                 buffer_batch: int = len(GBUFFERS), timer: StageTimer | None = None,
                 guard: Callable[[int, int, int, str], None] | None = None):
        self.bundle, self.codec, self.sampling = bundle, codec, sampling
        self.timer = timer if timer is not None else codec.timer
        self.decoder = decoder if decoder is not None else make_gbuffer_decoder(codec, None, self.timer)
        self.buffer_batch = max(1, int(buffer_batch))
        self.guard = guard
        #: the static-scene post-stage (runtime/temporal.py) and the fraction of pixels it held
        #: still in the last call (None: it did not run)
        self.static = StaticScene()
        self.static_fraction: float | None = None
        #: the level-floor post-stage (runtime/ground.py) and its per-frame turns in the last call
        #: (degrees, None for a frame left alone; None: it did not run)
        self.level = LevelFloor()
        self.floor_turns: list | None = None
        #: its second step, the levelled floor's depth made a plane (runtime/ground.py FloorPlaneDepth),
        #: and per frame the fit's correlation in the last call (None: frame left alone)
        self.plane = FloorPlaneDepth()
        self.floor_plane_fits: list | None = None
        #: the material head (runtime/materials.py) and whether it ran in the last call
        self.head = MaterialHead(bundle)
        self.head_ran: bool | None = None
        #: the edge refinement (runtime/refine.py)
        self.edges = EdgeRefine()

    @property
    def exposure_reference(self) -> float | None:
        """The input exposure the inverse models see (manifest ``rgb_exposure_reference``,
        runtime/hints.py :func:`frame_exposure_scale`); None: no normalisation (older bundles)."""
        ref = self.bundle.manifest.get("rgb_exposure_reference")
        return None if ref is None else float(ref)

    def exposure_factor(self, rgb: np.ndarray) -> float:
        """k with frame_exposure_scale(k·rgb) = the reference: decompose(c·V) = decompose(V) for any c > 0."""
        ref = self.exposure_reference
        return 1.0 if ref is None else ref / frame_exposure_scale(rgb)

    def encode_rgb(self, rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int, int]]:
        """HDR frames ``[F, H, W, 3]`` → (the scaled RGB latent ``[1, F, 4, h, w]`` of the
        exposure-normalised frames, padding)."""
        rgb = check_frames("rgb", rgb, 3)
        return self.codec.encode_rgb(rgb * np.float32(self.exposure_factor(rgb)))

    def condition(self, cond: np.ndarray, rgb: np.ndarray, det: bool) -> np.ndarray:
        """The denoiser's ``cond`` from the RGB latent ``cond`` ``[1, F, 4, h, w]`` of the
        exposure-normalised frames ``rgb``: for the det. model of a bundle with a pixel condition
        (manifest ``det_pixel_channels``) the frames themselves follow, space-to-depth
        (runtime/guided.py det_pixel_cond); otherwise the latent alone."""
        if not (det and self.bundle.det_pixel_channels):
            return cond
        from diffren.runtime.models.det_condition import det_pixel_cond

        with self.timer.stage("pixel condition"):
            return np.concatenate([cond, det_pixel_cond(rgb, self.bundle.pad_multiple)], axis=2)

    def __call__(
        self,
        rgb: np.ndarray,
        buffers: Iterable[str] = GBUFFERS,
        steps: int = 15,
        sampler: str = "euler",
        seed: int = 0,
        det: bool = False,
        alpha: np.ndarray | None = None,
        rgb_latent: tuple[np.ndarray, tuple] | None = None,
        constants: dict | None = None,
        static_scene: str = "auto",
        cameras=None,
        level_floor: str = "auto",
        ensemble: str = "none",
        refine: str = "edges",
        materials: str = "auto",
    ) -> dict[str, np.ndarray]:
        """:meth:`runtime.pipeline.Renderer.decompose`."""
        consts = parse_constants(constants)
        if ensemble not in ENSEMBLES:
            raise DiffrenError(f"ensemble must be one of {', '.join(ENSEMBLES)}, got '{ensemble}'")
        if refine not in REFINES:
            raise DiffrenError(f"refine must be one of {', '.join(REFINES)}, got '{refine}'")
        if materials not in MATERIAL_MODES:
            raise DiffrenError(f"materials must be one of {', '.join(MATERIAL_MODES)}, got '{materials}'")
        if materials == "head" and not self.head.available:
            raise DiffrenError(f"{self.bundle.path}: bundle has no material head (material_head); use materials none")
        if static_scene not in STATIC_SCENE_MODES:
            raise DiffrenError(f"static_scene must be one of {', '.join(STATIC_SCENE_MODES)}, got '{static_scene}'")
        if level_floor not in LEVEL_FLOOR_MODES:
            raise DiffrenError(f"level_floor must be one of {', '.join(LEVEL_FLOOR_MODES)}, got '{level_floor}'")
        self.static_fraction, self.floor_turns, self.floor_plane_fits, self.head_ran = None, None, None, False
        buffers = list(dict.fromkeys(buffers))
        bad = [b for b in buffers if b not in GBUFFERS]
        if bad or not (buffers or consts):
            raise DiffrenError(f"unknown G-buffer '{bad[0] if bad else ''}'; choose from {', '.join(GBUFFERS)}")
        # fixed order: results do not depend on the order asked
        sampled = [b for b in GBUFFERS if b in buffers and b not in consts]
        get_sampler(sampler)  # fail before any work
        if materials == "head" and not all(b in sampled for b, _ in HEAD_READS):
            raise DiffrenError("materials head: the material head reads every buffer of the estimate; decompose "
                               f"all of {', '.join(b for b, _ in HEAD_READS)} (none declared constant)")
        if not det and int(steps) < 1:
            raise DiffrenError(f"steps must be ≥ 1, got {steps}")
        shape = np.shape(rgb)
        if len(shape) == 4 and self.guard is not None:
            self.guard(shape[0], shape[1], shape[2], "rgb")
        rgb = check_frames("rgb", rgb, 3)
        if alpha is not None:
            alpha = check_frames("alpha", alpha, 1)
            if alpha.shape[:3] != rgb.shape[:3]:
                raise DiffrenError(f"alpha: shape {alpha.shape} does not match rgb {rgb.shape}")
        graph = DET_GRAPH if det else SAMPLED_GRAPH
        if det and sampled and not self.bundle.has_graph(graph):
            raise DiffrenError(f"{self.bundle.path}: bundle has no deterministic model (inverse_unet_det)")

        k = self.exposure_factor(rgb)
        if k != 1.0:  # the networks (and a guided decoder) see the clip at the reference exposure
            rgb = rgb * np.float32(k)
        F, H, W = rgb.shape[:3]
        run = dict(sampled=sampled, steps=steps, sampler=sampler, seed=seed, det=det)
        out, alpha_est = self._estimate(rgb, alpha, rgb_latent, **run)
        if ensemble == "mirror" and out:  # runtime/ensemble.py: the mirrored clip's estimate, mirrored back
            out_m, alpha_m = self._estimate(mirror_frames(rgb), None if alpha is None else mirror_frames(alpha),
                                            None, **run)
            with self.timer.stage("mirror ensemble"):
                out = mean_estimates(out, {b: mirror_buffer(b, v) for b, v in out_m.items()})
                if alpha_est is not None:
                    alpha_est = mean_coverage(alpha_est, mirror_frames(alpha_m))
        if alpha_est is not None:
            alpha = alpha_est
        reads = all(b in out for b, _ in HEAD_READS)
        # runtime/materials.py; trained on the det. model's estimates, so "auto" uses it with that model only
        if materials == "head" or (materials == "auto" and det and reads and self.head.available):
            with self.timer.stage("material head"):
                out = self.head(out, rgb, alpha)
            self.head_ran = True
        if refine == "edges" and out:  # runtime/refine.py: outlines from the frames
            with self.timer.stage("edge refinement"):
                out = self.edges(out, rgb, alpha, threads=self.bundle.threads)
        rotations = camera_rotations(cameras, F) if level_floor == "auto" else None
        if rotations is not None and "normal" in out:
            with self.timer.stage("level floor"):  # runtime/ground.py: the floor turned to face world up
                cover = (alpha[..., 0] > 0.5) if alpha is not None else np.linalg.norm(out["normal"], axis=-1) > 0.5
                out["normal"], self.floor_turns, floor = self.level.level(out["normal"], cover, rotations)
                if "depth" in out and floor.any():  # the known camera also fixes the floor's depth profile
                    from diffren.runtime.geometry import camera_fovs

                    out["depth"], self.floor_plane_fits = self.plane(out["depth"], floor, rotations,
                                                                     camera_fovs(cameras, F))
        if out and F > 1 and (static_scene == "on" or (static_scene == "auto" and cameras_static(cameras)
                                                         and "normal" in out and "depth" in out)):
            with self.timer.stage("static scene"):  # runtime/temporal.py: one value per still pixel
                out, self.static_fraction = self.static(out, alpha)
        for b, v in consts.items():  # known buffers: no pass
            out[b] = np.broadcast_to(v, (F, H, W, len(BUFFER_CHANNELS[b]))).astype(np.float32)
        out = {b: out[b] for b in GBUFFERS if b in out}
        if alpha is not None:
            for b, v in out.items():
                apply_coverage(b, v, alpha)
            out["alpha"] = alpha
        for b, v in out.items():
            finite(f"decompose {b}", v)
        return out

    def _estimate(self, rgb: np.ndarray, alpha: np.ndarray | None, rgb_latent, sampled: list[str], steps: int,
                  sampler: str, seed: int, det: bool) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """One pass of the networks over exposure-normalised frames ``rgb``: the ``sampled`` buffers
        decoded (the clip convention, before coverage) and, where no ``alpha`` is given and the normal
        is sampled, the coverage estimated from it (else None)."""
        F, H, W = rgb.shape[:3]
        out: dict[str, np.ndarray] = {}
        if not sampled:
            return out, None
        cond, pads = rgb_latent if rgb_latent is not None else self.codec.encode_rgb(rgb)  # [1, F, 4, h, w], once
        cond = self.condition(cond, rgb, det)
        alpha_out = np.empty((F, H, W, 1), np.float32) if alpha is None and "normal" in sampled else None
        guide = {"rgb": rgb, "alpha": alpha}  # full-resolution inputs, for a guided decoder
        decoder, graph = self.decoder, DET_GRAPH if det else SAMPLED_GRAPH
        lats: dict[str, np.ndarray] = {}  # joint decoding: every sampled latent first
        for g in range(0, len(sampled), self.buffer_batch):
            group = sampled[g:g + self.buffer_batch]
            lat = self._sample_group(group, cond, F, graph, steps, sampler, seed, det)
            for j, b in enumerate(group):
                if decoder.joint:
                    lats[b] = lat[j]
                else:
                    out.update(decoder.decode({b: lat[j]}, pads, (F, H, W), alpha_out, guide))
        if lats:
            out.update(decoder.decode(lats, pads, (F, H, W), alpha_out, guide))
        return out, alpha_out

    def _sample_group(self, group: list[str], cond: np.ndarray, frames: int, graph: str, steps: int,
                      sampler: str, seed: int, det: bool) -> np.ndarray:
        """The scaled latents ``[n, F, 4, h, w]`` of the buffers ``group``, sampled as one batch
        (buffer k from its own seed stream) conditioned on ``cond`` (the RGB latent, for the det. model
        with a pixel condition the frames after it: the latents take its first LATENT_CHANNELS' shape)."""
        ks = [GBUFFERS.index(b) for b in group]
        n = len(group)
        feeds = {"cond": np.repeat(cond, n, axis=0) if n > 1 else cond, "domain": np.asarray(ks, np.int64)}
        names = "+".join(group)
        denoise = self.sampling.denoiser(graph, feeds, frames, f"decompose {names}")
        seeds = [stream_seed(seed, 0, k) for k in ks]
        shape = cond.shape[:2] + (LATENT_CHANNELS,) + cond.shape[3:]
        with self.timer.stage(f"{names}: sampling"):
            if det:
                return self.sampling.one_step(denoise, shape, seeds, det_input(self.bundle))
            return self.sampling.sample(denoise, shape, steps, sampler, seeds)


__all__ = ("CONSTANT_BUFFERS", "RELATIVE_DEPTH", "parse_constants", "apply_coverage", "Decompose")
