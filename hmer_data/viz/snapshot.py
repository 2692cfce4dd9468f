"""A still picture of one frame of a recording, drawn from the .rrd's own contents with matplotlib.

The recording is read back with Rerun's reader (``rerun.recording.load_recording``) and the
viewer's default panels are redrawn from what it holds: the warehouse seen from above (static
boxes, slots, pick zone), the driven path and the planned path as logged up to the frame, the LiDAR
returns, the forklift and the cargo posed by their transforms, the fork camera, the state and
action time series with the acting expert as background spans, and the events log. It is not a
screenshot of the Rerun viewer (which needs a GPU or a window), only the same data drawn again.

    hmer-viz snapshot FILE.rrd OUT.png [--frame K] [--prefix METHOD/seed_S]

(``python -m hmer_data.viz.snapshot`` runs the same command.)

``hmer-viz DATASET --episode K --save FILE.rrd --snapshot OUT.png`` does the same right after a replay.
"""

from __future__ import annotations

import math
import re
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

EXPERT_COLORS = {"nav": "#4c78a8", "pick": "#f58518", "place": "#54a24b"}
_EXPERT_RE = re.compile(r"^expert (\w+)")


def _rgba(packed: int | None, default: tuple[float, ...] = (0.5, 0.5, 0.5, 1.0)) -> tuple[float, ...]:
    """Rerun's packed 0xRRGGBBAA colour as a matplotlib RGBA tuple."""
    if packed is None:
        return default
    return tuple(((int(packed) >> s) & 0xFF) / 255.0 for s in (24, 16, 8, 0))


class Recording:
    """The rows of an .rrd file per entity, for latest-at look-ups on the ``frame`` timeline."""

    def __init__(self, path: Path):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from rerun.recording import load_recording

            rec = load_recording(str(path))
        self.path = Path(path)
        self.fps: float | None = None  # from the ``time`` and ``frame`` timelines
        # entity -> list of (frame or None for static, record batch, row)
        self.rows: dict[str, list[tuple[int | None, Any, int]]] = {}
        for chunk in rec.chunks():
            rb = chunk.to_record_batch()
            frames = rb.column("frame").cast("int64").to_pylist() if "frame" in chunk.timeline_names else None
            if frames is None and not chunk.is_static:
                continue  # on other timelines only
            if self.fps is None and frames and "time" in chunk.timeline_names:
                times = rb.column("time").cast("int64").to_pylist()
                k = next((k for k, f in enumerate(frames) if f > 0), None)
                if k is not None and times[k]:
                    self.fps = frames[k] / (times[k] * 1e-9)
            rows = self.rows.setdefault(str(chunk.entity_path), [])
            rows.extend((None if frames is None else frames[i], rb, i) for i in range(rb.num_rows))
        for rows in self.rows.values():
            rows.sort(key=lambda r: -1 if r[0] is None else r[0])  # stable: logging order within a frame

    def entities(self, under: str = "") -> list[str]:
        return sorted(p for p in self.rows if p.startswith(under))

    def frames(self, entity: str) -> list[int]:
        return [f for f, _, _ in self.rows.get(entity, []) if f is not None]

    def value(self, entity: str, component: str, frame: int | None = None) -> Any:
        """Latest value of ``component`` (e.g. ``"Points3D:positions"``) at or before ``frame``.

        None when absent or when an ``rr.Clear`` is the latest row. ``frame=None``: static only.
        """
        out = None
        for f, rb, i in self.rows.get(entity, []):
            if f is not None and (frame is None or f > frame):
                break
            names = rb.schema.names
            if any(n.startswith("Clear:") for n in names):
                out = None
            if component in names:
                v = rb.column(component)[i].as_py()
                if v is not None:
                    out = v
        return out

    def series(self, entity: str) -> tuple[np.ndarray, np.ndarray]:
        """(frames, values) of a ``Scalars`` entity."""
        fs, vs = [], []
        for f, rb, i in self.rows.get(entity, []):
            if f is None or "Scalars:scalars" not in rb.schema.names:
                continue
            v = rb.column("Scalars:scalars")[i].as_py()
            if v:
                fs.append(f)
                vs.append(v[0])
        return np.asarray(fs), np.asarray(vs, dtype=np.float64)

    def texts(self, entity: str) -> list[tuple[int | None, str, str]]:
        """(frame, level, text) of a ``TextLog`` entity, static lines first."""
        out = []
        for f, rb, i in self.rows.get(entity, []):
            if "TextLog:text" not in rb.schema.names:
                continue
            level = rb.column("TextLog:level")[i].as_py() if "TextLog:level" in rb.schema.names else None
            for k, t in enumerate(rb.column("TextLog:text")[i].as_py() or []):
                out.append((f, (level or [""])[min(k, len(level or [""]) - 1)] or "", t))
        return out

    def prefixes(self) -> list[str]:
        """Episode prefixes: ``""`` for a replay, ``"/<method>/seed_<s>"`` for hmer-eval --rerun."""
        return sorted({p[: -len("/world/forklift")] for p in self.rows if p.endswith("/world/forklift")})


