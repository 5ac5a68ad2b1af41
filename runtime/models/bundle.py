"""The model bundle (DESIGN §3.4): ONNX graphs + manifest.json, run on onnxruntime's CPU provider.

``load_bundle(dir)`` checks the manifest (format versions, the constants the runtime
needs, every graph file's sha256, graph I/O names against :mod:`runtime.contract`) and
refuses a bad bundle with one :class:`BundleError` line naming the file. Sessions are
created lazily, on the first run of each graph, with deliberate options:

* ``intra_op_num_threads`` = ``threads`` (default ``os.cpu_count()``), ``inter_op`` = 1
  (the graphs are one chain of ops; parallel branches buy nothing);
* ``session.intra_op.allow_spinning = 0``: numpy works between ``run()`` calls (the
  sampler arithmetic, the env encodings), and a spinning pool would steal those cores;
* ``ORT_ENABLE_ALL`` graph optimisation, optionally cached: with ``cache_dir`` the
  optimised graph is saved once as ``<cache_dir>/<sha256>-<ort version>-<machine>.onnx``
  (never inside the bundle; keyed by the graph's checksum, so a changed graph never
  meets a stale cache, and by the CPU's feature flags) and later sessions load it with
  optimisation switched off. Measured on the tiny test bundle: creating all five sessions
  takes ~1.0 s uncached, ~0.18 s from the cache.

Measured and *not* adopted (tiny bundle, inverse_unet on [1, 8, 4, 16, 16], 2 threads, on
a 2-core machine busy with training, so ±10 %): free-dimension overrides (B = 1, or B, F,
h, w all fixed: 11.1 / 11.1 ms vs 10.8 ms dynamic) and IO binding with a preallocated
output (10.7 ms) change nothing measurable — onnxruntime already wraps contiguous numpy
inputs without a copy, and the shape arithmetic the overrides would fold is not where the
time goes. ``diffren bench`` re-measures both on any bundle (its "session tuning" table).

Precision (``load_bundle(..., precision=…)``): "fp32" (the graphs themselves), "fp16w"
(fp16-stored weights, Cast to fp32 and folded by onnxruntime at session creation: fp32
compute, half the file) or "int8" (static QDQ), as written by export/precision.py and
listed per graph under ``variants`` in the manifest; also a mapping graph → precision.
A graph without the asked variant runs in fp32 and the fallback is noted in
``Bundle.notes``. Every file that will be loaded is sha256-checked.

Every run is counted and timed per graph (``Bundle.stats``): the pipeline's encode-once
guarantees are tested on these counts, and ``diffren demo`` prints the timings.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from diffren.runtime import __version__, contract
from diffren.runtime.errors import BundleError
from diffren.runtime.io.formats import CLIP_FORMAT, GBUFFERS

#: Where the default bundle ships (DESIGN §3.4: the main job runs with no training).
DEFAULT_BUNDLE = Path(__file__).resolve().parents[1] / "assets" / "bundle"
MANIFEST = "manifest.json"
#: Optional graphs (runtime/contract.py): det. one-step inverse model, tiny VAE.
OPTIONAL_GRAPHS = tuple(contract.OPTIONAL_GRAPHS)
#: Graph precisions (export/precision.py writes the variants; "fp32" is the graph itself).
PRECISIONS = ("fp32", "fp16w", "int8")
#: Manifest keys the runtime reads (each must be present).
_REQUIRED_KEYS = (
    "format", "clip_format", "latent_scale", "sigma_data", "sigma_min", "sigma_max", "rho",
    "gbuffers", "env_levels", "graphs",
)
_ORT_TYPES = {
    "tensor(float)": np.float32,
    "tensor(float16)": np.float16,
    "tensor(double)": np.float64,
    "tensor(int64)": np.int64,
    "tensor(int32)": np.int32,
}


@dataclass
class GraphStats:
    """Runs and seconds spent in ``session.run`` of one graph (session creation excluded)."""

    runs: int = 0
    seconds: float = 0.0
    #: input shapes of every run, in order (name → shape); tests read them (e.g. padding)
    shapes: list = field(default_factory=list)

    @property
    def items(self) -> int:
        """Batch items over all runs (the leading dimension of the first input of each run):
        network evaluations for a denoiser, images for a VAE graph."""
        return sum((next(iter(s.values()), None) or (1,))[0] for s in self.shapes)


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


class Bundle:
    """A checked model bundle; graphs run through :meth:`run`. Build it with :func:`load_bundle`."""

    def __init__(self, path: Path, manifest: dict, threads: int | None = None, cache_dir: Path | None = None,
                 entries: dict[str, dict] | None = None, notes: list[str] | None = None, engine: str = "onnxruntime"):
        from diffren.runtime.models.openvino_engine import ENGINES

        if engine not in ENGINES:
            raise BundleError(f"unknown engine '{engine}'; choose one of {', '.join(ENGINES)}")
        #: what runs the graphs: "onnxruntime" (CPU provider) or an OpenVINO engine (runtime/openvino_engine.py)
        self.engine = engine
        self.path = path
        self.manifest = manifest
        #: graph name → the manifest entry actually loaded (fp32 entry or one of its variants)
        self.entries: dict[str, dict] = dict(entries) if entries is not None else dict(manifest["graphs"])
        #: precision fallbacks and similar remarks made at load time (one line each)
        self.notes: list[str] = list(notes or [])
        self.threads = int(threads) if threads else (os.cpu_count() or 1)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.stats: dict[str, GraphStats] = defaultdict(GraphStats)
        self._sessions: dict[str, object] = {}
        self._lock = threading.Lock()

    # ---------------------------------------------------------------- constants

    @property
    def latent_scale(self) -> float:
        return float(self.manifest["latent_scale"])

    @property
    def sigma_min(self) -> float:
        return float(self.manifest["sigma_min"])

    @property
    def sigma_max(self) -> float:
        return float(self.manifest["sigma_max"])

    @property
    def rho(self) -> float:
        return float(self.manifest["rho"])

    @property
    def sigma_data(self) -> float:
        return float(self.manifest["sigma_data"])

    @property
    def sigma_det(self) -> float:
        from diffren.runtime.diffusion.edm import SIGMA_DET

        return float(self.manifest.get("sigma_det", SIGMA_DET))

    @property
    def det_pixel_channels(self) -> int:
        """Channels of the full-resolution pixel condition the det. inverse UNet reads after the RGB
        latent (manifest ``det_pixel_channels``; runtime/guided.py det_pixel_cond); 0: none (older bundles)."""
        n = int(self.manifest.get("det_pixel_channels", 0))
        if n not in (0, contract.DET_PIXEL_CHANNELS):
            raise BundleError(f"{self.path}: its det. model reads {n} pixel channels; this runtime makes "
                              f"{contract.DET_PIXEL_CHANNELS} (runtime/guided.py det_pixel_cond)")
        return n

    @property
    def env_levels(self) -> int:
        """Number of UNet resolution levels (= env-encoder feature levels)."""
        return int(self.manifest["env_levels"])

    @property
    def pad_multiple(self) -> int:
        """Frame sizes must be multiples of this: 8 (VAE) × 2^(levels − 1) (UNet downsampling)."""
        return contract.VAE_DOWNSAMPLE * 2 ** (self.env_levels - 1)

    def has_graph(self, name: str) -> bool:
        return name in self.manifest["graphs"]

    def graph_file(self, name: str) -> Path:
        try:
            return self.path / self.entries[name]["file"]
        except KeyError:
            raise BundleError(f"{self.path / MANIFEST}: bundle has no graph '{name}'") from None

    def graph_precision(self, name: str) -> str:
        """Precision of the graph file loaded for ``name`` ("fp32", "fp16w", "int8")."""
        return str(self.entries.get(name, {}).get("precision", "fp32"))

    @property
    def precisions(self) -> dict[str, str]:
        return {n: self.graph_precision(n) for n in self.entries}

    # ---------------------------------------------------------------- sessions

    def session_options(self):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = self.threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.log_severity_level = 3  # warnings from ORT are not the user's business
        return so

    def _cache_path(self, name: str) -> Path | None:
        if self.cache_dir is None:
            return None
        import onnxruntime as ort

        sha = self.entries[name]["sha256"]
        return self.cache_dir / f"{sha}-ort{ort.__version__}-{platform.machine()}-{_cpu_fingerprint()}-opt.onnx"

    def session(self, name: str):
        """The InferenceSession of graph ``name`` (created on first use, CPU provider only)."""
        with self._lock:
            sess = self._sessions.get(name)
            if sess is None:
                sess = self._make_session(name)
                self._sessions[name] = sess
            return sess

    def _make_session(self, name: str):
        path = self.graph_file(name)
        if self.engine != "onnxruntime":
            from diffren.runtime.models.openvino_engine import ENGINES, OpenVINOSession

            return self._check_io(name, path, OpenVINOSession(path, self.threads, ENGINES[self.engine]))
        import onnxruntime as ort

        so = self.session_options()
        cached = self._cache_path(name)
        model = path
        if cached is not None and cached.is_file():
            model = cached  # already optimised for this machine type
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        elif cached is not None:
            try:
                cached.parent.mkdir(parents=True, exist_ok=True)
                tmp = cached.with_name(f".{cached.name}.tmp-{os.getpid()}")
                so.optimized_model_filepath = str(tmp)
            except OSError:
                cached = None  # an unwritable cache is not an error; run uncached
        try:
            sess = ort.InferenceSession(str(model), sess_options=so, providers=["CPUExecutionProvider"])
        except Exception as e:  # ORT raises its own Fail/InvalidGraph types
            raise BundleError(f"{path}: onnxruntime cannot load graph '{name}' ({_first_line(e)})") from None
        if cached is not None and model == path:
            tmp = Path(so.optimized_model_filepath)
            if tmp.is_file():
                os.replace(tmp, cached)
        return self._check_io(name, path, sess)

    def _check_io(self, name: str, path: Path, sess):
        """``sess`` if its input / output names are the contract's for graph ``name``."""
        expect_in = set(contract.graph_inputs(_contract_name(name), self.env_levels))
        expect_out = set(contract.graph_outputs(_contract_name(name), self.env_levels))
        got_in = {i.name for i in sess.get_inputs()}
        got_out = {o.name for o in sess.get_outputs()}
        if got_in != expect_in or not expect_out <= got_out:
            raise BundleError(
                f"{path}: graph '{name}' has inputs {sorted(got_in)} / outputs {sorted(got_out)}, the contract "
                f"(runtime/contract.py) wants {sorted(expect_in)} / {sorted(expect_out)}"
            )
        return sess

    def run(self, name: str, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run graph ``name``; inputs are cast to the graph's dtypes, outputs returned by name."""
        sess = self.session(name)
        cast = {}
        for i in sess.get_inputs():
            if i.name not in feeds:
                raise BundleError(f"{self.graph_file(name)}: graph '{name}' input '{i.name}' was not fed")
            dt = _ORT_TYPES.get(i.type)
            if dt is None:
                raise BundleError(f"{self.graph_file(name)}: graph '{name}' input '{i.name}' has unsupported type {i.type}")
            cast[i.name] = np.ascontiguousarray(feeds[i.name], dtype=dt)
        names = [o.name for o in sess.get_outputs()]
        t0 = time.perf_counter()
        try:
            outs = sess.run(names, cast)
        except Exception as e:
            shapes = ", ".join(f"{k}{list(v.shape)}" for k, v in cast.items())
            raise BundleError(f"{self.graph_file(name)}: running graph '{name}' on {shapes} failed ({_first_line(e)})") from None
        st = self.stats[name]
        st.runs += 1
        st.seconds += time.perf_counter() - t0
        st.shapes.append({k: tuple(v.shape) for k, v in cast.items()})
        return dict(zip(names, outs))

    def reset_stats(self) -> None:
        self.stats.clear()

    def __repr__(self) -> str:
        prec = sorted(set(self.precisions.values()))
        return (f"Bundle({str(self.path)!r}, graphs={sorted(self.manifest['graphs'])}, threads={self.threads}, "
                f"precision={'/'.join(prec)})")


def _check_int8_exact(vpath: Path, name: str, v: dict) -> None:
    """Refuse an int8 variant whose weights would saturate onnxruntime's int8 kernels here
    (8-bit weights on an x86 CPU without VNNI / AMX: runtime/cpu.py)."""
    from diffren.runtime.cpu import int8_weights_exact

    bits = int(v.get("weight_bits", 8))
    if not int8_weights_exact(bits):
        raise BundleError(f"{vpath}: the int8 variant of '{name}' has {bits}-bit weights, which onnxruntime's "
                          f"int8 kernels saturate on this CPU (no AVX-512 VNNI / AVX-VNNI / AMX); use "
                          f"--precision fp16w, or re-export int8 with 7-bit weights (`diffren export --precision int8`)")


def _cpu_fingerprint() -> str:
    """8 hex digits of the CPU's feature flags: an optimised graph may hold kernels chosen for
    this instruction set (AVX2 / AVX-512 / AMX), so a cache shared between machines must not mix them."""
    flags = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    flags = line
                    break
    except OSError:
        pass
    return hashlib.sha256(flags.encode()).hexdigest()[:8]


def _contract_name(name: str) -> str:
    return contract.base_graph(name)


def _first_line(e: BaseException) -> str:
    s = str(e).strip().splitlines()
    return (s[-1] if s else type(e).__name__)[:300]


def load_bundle(path: str | os.PathLike | None = None, threads: int | None = None,
                cache_dir: str | os.PathLike | None = None, precision: str | dict = "fp32",
                engine: str = "onnxruntime") -> Bundle:
    """Read and check a bundle directory (default: the shipped ``runtime/assets/bundle``).

    Refuses, with a :class:`BundleError` naming the file: a missing directory, manifest or
    graph; a manifest of another format / clip format version; missing constants; a graph
    (or the precision variant chosen for it) whose sha256 differs from the manifest's.
    ``precision``: one of :data:`PRECISIONS` for every graph, or a mapping graph → precision
    (graphs not named, or named ``"default"``'s value, run fp32); a graph without that
    variant falls back to fp32 with a line in ``Bundle.notes``. Sessions are not created here.
    ``engine``: "onnxruntime" (default), "openvino" or "openvino-bf16" (runtime/openvino_engine.py;
    needs the openvino package, checked here).
    """
    per_graph = _check_engine_precision(engine, precision)
    path, mpath, manifest = _read_manifest(path)
    _check_manifest(manifest, mpath)
    graphs = manifest["graphs"]
    _check_graphs(graphs, path, mpath)
    entries, notes = _choose_variants(graphs, per_graph, path, mpath)
    return Bundle(path, manifest, threads=threads, cache_dir=Path(cache_dir) if cache_dir else None,
                  entries=entries, notes=notes, engine=engine)


def _check_engine_precision(engine: str, precision) -> dict[str, str]:
    """The engine checked (openvino importable where asked for); the precision as graph → precision."""
    from diffren.runtime.models.openvino_engine import ENGINES, openvino_module

    if engine not in ENGINES:
        raise BundleError(f"unknown engine '{engine}'; choose one of {', '.join(ENGINES)}")
    if engine != "onnxruntime":
        openvino_module()
    if isinstance(precision, dict):
        per_graph = {str(k): str(v) for k, v in precision.items()}
    else:
        per_graph = {"default": str(precision)}
    for p in per_graph.values():
        if p not in PRECISIONS:
            raise BundleError(f"unknown precision '{p}'; choose one of {', '.join(PRECISIONS)}")
    return per_graph


def _read_manifest(path) -> tuple[Path, Path, dict]:
    """(the bundle directory, its manifest's path, the manifest) of ``path`` (None: the shipped bundle)."""
    default = path is None
    path = Path(path) if path is not None else DEFAULT_BUNDLE
    mpath = path / MANIFEST
    if not path.is_dir():
        if default:
            raise BundleError(f"{path}: the default model bundle is not installed (pass --bundle DIR)")
        raise BundleError(f"{path}: model bundle directory not found")
    if not mpath.is_file():
        raise BundleError(f"{mpath}: missing (a model bundle needs manifest.json)")
    try:
        manifest = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BundleError(f"{mpath}: not valid JSON ({e})") from None
    if not isinstance(manifest, dict):
        raise BundleError(f"{mpath}: expected a JSON object")
    return path, mpath, manifest


def _check_manifest(manifest: dict, mpath: Path) -> None:
    """The manifest's formats, required keys, G-buffers and constants (EDM's σ_data the runtime's own)."""
    fmt = manifest.get("format")
    if fmt != contract.BUNDLE_FORMAT:
        raise BundleError(f"{mpath}: bundle format '{fmt}' is not supported (this runtime {__version__} "
                          f"reads '{contract.BUNDLE_FORMAT}')")
    cfmt = manifest.get("clip_format")
    if cfmt != CLIP_FORMAT:
        raise BundleError(f"{mpath}: bundle was built for clip format '{cfmt}', this runtime reads '{CLIP_FORMAT}'")
    missing = [k for k in _REQUIRED_KEYS if k not in manifest]
    if missing:
        raise BundleError(f"{mpath}: manifest lacks {', '.join(missing)}")
    if list(manifest["gbuffers"]) != list(GBUFFERS):
        raise BundleError(f"{mpath}: bundle's G-buffers {manifest['gbuffers']} differ from the runtime's {list(GBUFFERS)}")
    try:
        for k in ("latent_scale", "sigma_data", "sigma_min", "sigma_max", "rho"):
            v = float(manifest[k])
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"{k} = {manifest[k]!r}")
        from diffren.runtime.diffusion.edm import SIGMA_DATA

        if abs(float(manifest["sigma_data"]) - SIGMA_DATA) > 1e-9:
            raise ValueError(f"sigma_data = {manifest['sigma_data']!r}, the runtime's EDM preconditioning uses {SIGMA_DATA}")
        if int(manifest["env_levels"]) < 1:
            raise ValueError(f"env_levels = {manifest['env_levels']!r}")
    except (TypeError, ValueError) as e:
        raise BundleError(f"{mpath}: bad constant ({e})") from None


