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

from dataclasses import dataclass, field, replace
from typing import Callable, Iterable, Mapping

import numpy as np

from diffren.runtime.checks import check_frames, finite
from diffren.runtime.contract import LATENT_CHANNELS
from diffren.runtime.diffusion.denoiser import Sampling, det_input, stream_seed
from diffren.runtime.diffusion.edm import get_sampler
from diffren.runtime.errors import DiffrenError
from diffren.runtime.models.pixel_estimator import PIXEL_INVERSE_GRAPH
from diffren.runtime.stages.flow_filter import RADIUS as TEMPORAL_RADIUS
from diffren.runtime.stages.flow_filter import TEMPORAL_MODES, FlowFilter, FlowFilterStage
from diffren.runtime.geometry import cameras_have_baseline
from diffren.runtime.stages.footage_poses import POSES_MODES, FootagePoses
from diffren.runtime.stages.multiview_depth import MULTIVIEW_DEPTH_MODES, MultiViewDepthStage
from diffren.runtime.io.formats import BUFFER_CHANNELS, GBUFFERS
from diffren.runtime.models.bundle import Bundle
from diffren.runtime.models.codec import LatentCodec
from diffren.runtime.models.gbuffer_decoders import RELATIVE_DEPTH, make_gbuffer_decoder
from diffren.runtime.models.materials import HEAD_READS, MATERIAL_MODES, MaterialHead
from diffren.runtime.shading.hints import frame_exposure_scale
from diffren.runtime.stages.albedo_gain import ALBEDO_GAIN_MODES, AlbedoGain, AlbedoGainStage, SourceLight, gain_mode
from diffren.runtime.stages.base import StageContext, split_alpha, with_alpha
from diffren.runtime.stages.ensemble import ENSEMBLES, MirrorEnsemble, resolve_ensemble
from diffren.runtime.stages.ground import LEVEL_FLOOR_MODES, FloorPlaneDepth, LevelFloor, LevelFloorStage
from diffren.runtime.stages.material_head import MaterialHeadStage
from diffren.runtime.stages.refine import REFINES, EdgeRefine, EdgeRefineStage
from diffren.runtime.stages.temporal import STATIC_SCENE_MODES, StaticScene, StaticSceneStage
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


def _choice(name: str, value: str, choices) -> None:
    if value not in choices:
        raise DiffrenError(f"{name} must be one of {', '.join(choices)}, got '{value}'")


