"""`gefu-sim dataset info` and `dataset show`: what a raw recording, export or cache holds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gefu_sim.atomic import atomic_path
from gefu_sim.data.cache import Cache
from gefu_sim.data.ddd17_format import FRAME, POLARITY
from gefu_sim.data.protocol import SPLIT_NAMES
from gefu_sim.data.reader import DataError, ExportRecording, RawRecording, detect_format, open_h5


def file_format(path: Path) -> str:
    with open_h5(path) as h5:
        kind = detect_format(h5)
    if kind == "unknown":
        raise DataError(f"{path}: an HDF5 file, but neither a DDD17 recording, an export nor a gefu-sim cache")
    return kind


def export_event_count(dvs_frame, n_bins: int, rows: int = 64) -> dict:
    """The event count of an export's dvs_frame dataset over its first n_bins bins, read
    `rows` bins at a time. export.py stores ON − OFF per pixel and bin (N, H, W), so an ON
    and an OFF event at one pixel in one bin cancel: the sum of |ON − OFF| is only a lower
    bound, and is reported under its own key. Maqueda et al.'s (N, H, W, 2) ON/OFF frames give
    the count itself; a scalar column (export.py --export_dvs 0) holds no events."""
    if dvs_frame.ndim == 1:
        return {"n_events": None, "n_events_note": "DVS was not exported (dvs_frame is a scalar column)"}
    total = int(sum(np.abs(dvs_frame[a : a + rows]).sum(dtype=np.int64) for a in range(0, n_bins, rows)))
    if dvs_frame.ndim == 4:
        return {"n_events": total}
    return {"n_events_lower_bound": total,
            "n_events_note": "dvs_frame holds ON − OFF per pixel and bin, so ON and OFF events at one pixel "
                             "in one bin cancel: the recording had at least this many events"}


def info(path: str | Path) -> dict:
    path = Path(path)
    kind = file_format(path)
    if kind == "raw":
        rec = RawRecording(path)
        n_events = n_frames = 0
        for _, (etype, _, _, _, _, capacity, _, _) in rec.headers():
            if etype == POLARITY:
                n_events += capacity
            elif etype == FRAME:
                n_frames += 1
        steer = rec.signals.get("steering_wheel_angle", (None, np.zeros(0)))[1]
        out = {"format": "raw", "duration_s": (rec.host_end_us - rec.host_start_us) * 1e-6, "n_events": int(n_events),
               "n_aps_frames": int(n_frames), "signals": sorted(rec.signals), "condition": rec.condition,
               "dvs_rows": rec.n_rows}
        rec.close()
    elif kind == "export":
        rec = ExportRecording(path)
        steer = rec.signals.get("steering_wheel_angle", np.zeros(0))
        with open_h5(path) as h5:
            events = export_event_count(h5["dvs_frame"], rec.n) if "dvs_frame" in h5 else {
                "n_events": None, "n_events_note": "no dvs_frame in this export"}
        out = {"format": "export", "duration_s": float(rec.timestamp_s[-1] - rec.timestamp_s[0]), **events,
               "n_aps_frames": int(rec.n), "signals": sorted(rec.signals), "bins": int(rec.n)}
        rec.close()
    else:
        cache = Cache(path)
        steer = cache.steering_deg
        with open_h5(path) as h5:
            n_events = int(sum(h5["events"][a : a + 256].sum(dtype=np.int64) for a in range(0, len(cache), 256)))
        out = {"format": "cache", "duration_s": float(len(cache) * cache.protocol.window_ms / 1000), "n_events": n_events,
               "n_aps_frames": int(len(cache)), "signals": ["steering_deg", "speed_kmh"], "samples": len(cache),
               "splits": {name: int(np.sum(cache.split == code)) for code, name in SPLIT_NAMES.items()},
               "conditions": cache.conditions, "window_ms": cache.protocol.window_ms, "crop": cache.crop,
               "event_scaling": cache.event_scaling.to_dict(), "label_scaling": cache.label_scaling.to_dict(),
               "fingerprint": cache.fingerprint, "representations": list(cache.representations)}
    out["steering_deg_min"] = float(np.min(steer)) if len(steer) else None
    out["steering_deg_max"] = float(np.max(steer)) if len(steer) else None
    out["path"] = str(path)
    return out


def format_info(d: dict) -> str:
    lines = [f"{d['path']}: {d['format']}"]
    for key in ("duration_s", "n_events", "n_events_lower_bound", "n_events_note", "n_aps_frames", "samples", "splits",
                "conditions", "condition", "window_ms", "representations", "steering_deg_min", "steering_deg_max",
                "signals"):
        if key in d:
            value = d[key]
            if isinstance(value, float):
                value = f"{value:.3f}"
            elif isinstance(value, (list, dict)):
                value = json.dumps(value)
            lines.append(f"  {key}: {value}")
    return "\n".join(lines)


def show(path: str | Path, at_s: float, out: str | Path, window_ms: float = 50.0) -> Path:
    """Draw the APS frame, the event frame and the steering/speed signals around `at_s`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gefu_sim.media import colour_events
    from gefu_sim.sensors.event_frames import event_histogram

    path, out = Path(path), Path(out)
    if out.suffix.lower() != ".png":
        raise DataError(f"{out}: the picture is written as PNG; name it .png")
    kind = file_format(path)
    if kind == "raw":
        rec = RawRecording(path)
        t0 = None
        latest, counts, t_s = None, None, None
        for win in rec.iter_windows(int(window_ms * 1000)):
            t0 = win.t_start_us if t0 is None else t0
            if win.frames:
                latest = win.frames[-1][1]
            if (win.t_end_us - t0) * 1e-6 >= at_s and latest is not None:
                counts, t_s, offset = event_histogram(win.events, 346, 260), (win.t_end_us - t0) * 1e-6, win.host_offset_us
                host_at = win.t_end_us + offset
                break
        if counts is None:
            raise DataError(f"{path}: --at {at_s} s is past the recording's end")
        signals = {name: rec.signals[name] for name in ("steering_wheel_angle", "vehicle_speed") if name in rec.signals}
        series = {name: ((t - host_at) * 1e-6 + t_s, v) for name, (t, v) in signals.items()}
        rec.close()
        aps = latest
    elif kind == "cache":
        cache = Cache(path)
        if at_s > cache.t_s.max() + window_ms / 1000:
            raise DataError(f"{path}: --at {at_s} s is past the cache's last sample ({cache.t_s.max():.2f} s)")
        i = int(np.argmin(np.abs(cache.t_s - at_s)))
        aps, ev = cache.sample(i)
        counts, t_s = ev.astype(np.int32), float(cache.t_s[i])
        same = cache.recording == cache.recording[i]
        series = {"steering_wheel_angle": (cache.t_s[same], cache.steering_deg[same]),
                  "vehicle_speed": (cache.t_s[same], cache.speed_kmh[same])}
    else:
        rec = ExportRecording(path)
        t = rec.timestamp_s - rec.timestamp_s[0]
        if at_s > t.max() + (rec.bin_us or 0) * 1e-6:
            rec.close()
            raise DataError(f"{path}: --at {at_s} s is past the export's last bin ({t.max():.2f} s)")
        i = int(np.argmin(np.abs(t - at_s)))
        aps, counts, t_s = rec.aps(i), rec.events_counts(i), float(t[i])
        series = {name: (t, rec.signals[name]) for name in ("steering_wheel_angle", "vehicle_speed") if name in rec.signals}
        rec.close()

    fig = plt.figure(figsize=(12, 6.5))
    ax1, ax2 = fig.add_subplot(2, 2, 1), fig.add_subplot(2, 2, 2)
    ax1.imshow(aps, cmap="gray", vmin=0, vmax=255)
    ax1.set_title(f"APS at {t_s:.2f} s")
    ax2.imshow(colour_events(counts))
    ax2.set_title(f"events, {int(counts.sum()):,} (ON blue, OFF red)")
    for ax in (ax1, ax2):
        ax.axis("off")
    ax3 = fig.add_subplot(2, 1, 2)
    for name, (t, v) in series.items():
        ax3.plot(t, v, label={"steering_wheel_angle": "steering wheel (deg, + left)",
                              "vehicle_speed": "speed (km/h)"}.get(name, name))
    ax3.axvline(t_s, color="k", lw=0.8)
    ax3.set_xlabel("time (s)")
    ax3.legend(loc="upper right")
    ax3.set_xlim(max(0.0, t_s - 10), t_s + 10)
    fig.suptitle(str(path.name))
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=80)
    plt.close(fig)
    return out