def _yaw_of(transform_rec: Recording, entity: str, frame: int) -> tuple[float, float, float] | None:
    t = transform_rec.value(entity, "Transform3D:translation", frame)
    if t is None:
        return None
    x, y = t[0][0], t[0][1]
    aa = transform_rec.value(entity, "Transform3D:rotation_axis_angle", frame)
    q = transform_rec.value(entity, "Transform3D:quaternion", frame)
    yaw = 0.0
    if aa:
        yaw = float(aa[0]["angle"]) * (1.0 if aa[0]["axis"][2] >= 0 else -1.0)
    elif q:
        qx, qy, qz, qw = q[0]
        yaw = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    return x, y, yaw


def _box_polygons(
    rec: Recording, entity: str, frame: int | None, pose: tuple[float, float, float] | None = None
) -> list[tuple[np.ndarray, Any]]:
    centers = rec.value(entity, "Boxes3D:centers", frame)
    halves = rec.value(entity, "Boxes3D:half_sizes", frame)
    if not centers or not halves:
        return []
    colors = rec.value(entity, "Boxes3D:colors", frame) or [None]
    out = []
    for k, (c, h) in enumerate(zip(centers, halves * (len(centers) if len(halves) == 1 else 1), strict=False)):
        corners = np.array([[-h[0], -h[1]], [h[0], -h[1]], [h[0], h[1]], [-h[0], h[1]]]) + np.array(c[:2])
        if pose is not None:
            x, y, yaw = pose
            cs, sn = math.cos(yaw), math.sin(yaw)
            corners = corners @ np.array([[cs, sn], [-sn, cs]]) + np.array([x, y])
        out.append((corners, _rgba(colors[min(k, len(colors) - 1)])))
    return out


