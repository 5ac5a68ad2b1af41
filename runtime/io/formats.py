"""Interchange formats (DESIGN §3, contract): clip directories, frame EXRs, env maps.

The one reader/writer used by synth (writing ground truth), train (reading data) and the
runtime (reading user clips, writing results). Arrays are float32, channels last:
a buffer of a clip is ``[F, H, W, C]``; an env map is ``[H, W, 3]`` (width = 2 × height).

Errors a user can cause (missing file or channel, NaN/Inf, corrupt EXR, size mismatch)
raise :class:`ClipError` naming the file and the problem. Writers write to a temporary
name and rename, so a failed write leaves no partial output.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from diffren.runtime.errors import ClipError

CLIP_FORMAT = "diffren-clip/1"

#: Buffer name → its EXR channel names (DESIGN §3.2), in channel order.
BUFFER_CHANNELS: dict[str, tuple[str, ...]] = {
    "rgb": ("R", "G", "B"),
    "alpha": ("A",),
    "albedo": ("albedo.R", "albedo.G", "albedo.B"),
    "normal": ("normal.X", "normal.Y", "normal.Z"),
    "depth": ("Z",),
    "roughness": ("roughness.Y",),
    "metallic": ("metallic.Y",),
}
#: The five G-buffers in the order every model and graph uses (domain index = position).
GBUFFERS: tuple[str, ...] = ("albedo", "normal", "depth", "roughness", "metallic")
#: Buffers stored as half floats; the rest (radiance, depth) as float32 for range.
_HALF_BUFFERS = {"albedo", "normal", "roughness", "metallic", "alpha"}


# --------------------------------------------------------------------------- EXR


def _exr_module():
    import OpenEXR  # imported lazily: a clear error if the binding is broken

    return OpenEXR


def read_exr(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read every channel of a scanline EXR as float32 ``[H, W]`` arrays, by channel name.

    Accepts both spellings the OpenEXR 3 binding produces (grouped ``RGBA``/``albedo`` or
    one array per name) by always asking for separate channels.
    """
    path = Path(path)
    if not path.is_file():
        raise ClipError(f"{path}: file not found")
    OpenEXR = _exr_module()
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            chans = {name: np.asarray(ch.pixels, dtype=np.float32) for name, ch in f.channels().items()}
    except Exception as e:  # the binding raises RuntimeError/OSError on truncated files
        raise ClipError(f"{path}: not a readable OpenEXR file ({type(e).__name__}: {e})") from None
    if not chans:
        raise ClipError(f"{path}: EXR file holds no channels")
    shapes = {a.shape for a in chans.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ClipError(f"{path}: channels have inconsistent shapes {sorted(shapes)}")
    return chans


def _exr_group(name: str) -> str:
    """The layer OpenEXR's default reader groups a channel into: the text before the last
    '.' (``albedo.R`` → ``albedo``), and one root layer for ``R, G, B, A``."""
    return name.rsplit(".", 1)[0] if "." in name else ("" if name in ("R", "G", "B", "A") else name)


def _coherent_half(channels, half: set[str]) -> set[str]:
    """``half`` restricted to layers whose channels are *all* half: OpenEXR.File(path) with its
    default grouping refuses to coalesce a layer of mixed pixel types ("cannot coalesce channels
    into RGBA"), so a layer with any float32 channel is stored float32 throughout."""
    full = {_exr_group(n) for n in channels if n not in half}
    return {n for n in half if _exr_group(n) not in full}


def write_exr(path: str | os.PathLike, channels: dict[str, np.ndarray], half: set[str] | None = None) -> None:
    """Write ``[H, W]`` arrays as one ZIP-compressed scanline EXR (atomically).

    ``half``: channel names stored as float16 (others as float32); a layer (``albedo.*``, or
    the root ``R, G, B, A``) that mixes both is stored float32 (:func:`_coherent_half`).
    """
    path = Path(path)
    OpenEXR = _exr_module()
    half = half or set()
    data = {}
    for name, a in channels.items():
        a = np.asarray(a)
        if a.ndim != 2:
            raise ValueError(f"channel {name}: expected [H, W], got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{path}: channel {name} holds NaN/Inf; refusing to write it")
        data[name] = a
    half = _coherent_half(data, half)
    for name, a in data.items():
        data[name] = np.ascontiguousarray(a, dtype=np.float16 if name in half else np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with OpenEXR.File(header, data) as f:
            f.write(str(tmp))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


# --------------------------------------------------------------------------- env maps


def read_env(path: str | os.PathLike) -> np.ndarray:
    """Read an equirectangular HDR env map (``.exr`` or ``.hdr``) as float32 ``[H, W, 3]``."""
    path = Path(path)
    if not path.is_file():
        raise ClipError(f"{path}: env map not found")
    suffix = path.suffix.lower()
    if suffix == ".exr":
        ch = read_exr(path)
        if all(c in ch for c in "RGB"):
            env = np.stack([ch["R"], ch["G"], ch["B"]], axis=-1)
        elif "Y" in ch:
            env = np.repeat(ch["Y"][..., None], 3, axis=-1)
        else:
            raise ClipError(f"{path}: env map needs channels R,G,B (or Y); found {sorted(ch)}")
    elif suffix == ".hdr":
        import cv2

        bgr = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_COLOR)
        if bgr is None:
            raise ClipError(f"{path}: not a readable Radiance .hdr file")
        env = np.ascontiguousarray(bgr[..., ::-1], dtype=np.float32)
    else:
        raise ClipError(f"{path}: env map must be .exr or .hdr, not '{suffix}' (an LDR panorama, .png or .jpg: "
                        f"runtime.shading.envcontrols.read_env_any)")
    if env.shape[0] < 2 or env.shape[1] < 2:
        raise ClipError(f"{path}: env map of size {env.shape[1]}x{env.shape[0]} is too small")
    if not np.all(np.isfinite(env)):
        raise ClipError(f"{path}: env map holds NaN/Inf values")
    if np.any(env < 0):
        raise ClipError(f"{path}: env map holds negative radiance (min {env.min():.3g})")
    return env


def write_env(path: str | os.PathLike, env: np.ndarray) -> None:
    """Write an env map ``[H, W, 3]`` as float32 EXR (or ``.hdr`` by suffix), atomically."""
    path = Path(path)
    env = np.asarray(env, dtype=np.float32)
    if path.suffix.lower() == ".hdr":
        import cv2

        tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.hdr")
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(env[..., ::-1])):
            raise ClipError(f"{path}: could not write .hdr")
        os.replace(tmp, path)
        return
    write_exr(path, {"R": env[..., 0], "G": env[..., 1], "B": env[..., 2]})