def _check_graphs(graphs, path: Path, mpath: Path) -> None:
    """Every graph the runtime needs listed, and every graph it uses present with the manifest's sha256."""
    if not isinstance(graphs, dict):
        raise BundleError(f"{mpath}: 'graphs' must map graph names to entries")
    for name in contract.GRAPH_NAMES:
        if name not in graphs:
            raise BundleError(f"{mpath}: manifest lists no graph '{name}'")
    for name, g in graphs.items():
        if name not in contract.GRAPH_NAMES and name not in OPTIONAL_GRAPHS:
            continue  # a graph this runtime does not use (e.g. a precision variant): not checked
        if not isinstance(g, dict) or "file" not in g or "sha256" not in g:
            raise BundleError(f"{mpath}: graph '{name}' needs 'file' and 'sha256'")
        gpath = path / g["file"]
        if not gpath.is_file():
            raise BundleError(f"{gpath}: graph '{name}' listed in the manifest is missing")
        digest = sha256_file(gpath)
        if digest != str(g["sha256"]).lower():
            raise BundleError(f"{gpath}: sha256 {digest[:12]}… does not match the manifest's "
                              f"{str(g['sha256'])[:12]}… (file changed or corrupt)")


def _choose_variants(graphs: dict, per_graph: dict, path: Path, mpath: Path) -> tuple[dict, list]:
    """(graph → the manifest entry it runs: the precision variant asked for, checked, or the graph itself,
    the notes of graphs that fall back to fp32)."""
    entries, notes = {}, []
    for name, g in graphs.items():
        if name not in contract.GRAPH_NAMES and name not in OPTIONAL_GRAPHS:
            continue
        want = per_graph.get(name, per_graph.get("default", "fp32"))
        entries[name] = g
        if want == "fp32" or want == g.get("precision"):  # fp32 = the graph itself (fp16w storage included)
            continue
        variants = g.get("variants") or {}
        v = variants.get(want) if isinstance(variants, dict) else None
        if v is None:
            if not (want == "int8" and g.get("int8_excluded")):  # kept float by design: no note
                notes.append(f"graph '{name}' has no {want} variant in {mpath}; running it in fp32")
            continue
        if not isinstance(v, dict) or "file" not in v or "sha256" not in v:
            raise BundleError(f"{mpath}: graph '{name}' variant '{want}' needs 'file' and 'sha256'")
        vpath = path / v["file"]
        if not vpath.is_file():
            raise BundleError(f"{vpath}: {want} variant of graph '{name}' listed in the manifest is missing")
        digest = sha256_file(vpath)
        if digest != str(v["sha256"]).lower():
            raise BundleError(f"{vpath}: sha256 {digest[:12]}… does not match the manifest's "
                              f"{str(v['sha256'])[:12]}… ({want} variant of '{name}' changed or corrupt)")
        if want == "int8":
            _check_int8_exact(vpath, name, v)
        entries[name] = {**v, "precision": v.get("precision", want), "inputs": g.get("inputs"),
                         "outputs": g.get("outputs")}
    return entries, notes
