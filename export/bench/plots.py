"""bench.png: latency vs quality per task (matplotlib when installed, else drawn with OpenCV)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from diffren.runtime.errors import DiffrenError


def _quality_key(task):
    return {"decompose": ("albedo_si_psnr", "albedo si-PSNR (dB)"), "render": ("psnr", "PSNR (dB)"),
            "relight": ("psnr", "PSNR (dB)")}[task]


_COLORS = {"fp32": (31, 119, 180), "fp16w": (44, 160, 44), "int8": (214, 39, 40), "classic": (90, 90, 90),
           "fp32+tiny-decoder": (148, 103, 189), "fp32+tiny": (227, 119, 194),
           "fp16w+tiny-decoder": (140, 86, 75), "fp16w+tiny": (188, 189, 34),
           "int8+tiny-decoder": (255, 127, 14), "int8+tiny": (23, 190, 207)}


#: Colours for series without one above (other engines' rows, e.g. "fp16w+tiny@openvino"), in order.
_EXTRA_COLORS = [(0, 0, 128), (128, 0, 128), (0, 128, 128), (128, 128, 0), (255, 0, 255), (0, 200, 0), (128, 64, 0),
                 (0, 0, 0)]


def _series_colors(ladder) -> dict:
    """precision label → RGB for every series of the ladder (fixed ones first, then the extras)."""
    out, extra = {}, iter(_EXTRA_COLORS * 4)
    for x in ladder:
        p = x["precision"]
        if p not in out:
            out[p] = _COLORS.get(p) or next(extra)
    return out


_MARKERS = {"euler": "o", "heun": "s", "dpmpp_2m": "^", "det": "D", "det+euler1": "D", "splitsum": "x", "ssrt": "+"}


def _annotated_series(ladder) -> set[str]:
    """The series whose points get text labels: the runtime's default (tiny VAE, as stored)
    if the bench ran it, else the first precision; plus the classic renderers."""
    have = [x["precision"] for x in ladder]
    for want in ("fp16w+tiny", "fp32+tiny", "fp16w", "fp32"):
        if want in have:
            return {want, "classic"}
    return {have[0], "classic"} if have else {"classic"}


def plot(r: dict, path: Path, backend: str = "auto") -> str:
    """Latency (log x) vs quality per task → PNG. Returns the backend used."""
    tasks = [t for t in ("decompose", "render", "relight") if any(x["task"] == t for x in r["ladder"])]
    if backend in ("auto", "matplotlib"):
        try:
            import matplotlib

            # colour-science puts a MagicMock in sys.modules["matplotlib"] when it is missing
            if not isinstance(getattr(matplotlib, "__version__", None), str):
                raise ImportError("matplotlib is a stand-in module")
            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            if backend == "matplotlib":
                raise DiffrenError("diffren bench: --plot matplotlib: matplotlib is not installed") from None
        else:
            fig, axes = plt.subplots(1, max(1, len(tasks)), figsize=(5 * max(1, len(tasks)), 4), squeeze=False)
            for ax, task in zip(axes[0], tasks):
                key, label = _quality_key(task)
                colors = _series_colors(r["ladder"])
                lines: dict = {}  # one line per (precision, sampler, resolution) through its step counts
                for x in r["ladder"]:
                    if x["task"] == task and np.isfinite(x.get(key, np.nan)):
                        lines.setdefault((x["precision"], x["sampler"], x["resolution"]), []).append(x)
                for (prec, _, _), xs in lines.items():
                    if len(xs) > 1:
                        xs = sorted(xs, key=lambda x: x["steps"])
                        ax.plot([x["seconds"] for x in xs], [x[key] for x in xs], lw=0.6, alpha=0.5,
                                color=np.array(colors[prec]) / 255)
                named = _annotated_series(r["ladder"])
                for x in r["ladder"]:
                    if x["task"] != task or not np.isfinite(x.get(key, np.nan)):
                        continue
                    c = np.array(colors[x["precision"]]) / 255
                    ax.scatter(x["seconds"], x[key], color=c, marker=_MARKERS.get(x["sampler"], "o"))
                    if x["precision"] in named:  # labels on one series (and the classic rows) only: legible
                        ax.annotate(f"{x['sampler']}{x['steps'] or ''}", (x["seconds"], x[key]),
                                    fontsize=6, xytext=(3, 3), textcoords="offset points")
                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(plt.NullFormatter())  # no overlapping minor tick labels
                ax.set_xlabel("seconds per clip (log); labels: " + " / ".join(sorted(named - {"classic"})))
                ax.set_ylabel(label)
                ax.set_title(task)
                ax.grid(alpha=0.3)
            handles = [plt.Line2D([], [], color=np.array(c) / 255, marker="o", ls="", label=p)
                       for p, c in _series_colors(r["ladder"]).items()]
            fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), fontsize=8)
            fig.tight_layout(rect=(0, 0.06 * -(-len(handles) // 6), 1, 1))
            tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.png")
            fig.savefig(tmp, dpi=110)
            plt.close(fig)
            os.replace(tmp, path)
            return "matplotlib"
    _plot_cv2(r, tasks, path)
    return "cv2"


def _plot_cv2(r, tasks, path: Path) -> None:
    import cv2

    from diffren.runtime.io.formats import atomic_write_bytes

    W, H, m = 420, 340, 50
    canvas = np.full((H, W * max(1, len(tasks)), 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for k, task in enumerate(tasks):
        key, label = _quality_key(task)
        pts = [x for x in r["ladder"] if x["task"] == task and np.isfinite(x.get(key, np.nan)) and x["seconds"] > 0]
        x0 = k * W
        cv2.rectangle(canvas, (x0 + m, 20), (x0 + W - 15, H - m), (0, 0, 0), 1)
        cv2.putText(canvas, task, (x0 + W // 2 - 30, 15), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(canvas, "seconds per clip (log)", (x0 + m + 60, H - 12), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(canvas, label, (x0 + 2, 32), font, 0.33, (0, 0, 0), 1, cv2.LINE_AA)
        if not pts:
            continue
        lx = np.log10([p["seconds"] for p in pts])
        ys = np.array([p[key] for p in pts])
        xlo, xhi = lx.min() - 0.1, lx.max() + 0.1
        ylo, yhi = ys.min() - 0.5, ys.max() + 0.5
        for t, v in ((xlo, 10 ** xlo), (xhi, 10 ** xhi)):
            px = int(x0 + m + (t - xlo) / (xhi - xlo) * (W - m - 15))
            cv2.putText(canvas, f"{v:.3g}", (px - 10, H - m + 14), font, 0.3, (0, 0, 0), 1, cv2.LINE_AA)
        for v in (ylo, yhi):
            py = int(H - m - (v - ylo) / (yhi - ylo) * (H - m - 20))
            cv2.putText(canvas, f"{v:.1f}", (x0 + 8, py + 4), font, 0.3, (0, 0, 0), 1, cv2.LINE_AA)
        for p, xv, yv in zip(pts, lx, ys):
            px = int(x0 + m + (xv - xlo) / (xhi - xlo) * (W - m - 15))
            py = int(H - m - (yv - ylo) / (yhi - ylo) * (H - m - 20))
            rgb = _series_colors(r["ladder"])[p["precision"]]
            cv2.circle(canvas, (px, py), 4, rgb[::-1], -1, cv2.LINE_AA)
            cv2.putText(canvas, f"{p['sampler'][:5]}{p['steps'] or ''}", (px + 5, py - 4), font, 0.28, (60, 60, 60), 1,
                        cv2.LINE_AA)
    y = H - 28
    for i, (p, c) in enumerate(_series_colors(r["ladder"]).items()):
        cv2.circle(canvas, (10 + 80 * i, y), 4, c[::-1], -1)
        cv2.putText(canvas, p, (18 + 80 * i, y + 4), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", canvas)
    if not ok:
        raise DiffrenError(f"{path}: could not encode the plot")
    atomic_write_bytes(path, buf.tobytes())