# --------------------------------------------------------------------------- clips


@dataclass
class Camera:
    fov_y_deg: float
    cam_to_world: np.ndarray  # [4, 4], OpenGL camera (looks down −Z, +Y up)

    def to_json(self) -> dict:
        return {"fov_y_deg": float(self.fov_y_deg), "cam_to_world": np.asarray(self.cam_to_world, float).tolist()}


@dataclass
class Clip:
    """A clip in memory. ``buffers[name]`` is float32 ``[F, H, W, C]`` (see BUFFER_CHANNELS)."""

    buffers: dict[str, np.ndarray]
    cameras: list[Camera]
    fps: float = 8.0
    env: np.ndarray | None = None  # [He, We, 3] linear HDR, world space
    env_to_world: np.ndarray | None = None  # [F, 3, 3] or None (identity)
    meta: dict = field(default_factory=dict)  # extra clip.json keys, kept on round trip
    path: Path | None = None

    @property
    def frames(self) -> int:
        return next(iter(self.buffers.values())).shape[0]

    @property
    def height(self) -> int:
        return next(iter(self.buffers.values())).shape[1]

    @property
    def width(self) -> int:
        return next(iter(self.buffers.values())).shape[2]

    def require(self, *names: str) -> None:
        """Raise a clear error naming the missing channels if the clip lacks a buffer."""
        for name in names:
            if name not in self.buffers:
                where = self.path or "clip"
                raise ClipError(
                    f"{where}: buffer '{name}' (EXR channels {','.join(BUFFER_CHANNELS[name])}) "
                    f"is missing; the clip has {','.join(sorted(self.buffers)) or 'no buffers'}"
                )

    def env_rotation(self, f: int) -> np.ndarray:
        """env_to_world rotation of frame ``f`` (identity if the clip has none)."""
        if self.env_to_world is None:
            return np.eye(3)
        return np.asarray(self.env_to_world[f], dtype=np.float64)


def _frame_name(i: int) -> str:
    return f"frame_{i:04d}.exr"