@dataclass(frozen=True)
class DecomposeOptions:
    """What a decomposition does, validated once, when made (a :class:`DiffrenError` naming the value).

    ``buffers``: the G-buffers to estimate (estimated in GBUFFERS order, whatever the order asked);
    ``steps`` / ``sampler`` / ``seed``: the sampled model's; ``det``: the one-step model instead (steps,
    sampler and seed unused); ``constants``: buffer → known value (:func:`parse_constants`), written
    without a sampling pass; the post-stages' modes (runtime/stages/; :meth:`Renderer.decompose
    <diffren.runtime.pipelines.renderer.Renderer.decompose>` says what each does): ``ensemble``
    (auto | none | mirror; auto: mirror for the pixel estimator), ``materials`` (auto | head | none),
    ``refine`` (edges | none), ``level_floor`` (auto | off), ``static_scene`` (auto | on | off),
    ``albedo_gain`` (none | env | auto); ``estimator`` (:data:`ESTIMATORS`): "auto" — with ``det``, "pixel"
    where the bundle has its graph, else (and for a sampled decomposition) "latent"; "latent" — the
    latent diffusion inverse model (sampled, or its det. one step); "pixel" — the full-resolution video
    network (the bundle's ``pixel_inverse`` graph, runtime/models/pixel_estimator.py: one pass, sampling
    options unused; where the clip's cameras move, with the multi-view depth of runtime/stages/multiview.py
    as its geometry hint, as it was trained); ``multiview_depth`` (off | on):
    the depth fused with the clip's own multi-view triangulation where its cameras move
    (runtime/stages/multiview_depth.py; the depth is then in the cameras' units); ``poses`` (off | estimate):
    with estimate, where the clip's cameras do not move (footage), the multi-view stages get poses estimated
    from the frames (runtime/stages/footage_poses.py; the other stages keep the clip's cameras; the CLI's
    ``--poses auto`` is estimate for footage); ``temporal`` (flow | off):
    albedo, normals, roughness and metallic filtered along the frames' optical flow over ± ``temporal_radius``
    frames (runtime/stages/flow_filter.py; a relight filters its relit frames along the same flow)."""

    buffers: tuple = GBUFFERS
    steps: int = 15
    sampler: str = "euler"
    seed: int = 0
    det: bool = False
    constants: Mapping = field(default_factory=dict)
    ensemble: str = "auto"
    materials: str = "auto"
    refine: str = "edges"
    level_floor: str = "auto"
    static_scene: str = "auto"
    albedo_gain: str = "none"
    estimator: str = "auto"
    multiview_depth: str = "off"
    poses: str = "off"
    temporal: str = "flow"
    temporal_radius: int = TEMPORAL_RADIUS

    def __post_init__(self):
        try:
            object.__setattr__(self, "temporal_radius", int(self.temporal_radius))
        except (TypeError, ValueError):
            raise DiffrenError(f"temporal_radius must be a whole number of frames, got {self.temporal_radius!r}") from None
        if not 1 <= self.temporal_radius <= 64:
            raise DiffrenError(f"temporal_radius must be 1 … 64 frames, got {self.temporal_radius}")
        object.__setattr__(self, "buffers", tuple(dict.fromkeys(self.buffers)))
        _choice("albedo_gain", self.albedo_gain, ALBEDO_GAIN_MODES)
        _choice("estimator", self.estimator, ESTIMATORS)
        _choice("multiview_depth", self.multiview_depth, MULTIVIEW_DEPTH_MODES)
        _choice("poses", self.poses, POSES_MODES)
        _choice("temporal", self.temporal, TEMPORAL_MODES)
        known = parse_constants(self.constants)
        for name, choices in (("ensemble", ENSEMBLES), ("refine", REFINES), ("materials", MATERIAL_MODES),
                              ("static_scene", STATIC_SCENE_MODES), ("level_floor", LEVEL_FLOOR_MODES)):
            _choice(name, getattr(self, name), choices)
        bad = [b for b in self.buffers if b not in GBUFFERS]
        if bad or not (self.buffers or known):
            raise DiffrenError(f"unknown G-buffer '{bad[0] if bad else ''}'; choose from {', '.join(GBUFFERS)}")
        get_sampler(self.sampler)
        if not self.det and int(self.steps) < 1:
            raise DiffrenError(f"steps must be ≥ 1, got {self.steps}")

    @property
    def known(self) -> dict[str, np.ndarray]:
        """The declared constants, buffer → float32 values of its channels."""
        return parse_constants(self.constants)

    @property
    def sampled(self) -> list[str]:
        """The buffers the networks estimate, in GBUFFERS order (asked for, not declared constant)."""
        known = self.known
        return [b for b in GBUFFERS if b in self.buffers and b not in known]


#: What estimates the buffers (DecomposeOptions.estimator).
ESTIMATORS = ("auto", "latent", "pixel")

#: clip.json's order of the post-stages' records (``DecomposeOutput.records_json``).
RECORD_ORDER = ("poses", "materials", "temporal_filter", "static_scene", "albedo_gain", "level_floor",
                "multiview_depth")


@dataclass
class DecomposeOutput:
    """A decomposition: ``buffers`` (the G-buffers asked for and the declared constants, premultiplied by
    the coverage, and ``alpha`` where a coverage is known), ``records`` (post-stage key → what it did, for
    the stages that ran: runtime/stages/), ``timings`` ((stage, seconds) of this call, in order) and the
    ``options`` it ran with."""

    buffers: dict
    records: dict = field(default_factory=dict)
    timings: list = field(default_factory=list)
    options: DecomposeOptions | None = None

    def records_json(self) -> dict:
        """The records as clip.json holds them (``diffren.<key>``), in :data:`RECORD_ORDER`."""
        return {k: self.records[k].to_json() for k in RECORD_ORDER if k in self.records}