def default_frame(rec: Recording, prefix: str) -> int:
    """The middle of the first pick span when there is one (the camera has the bale in view), else the middle frame."""
    frames = rec.frames(f"{prefix}/world/forklift") or rec.frames(f"{prefix}/plots/state/fork_height")
    if not frames:
        raise ValueError(f"{rec.path} has no frames under {prefix or '/'}")
    spans = expert_spans(rec, prefix, max(frames))
    picks = [(a, b) for a, b, e in spans if e == "pick"]
    if picks:
        return (picks[0][0] + picks[0][1]) // 2
    return frames[len(frames) // 2]


def expert_spans(rec: Recording, prefix: str, last: int) -> list[tuple[int, int, str]]:
    """(start, stop, expert) from the ``expert ...`` lines of the events log."""
    starts = [(f, m.group(1)) for f, _, t in rec.texts(f"{prefix}/events") if f is not None and (m := _EXPERT_RE.match(t))]
    return [(f, starts[k + 1][0] if k + 1 < len(starts) else last + 1, e) for k, (f, e) in enumerate(starts)]


def _draw_world(ax: Any, rec: Recording, prefix: str, frame: int) -> None:
    from matplotlib.patches import Polygon

    w = f"{prefix}/world"
    xs, ys = [], []
    for e in rec.entities(f"{w}/static/"):
        for poly, color in _box_polygons(rec, e, None):
            ax.add_patch(Polygon(poly, closed=True, facecolor=color[:3], edgecolor="none", alpha=0.85))
            xs += list(poly[:, 0])
            ys += list(poly[:, 1])
    for e in [*rec.entities(f"{w}/slots/"), f"{w}/pick_zone"]:
        strips = rec.value(e, "LineStrips3D:strips") or []
        colors = rec.value(e, "LineStrips3D:colors") or [None]
        for s in strips:
            s = np.asarray(s)
            ax.plot(s[:, 0], s[:, 1], color=_rgba(colors[0]), lw=1.2)
    for e, style in ((f"{w}/planned_path", {"ls": "--", "lw": 1.6}), (f"{w}/trajectory", {"lw": 2.0})):
        strips = rec.value(e, "LineStrips3D:strips", frame) or []
        colors = rec.value(e, "LineStrips3D:colors", frame) or [None]
        for s in strips:
            s = np.asarray(s)
            label = "planned path" if e.endswith("planned_path") else "driven path"
            ax.plot(s[:, 0], s[:, 1], color=_rgba(colors[0]), label=label, **style)
    pts = rec.value(f"{w}/lidar", "Points3D:positions", frame)
    if pts:
        p = np.asarray(pts)
        colors = rec.value(f"{w}/lidar", "Points3D:colors", frame) or [None]
        ax.scatter(p[:, 0], p[:, 1], s=4, color=_rgba(colors[0]), label="LiDAR returns", zorder=4)
    for body, parts in (("cargo", ("pallet", "bale")), ("forklift", ("chassis", "forks"))):
        pose = _yaw_of(rec, f"{w}/{body}", frame)
        if pose is None:
            continue
        for part in parts:
            for poly, color in _box_polygons(rec, f"{w}/{body}/{part}", frame, pose):
                ax.add_patch(Polygon(poly, closed=True, facecolor=color[:3], edgecolor="black", lw=0.6, zorder=5))
    if xs:
        ax.set_xlim(min(xs) - 0.3, max(xs) + 0.3)
        ax.set_ylim(min(ys) - 0.3, max(ys) + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        uniq = dict(zip(labels, handles, strict=True))
        ax.legend(uniq.values(), uniq.keys(), loc="lower right", fontsize=8)
    ax.set_title("warehouse (from above)")


def _draw_series(ax: Any, rec: Recording, root: str, frame: int, spans: list[tuple[int, int, str]], fps: float, title: str) -> None:
    for a, b, e in spans:
        ax.axvspan(a / fps, b / fps, color=EXPERT_COLORS.get(e, "#cccccc"), alpha=0.12, lw=0)
    for e in rec.entities(f"{root}/"):
        f, v = rec.series(e)
        if len(f):
            ax.plot(f / fps, v, lw=1.0, label=e.rsplit("/", 1)[-1])
    ax.axvline(frame / fps, color="black", lw=0.8)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("time [s]")
    legend = ax.legend(loc="upper right", fontsize=7, ncol=4)
    if spans:
        from matplotlib.patches import Patch

        experts = list(dict.fromkeys(e for _, _, e in spans))
        patches = [Patch(color=EXPERT_COLORS.get(e, "#cccccc"), alpha=0.3, label=e) for e in experts]
        ax.add_artist(legend)
        ax.legend(handles=patches, loc="upper left", fontsize=7, ncol=len(patches), title="acting expert", title_fontsize=7)
    ax.grid(alpha=0.3)


def _camera(rec: Recording, prefix: str, frame: int) -> np.ndarray | None:
    e = f"{prefix}/camera/front"
    buf, fmt = rec.value(e, "Image:buffer", frame), rec.value(e, "Image:format", frame)
    if not buf or not fmt:
        return None
    fmt = fmt[0] if isinstance(fmt, list) else fmt
    data = np.asarray(buf[0] if isinstance(buf[0], list) else buf, dtype=np.uint8)
    channels = data.size // (fmt["width"] * fmt["height"])
    return data.reshape(fmt["height"], fmt["width"], channels)


def snapshot(rrd: Path, out: Path, frame: int | None = None, prefix: str | None = None) -> Path:
    """Draw ``frame`` (default: see ``default_frame``) of the episode under ``prefix`` of ``rrd`` into ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = Recording(Path(rrd))
    fps = rec.fps or 10.0
    found = rec.prefixes()
    if not found:
        raise ValueError(f"{rrd} holds no episode (no .../world/forklift entity)")
    if prefix is None:
        prefix = found[0]
    prefix = "/" + prefix.strip("/") if prefix.strip("/") else ""
    if prefix not in found:
        raise ValueError(f"no episode under {prefix!r} in {rrd}; it has {found}")
    last = max(rec.frames(f"{prefix}/world/forklift"))
    frame = default_frame(rec, prefix) if frame is None else int(frame)
    spans = expert_spans(rec, prefix, last)

    fig = plt.figure(figsize=(16, 8), dpi=100)
    gs = fig.add_gridspec(4, 3, width_ratios=[2.1, 1, 1.3], height_ratios=[1, 1, 1, 1], wspace=0.2, hspace=0.8)
    _draw_world(fig.add_subplot(gs[:, 0]), rec, prefix, frame)
    ax = fig.add_subplot(gs[0:2, 1])
    img = _camera(rec, prefix, frame)
    if img is not None:
        ax.imshow(img, interpolation="nearest")
        ax.set_title("fork camera (latest image)", fontsize=10)
    else:
        ax.text(0.5, 0.5, "no camera image\nup to this frame", ha="center", va="center")
        ax.set_title("fork camera", fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])
    ax = fig.add_subplot(gs[0:2, 2])
    lines = [(f, lv, t) for f, lv, t in rec.texts(f"{prefix}/events") if f is None or f <= frame]
    shown = lines[:1] + lines[1:][-13:]
    ax.axis("off")
    ax.set_title("events (up to this frame)", fontsize=10)
    for k, (f, lv, t) in enumerate(shown):
        stamp = "" if f is None else f"{f / fps:6.1f} s "
        color = {"ERROR": "#c00000", "WARN": "#b06000", "DEBUG": "#707070"}.get(lv, "black")
        ax.text(0.0, 1.0 - k * 0.075, f"{stamp}{t}"[:60], family="monospace", fontsize=7.5, color=color, va="top", transform=ax.transAxes)
    _draw_series(fig.add_subplot(gs[2, 1:]), rec, f"{prefix}/plots/state", frame, spans, fps, "state")
    _draw_series(fig.add_subplot(gs[3, 1:]), rec, f"{prefix}/plots/action", frame, spans, fps, "action")
    where = prefix.strip("/") or "replay"
    fig.suptitle(f"{Path(rrd).name}: {where}, frame {frame} (t = {frame / fps:.1f} s of {(last + 1) / fps:.1f} s)", fontsize=12)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return out


@dataclass
class SnapshotConfig:
    """Draw one frame of an .rrd recording (hmer-viz --save or hmer-eval --rerun) as a PNG, from the recording's contents."""

    rrd: Annotated[Path, tyro.conf.Positional]
    """The recording."""
    out: Annotated[Path, tyro.conf.Positional]
    """The PNG to write."""
    frame: int | None = None
    """Frame to draw (default: the middle of the first pick span, else the middle of the episode)."""
    prefix: str | None = None
    """Episode prefix, e.g. rule-based-fsm/seed_2000000 for hmer-eval --rerun (default: the first one)."""


PROG = "hmer-viz snapshot"


def main(argv: Sequence[str] | None = None) -> int:
    from hmer_data.command_line import parse, run_command

    def draw(args: list[str]) -> None:
        cfg = parse(SnapshotConfig, args, PROG)
        print(f"wrote {snapshot(cfg.rrd, cfg.out, cfg.frame, cfg.prefix)}")

    return run_command(PROG, argv, draw, errors=(OSError,))


if __name__ == "__main__":
    sys.exit(main())