def read_clip(path: str | os.PathLike, buffers: tuple[str, ...] | None = None, load_env: bool = True) -> Clip:
    """Read a clip directory (DESIGN §3.1). ``buffers``: read only these (default: all present).

    Every frame must carry the same channels and size; values must be finite.
    """
    path = Path(path)
    meta_path = path / "clip.json"
    if not path.is_dir():
        raise ClipError(f"{path}: not a clip directory (a folder with clip.json and frame_*.exr)")
    if not meta_path.is_file():
        raise ClipError(f"{meta_path}: missing (a clip directory needs clip.json)")
    meta, n_frames, width, height, fps = _read_clip_meta(meta_path)
    bufs = _read_frames(path, n_frames, width, height, buffers)
    cameras = _read_cameras(meta, meta_path, n_frames)
    env = None
    env_name = meta.get("env")
    if env_name is not None and not isinstance(env_name, str):
        raise ClipError(f"{meta_path}: 'env' must be a file name, got {type(env_name).__name__}")
    if load_env and env_name:
        env = read_env(path / env_name)
    e2w = None
    if meta.get("env_to_world") is not None:
        e2w = _meta_array(meta["env_to_world"], (n_frames, 3, 3), f"{meta_path}: env_to_world")
    known = {"format", "width", "height", "frames", "fps", "cameras", "env", "env_to_world"}
    extra = {k: v for k, v in meta.items() if k not in known}
    return Clip(bufs, cameras, fps, env, e2w, extra, path)


def _read_clip_meta(meta_path: Path) -> tuple[dict, int, int, int, float]:
    """(clip.json, frames, width, height, fps), checked."""
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ClipError(f"{meta_path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise ClipError(f"{meta_path}: expected a JSON object")
    fmt = meta.get("format")
    if fmt != CLIP_FORMAT:
        raise ClipError(f"{meta_path}: format '{fmt}' is not supported (expected '{CLIP_FORMAT}')")
    n_frames, width, height = (_meta_int(meta, k, meta_path) for k in ("frames", "width", "height"))
    if n_frames < 1:
        raise ClipError(f"{meta_path}: clip has no frames")
    return meta, n_frames, width, height, _meta_number(meta, "fps", meta_path, default=8.0)


def _read_frames(path: Path, n_frames: int, width: int, height: int,
                 buffers: tuple[str, ...] | None) -> dict[str, np.ndarray]:
    """The frame EXRs of a clip directory → buffer → ``[F, H, W, C]`` (``buffers``: only these, all required)."""
    per_buffer: dict[str, list[np.ndarray]] = {}
    for i in range(n_frames):
        fpath = path / _frame_name(i)
        ch = read_exr(fpath)
        h, w = next(iter(ch.values())).shape
        if (w, h) != (width, height):
            raise ClipError(f"{fpath}: frame is {w}x{h}, clip.json says {width}x{height}")
        present = {b for b, names in BUFFER_CHANNELS.items() if all(c in ch for c in names)}
        wanted = set(buffers) if buffers is not None else present
        if i == 0:
            first = present
        elif present != first:
            raise ClipError(f"{fpath}: has buffers {sorted(present)}, frame 0 has {sorted(first)}")
        for b in sorted(wanted & present):
            arr = np.stack([ch[c] for c in BUFFER_CHANNELS[b]], axis=-1)
            if not np.all(np.isfinite(arr)):
                bad = [c for c in BUFFER_CHANNELS[b] if not np.all(np.isfinite(ch[c]))]
                raise ClipError(f"{fpath}: channel {','.join(bad)} holds NaN/Inf values")
            per_buffer.setdefault(b, []).append(arr)
    bufs = {b: np.stack(v, axis=0) for b, v in per_buffer.items()}
    if buffers is not None:
        missing = [b for b in buffers if b not in bufs]
        if missing:
            b = missing[0]
            raise ClipError(
                f"{path / _frame_name(0)}: buffer '{b}' (EXR channels {','.join(BUFFER_CHANNELS[b])}) is missing"
            )
    if not bufs:
        raise ClipError(f"{path / _frame_name(0)}: holds none of the clip channels {sorted(BUFFER_CHANNELS)}")
    return bufs


def _read_cameras(meta: dict, meta_path: Path, n_frames: int) -> list[Camera]:
    """clip.json's cameras: none (identity, fov_y 40°), one for every frame, or one per frame."""
    cams_json = meta.get("cameras") or []
    if not isinstance(cams_json, list) or not all(isinstance(c, dict) for c in cams_json):
        raise ClipError(f"{meta_path}: 'cameras' must be a list of objects")
    if len(cams_json) not in (0, 1, n_frames):
        raise ClipError(f"{meta_path}: {len(cams_json)} cameras for {n_frames} frames")
    cameras = []
    for c in cams_json:
        m = _meta_array(c.get("cam_to_world", np.eye(4).tolist()), (4, 4), f"{meta_path}: cam_to_world")
        cameras.append(Camera(_meta_number(c, "fov_y_deg", meta_path, default=40.0), m))
    if len(cameras) == 1:
        cameras = cameras * n_frames
    if not cameras:
        cameras = [Camera(40.0, np.eye(4)) for _ in range(n_frames)]
    return cameras


def _meta_int(meta: dict, key: str, where: Path) -> int:
    v = meta.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v != int(v):
        raise ClipError(f"{where}: '{key}' must be an integer, got {v!r}")
    return int(v)


def _meta_number(meta: dict, key: str, where: Path, default: float) -> float:
    v = meta.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
        raise ClipError(f"{where}: '{key}' must be a positive number, got {v!r}")
    return float(v)


def _meta_array(value, shape: tuple, what: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ClipError(f"{what} must be numeric, shape {shape}") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ClipError(f"{what} must be finite numbers of shape {shape}, got shape {a.shape}")
    return a


def write_clip(path: str | os.PathLike, clip: Clip, env_name: str = "env.exr") -> Path:
    """Write a clip directory atomically: into a temporary sibling, then renamed into place.

    An existing directory at ``path`` is replaced only once the new one is complete.
    """
    path = Path(path)
    F, H, W = clip.frames, clip.height, clip.width
    for b, a in clip.buffers.items():
        if b not in BUFFER_CHANNELS:
            raise ValueError(f"unknown buffer '{b}'")
        if a.shape != (F, H, W, len(BUFFER_CHANNELS[b])):
            raise ValueError(f"buffer {b}: shape {a.shape}, expected {(F, H, W, len(BUFFER_CHANNELS[b]))}")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=parent))
    except OSError as e:
        raise ClipError(f"{path}: cannot write output here ({e.strerror or e})") from None
    try:
        for i in range(F):
            ch = {}
            half = set()
            for b, a in clip.buffers.items():
                for k, c in enumerate(BUFFER_CHANNELS[b]):
                    ch[c] = a[i, ..., k]
                    if b in _HALF_BUFFERS:
                        half.add(c)
            write_exr(tmp / _frame_name(i), ch, half=half)
        meta = {
            "format": CLIP_FORMAT,
            "width": W,
            "height": H,
            "frames": F,
            "fps": clip.fps,
            "cameras": [c.to_json() for c in clip.cameras],
        }
        if clip.env is not None:
            write_env(tmp / env_name, clip.env)
            meta["env"] = env_name
        if clip.env_to_world is not None:
            meta["env_to_world"] = np.asarray(clip.env_to_world, float).tolist()
        meta.update(clip.meta)
        (tmp / "clip.json").write_text(json.dumps(meta, indent=1))
        replace_dir(tmp, path)
    except OSError as e:
        raise ClipError(f"{path}: writing the clip failed ({e.strerror or e})") from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