class Decompose:
    """Estimate G-buffers of HDR frames with the inverse model of ``bundle``: :meth:`run` (options in, a
    :class:`DecomposeOutput` out, written as numbered steps), or the call (keywords in, buffers out).

    Parts: ``codec`` (the RGB latent), ``sampling`` (denoisers, samplers), ``decoder`` (a G-buffer decoder
    of :mod:`runtime.models.gbuffer_decoders`; default per ``make_gbuffer_decoder``), and the post-stages'
    parts (runtime/stages/): ``head``, ``edges``, ``level``, ``plane``, ``static``, ``gain``.
    ``buffer_batch``: buffers sampled together in one denoiser batch (1: one at a time, the smallest
    memory). ``guard(frames, height, width, what)``: refuses an input too large before any work (e.g.
    ``Renderer.check_size``). ``static_fraction``, ``floor_turns``, ``floor_plane_fits``, ``head_ran``,
    ``albedo_gains``: what the last call's post-stages did (the output's ``records`` say it too).
    """

    def __init__(self, bundle: Bundle, codec: LatentCodec, sampling: Sampling, decoder=None,
                 buffer_batch: int = len(GBUFFERS), timer: StageTimer | None = None,
                 guard: Callable[[int, int, int, str], None] | None = None):
        self.bundle, self.codec, self.sampling = bundle, codec, sampling
        self.timer = timer if timer is not None else codec.timer
        self.decoder = decoder if decoder is not None else make_gbuffer_decoder(codec, None, self.timer)
        self.buffer_batch = max(1, int(buffer_batch))
        self.guard = guard
        self.static = StaticScene()  # runtime/stages/temporal.py
        self.level, self.plane = LevelFloor(), FloorPlaneDepth()  # runtime/stages/ground.py
        self.head = MaterialHead(bundle)  # runtime/models/materials.py
        self.edges = EdgeRefine()  # runtime/stages/refine.py
        self.flow_filter = FlowFilter()  # runtime/stages/flow_filter.py
        self.gain = AlbedoGain()  # runtime/stages/albedo_gain.py
        self.static_fraction = self.floor_turns = self.floor_plane_fits = self.head_ran = self.albedo_gains = None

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
        (runtime/models/det_condition.py); otherwise the latent alone."""
        if not (det and self.bundle.det_pixel_channels):
            return cond
        from diffren.runtime.models.det_condition import det_pixel_cond

        with self.timer.stage("pixel condition"):
            return np.concatenate([cond, det_pixel_cond(rgb, self.bundle.pad_multiple)], axis=2)

    def post_stages(self) -> list:
        """The post-stages before the coverage, in order, each ``stage(buffers, ctx) -> (buffers, record)``
        (runtime/stages/base.py), made from the current parts (so a part swapped in is the one used)."""
        return [MirrorEnsemble(), MaterialHeadStage(self.head), FlowFilterStage(self.flow_filter),
                EdgeRefineStage(self.edges), LevelFloorStage(self.level, self.plane), StaticSceneStage(self.static),
                MultiViewDepthStage()]

    def __call__(self, rgb: np.ndarray, buffers: Iterable[str] = GBUFFERS, steps: int = 15, sampler: str = "euler",
                 seed: int = 0, *, alpha: np.ndarray | None = None, cameras=None, rgb_latent=None,
                 **options) -> dict[str, np.ndarray]:
        """:meth:`run` with the :class:`DecomposeOptions` as keywords; returns the buffers."""
        opts = DecomposeOptions(tuple(buffers), steps, sampler, seed, **options)
        return self.run(rgb, opts, alpha=alpha, cameras=cameras, rgb_latent=rgb_latent).buffers

    def check_inputs(self, rgb, options: DecomposeOptions, alpha=None, light: SourceLight | None = None):
        """What the options cannot do with this bundle and these inputs, refused before any work; returns
        (``rgb``, ``alpha``) as float32 frames."""
        if options.materials == "head" and not self.head.available:
            raise DiffrenError(f"{self.bundle.path}: bundle has no material head (material_head); use materials none")
        if options.materials == "head" and not all(b in options.sampled for b, _ in HEAD_READS):
            raise DiffrenError("materials head: the material head reads every buffer of the estimate; decompose "
                               f"all of {', '.join(b for b, _ in HEAD_READS)} (none declared constant)")
        if gain_mode(options.albedo_gain, light) == "env" and light is None:
            raise DiffrenError("--albedo-gain env needs the clip's own env map (clip.json \"env\")")
        shape = np.shape(rgb)
        if len(shape) == 4 and self.guard is not None:
            self.guard(shape[0], shape[1], shape[2], "rgb")
        rgb = check_frames("rgb", rgb, 3)
        if alpha is not None:
            alpha = check_frames("alpha", alpha, 1)
            if alpha.shape[:3] != rgb.shape[:3]:
                raise DiffrenError(f"alpha: shape {alpha.shape} does not match rgb {rgb.shape}")
        if options.estimator == "pixel" and not self.bundle.has_graph(PIXEL_INVERSE_GRAPH):
            raise DiffrenError(f"{self.bundle.path}: bundle has no full-resolution inverse network (pixel_inverse); "
                               "use --estimator latent")
        if options.estimator == "latent" and options.det and options.sampled and not self.bundle.has_graph(DET_GRAPH):
            raise DiffrenError(f"{self.bundle.path}: bundle has no deterministic model (inverse_unet_det)")
        return rgb, alpha

    def run(self, rgb: np.ndarray, options: DecomposeOptions | None = None, *, alpha: np.ndarray | None = None,
            cameras=None, light: SourceLight | None = None, rgb_latent=None) -> DecomposeOutput:
        """Decompose HDR frames ``rgb [F, H, W, 3]`` (``alpha [F, H, W, 1]``: a known coverage; ``cameras``:
        the clip's; ``light``: the one the frames were captured under, for the albedo gain; ``rgb_latent``:
        :meth:`encode_rgb` of these frames, reused)."""
        opts = options if options is not None else DecomposeOptions()
        if opts.estimator == "auto":
            opts = replace(opts, estimator=self.auto_estimator(opts.det))
        opts = replace(opts, ensemble=resolve_ensemble(opts.ensemble, opts.estimator))
        n0 = len(self.timer.records)
        # 1. check the inputs, before any work
        frames, alpha = self.check_inputs(rgb, opts, alpha, light)
        # 2. the frames at the reference exposure: what the networks (and a guided decoder) see
        k = self.exposure_factor(frames)
        seen = frames * np.float32(k) if k != 1.0 else frames
        #    and the cameras of the multi-view stages: the clip's where they move, else (footage) estimated
        records, geometry_cameras = {}, cameras
        if opts.poses == "estimate" and not cameras_have_baseline(cameras):
            with self.timer.stage("poses from the frames"):
                geometry_cameras, rec = FootagePoses()(seen, cameras)
            records[rec.key] = rec
        run = dict(sampled=opts.sampled, steps=opts.steps, sampler=opts.sampler, seed=opts.seed, det=opts.det,
                   estimator=opts.estimator, cameras=geometry_cameras)
        # 3. the networks' estimate (the pixel network with the clip's multi-view hint, computed once: a re-run
        #    on other frames, the mirror ensemble's, gets it transformed as its frames are), and the coverage
        #    from its normal where none is given
        hint = self._pixel_hint(seen, geometry_cameras) if opts.estimator == "pixel" and opts.sampled else None
        ctx = StageContext(seen, opts, self.timer, cameras, alpha_given=alpha is not None, frames=frames,
                           light=light, threads=self.bundle.threads, geometry_cameras=geometry_cameras,
                           estimate=lambda x, a, h=None: self._estimate(x, a, None, **run, hint=h), hint=hint)
        est, alpha_est = self._estimate(seen, alpha, rgb_latent, **run, hint=hint)
        buffers = with_alpha(est, alpha if alpha is not None else alpha_est)
        del est, alpha_est  # the stages' outputs replace them: one copy of the clip's buffers at a time
        # 4. the post-stages: mirror ensemble, material head, temporal filter, edge refinement, level floor,
        #    static scene, multi-view depth
        for stage in self.post_stages():
            buffers, rec = stage(buffers, ctx)
            if rec is not None:
                records[rec.key] = rec
        # 5. the declared constants, and every buffer premultiplied by the coverage
        buffers = self._finish(buffers, opts.known, frames.shape[:3])
        # 6. the albedo's gain from the frames' own light: the last stage
        buffers, rec = AlbedoGainStage(self.gain)(buffers, ctx)
        if rec is not None:
            records[rec.key] = rec
        out = DecomposeOutput(buffers, records, list(self.timer.records[n0:]), opts)
        self._remember(records)
        return out

    @staticmethod
    def _finish(buffers: dict, known: dict, size: tuple) -> dict:
        """The constants added, GBUFFERS order, the coverage imposed (:func:`apply_coverage`), all finite."""
        est, alpha = split_alpha(buffers)
        for b, v in known.items():  # known buffers: no pass
            est[b] = np.broadcast_to(v, (*size, len(BUFFER_CHANNELS[b]))).astype(np.float32)
        out = {b: est[b] for b in GBUFFERS if b in est}
        if alpha is not None:
            for b, v in out.items():
                apply_coverage(b, v, alpha)
            out["alpha"] = alpha
        for b, v in out.items():
            finite(f"decompose {b}", v)
        return out

    def _remember(self, records: dict) -> None:
        """The last call's records as attributes (the Python API before :class:`DecomposeOutput`)."""
        floor, static, gain = records.get("level_floor"), records.get("static_scene"), records.get("albedo_gain")
        self.static_fraction = static.still_fraction if static is not None else None
        self.floor_turns = floor.turns if floor is not None else None
        self.floor_plane_fits = floor.plane_fits if floor is not None else None
        self.head_ran = "materials" in records
        self.albedo_gains = gain.gains if gain is not None else None

    def auto_estimator(self, det: bool = True) -> str:
        """What ``estimator="auto"`` runs with this bundle: for a one-pass (``det``) decomposition "pixel"
        where it has the ``pixel_inverse`` graph (object normals and relighting better on the v3 held-out
        split: results/inverse_estimators.md), else "latent"; a sampled decomposition (steps, a quality)
        is the latent diffusion model's."""
        return "pixel" if det and self.bundle.has_graph(PIXEL_INVERSE_GRAPH) else "latent"

    def _estimate(self, rgb: np.ndarray, alpha: np.ndarray | None, rgb_latent, sampled: list[str], steps: int,
                  sampler: str, seed: int, det: bool, estimator: str = "latent",
                  cameras=None, hint=None) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """One pass of the networks over exposure-normalised frames ``rgb``: the ``sampled`` buffers
        decoded (the clip convention, before coverage) and, where no ``alpha`` is given, the coverage
        estimated (the latent path: from the decoded normal, when it is sampled; else None)."""
        F, H, W = rgb.shape[:3]
        out: dict[str, np.ndarray] = {}
        if not sampled:
            return out, None
        if estimator == "pixel":
            return self._estimate_pixel(rgb, alpha, sampled, cameras, hint)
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

    def _pixel_hint(self, rgb: np.ndarray, cameras) -> tuple[np.ndarray, np.ndarray] | None:
        """The pixel network's geometry hint channels (depth, confidence ``[F, H, W]``): runtime/stages/multiview.py's
        depth of these frames where ``cameras`` move (as the campaign trains it: train/inverse_campaign.py
        ``clip_hint``), else None."""
        if cameras is None:
            return None
        from diffren.runtime.stages.multiview import MultiViewDepth

        with self.timer.stage("pixel inverse: multi-view hint"):
            depth_hint, _ = MultiViewDepth()(rgb, cameras)
        return None if depth_hint is None else depth_hint.network_hint()

    def _estimate_pixel(self, rgb: np.ndarray, alpha, sampled: list[str], cameras, hint=None):
        """The full-resolution network's pass (runtime/models/pixel_estimator.py): the sampled buffers and,
        where no ``alpha`` is given, its coverage (hardened at the bundle's ``coverage_threshold``). ``hint``: the
        geometry hint channels of these frames (:meth:`_pixel_hint`; None: no hint)."""
        from diffren.runtime.geometry import camera_fovs
        from diffren.runtime.models.pixel_estimator import PixelInverseEstimator, coverage_threshold

        channels = (None, None) if hint is None else hint
        est = PixelInverseEstimator(self.bundle, self.sampling.window, self.timer)(
            rgb, camera_fovs(cameras, len(rgb)), *channels)
        out = {b: est[b] for b in sampled}
        cut = coverage_threshold(self.bundle)
        return out, (None if alpha is not None else (est["alpha"] > cut).astype(np.float32))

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


__all__ = ("CONSTANT_BUFFERS", "RELATIVE_DEPTH", "RECORD_ORDER", "parse_constants", "apply_coverage", "Decompose",
           "DecomposeOptions", "DecomposeOutput")