@contextlib.contextmanager
def staged_output(out: str | os.PathLike):
    """Assemble an output directory in a temporary sibling and rename it over ``out`` at the end.

    Yields the (not yet created) staging path ``TMP/<name>``; the body writes the directory
    there. On success it replaces ``out`` (:func:`replace_dir`); on any failure nothing is left,
    not even parent directories this call created; an OSError becomes a :class:`ClipError`
    naming ``out``. The one definition of every command's no-partial-output guarantee.
    """
    out = Path(os.path.abspath(out))
    created = []  # parent directories made here, removed again on failure
    p = out.parent
    while not p.exists():
        created.append(p)
        p = p.parent
    tmp = None
    try:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
            staged = tmp / out.name
            yield staged
            replace_dir(staged, out)
        except OSError as e:
            raise ClipError(f"{out}: writing the output failed ({e.strerror or e})") from None
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
            tmp = None
        for d in created:  # innermost first
            try:
                d.rmdir()
            except OSError:
                break
        raise
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def c_output_muted():
    """Silence file descriptors 1 and 2 while C libraries work (the OpenEXR core and FFmpeg print
    their own errors there, next to the one-line error the caller raises). Python exceptions are
    unaffected; where the process has no real descriptors nothing is muted."""
    saved = []
    try:
        for fd, stream in ((1, sys.stdout), (2, sys.stderr)):
            stream.flush()
            saved.append((fd, os.dup(fd)))
    except (OSError, ValueError, AttributeError):  # no real descriptors (embedded): nothing to mute
        for _, dup in saved:
            os.close(dup)
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            for fd, _ in saved:
                os.dup2(null.fileno(), fd)
        yield
    finally:
        for fd, dup in saved:
            os.dup2(dup, fd)
            os.close(dup)


def replace_dir(staged: Path, path: Path) -> None:
    """Move a completely written directory ``staged`` to ``path``, replacing what is there
    only at the very end (the old one is renamed aside, then removed)."""
    staged, path = Path(staged), Path(path)
    if path.exists():
        old = path.with_name(f".{path.name}.old-{os.getpid()}")
        os.replace(path, old)
        os.replace(staged, path)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(staged, path)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write bytes to ``path`` through a temporary file and a rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
