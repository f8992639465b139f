"""Reading DDD17/DDD20 raw recordings and ddd20-utils exports, streaming, on Python 3.

Raw recordings are read in blocks of dvs rows, so memory stays independent of the file's
length. Timeline: the camera's device clock in µs, unwrapped across its 31-bit wrap;
vehicle signals (host clock) are mapped onto it through the host − device offset, tracked
as the running minimum of (host arrival − last device stamp) over recent packets (the
minimum removes USB latency and follows slow clock drift).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from gefu_sim.config import ConfigError
from gefu_sim.data.ddd17_format import (
    DEVICE_WRAP_US,
    DVS_SHAPE,
    EXPORT_SIGNALS,
    FRAME,
    HEADER,
    HEADER_SIZE,
    POLARITY,
    decode_frame,
    decode_polarity,
)
from gefu_sim.errors import UserError
from gefu_sim.sensors.events import EVENT_DTYPE, make_events

READ_ROWS = 1024  # dvs rows per read (8 chunks)
OFFSET_MEMORY = 256  # packets over which the host − device offset minimum is taken


class DataError(UserError):
    """A recording is missing, unreadable or inconsistent; the message names file and fix."""


def open_h5(path: str | Path) -> h5py.File:
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file")
    if path.is_dir():
        raise DataError(f"{path}: is a directory; pass an .hdf5/.h5 file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise DataError(f"{path}: not a readable HDF5 file (truncated or corrupt?): {exc}") from None


def detect_format(h5: h5py.File) -> str:
    if h5.attrs.get("gefu_format") == "cache":
        return "cache"
    if "dvs" in h5 and "data" in h5["dvs"]:
        return "raw"
    if "timestamp" in h5 and ("aps_frame" in h5 or "dvs_frame" in h5):
        return "export"
    return "unknown"


def _valid_length(stamps: np.ndarray) -> int:
    """Rows before the zero padding (the first zero timestamp after the data)."""
    nz = np.flatnonzero(stamps != 0)
    return int(nz[-1]) + 1 if nz.size else 0


@dataclass
class Window:
    """Everything recorded in device time [t_start_us, t_end_us)."""

    t_start_us: int
    t_end_us: int
    events: np.ndarray  # EVENT_DTYPE, t in device µs
    frames: list = field(default_factory=list)  # (t_end_of_frame_us, uint8 H×W)
    host_offset_us: int = 0  # host − device at this window


@dataclass
class WindowCounts:
    """A window's events as ON/OFF counts (see RawRecording.iter_counts)."""

    t_start_us: int
    t_end_us: int
    counts: np.ndarray  # (2, H, W) int32
    n_events: int
    frames: list
    host_offset_us: int = 0


class RawRecording:
    """A DDD17 raw recording. `rotate180` for the DDD20 Ford Focus data (camera upside down)."""

    def __init__(self, path: str | Path, rotate180: bool = False) -> None:
        self.path = Path(path)
        self.rotate180 = rotate180
        self.h5 = open_h5(self.path)
        kind = detect_format(self.h5)
        if kind != "raw":
            hint = {"export": "it is a ddd20-utils export; open it with ExportRecording (dataset commands accept both)",
                    "cache": "it is a gefu-sim training cache"}.get(kind, "it has no /dvs/data table")
            raise DataError(f"{self.path}: not a raw DDD17 recording: {hint}")
        try:
            self._data = self.h5["dvs/data"]
            stamps = self.h5["dvs/timestamp"][:]
        except KeyError as exc:
            raise DataError(f"{self.path}: missing stream {exc}; a raw recording needs /dvs/data and /dvs/timestamp") from None
        except OSError as exc:
            raise DataError(f"{self.path}: truncated or corrupt dvs table: {exc}") from None
        self.n_rows = _valid_length(stamps)
        if self.n_rows == 0:
            raise DataError(f"{self.path}: the dvs table holds no packets")
        host = stamps[: self.n_rows]
        back = np.flatnonzero(np.diff(host) < 0)
        if back.size:
            raise DataError(f"{self.path}: /dvs/timestamp is not monotonic (row {back[0] + 1} goes back in time)")
        self.host_start_us, self.host_end_us = int(host[0]), int(host[-1])
        self.signals = self._load_signals()

    def _load_signals(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        out = {}
        for name, grp in self.h5.items():
            if name in ("dvs", "gefu") or not isinstance(grp, h5py.Group) or "data" not in grp:
                continue
            try:
                data = grp["data"][:]
            except OSError as exc:
                raise DataError(f"{self.path}: signal {name} is unreadable (truncated?): {exc}") from None
            if data.ndim != 2 or data.shape[1] != 2:
                raise DataError(f"{self.path}: signal {name} has shape {data.shape}, expected (M, 2)")
            data = data[: _valid_length(data[:, 0])]
            if np.any(np.diff(data[:, 0]) < 0):
                raise DataError(f"{self.path}: signal {name} has non-monotonic timestamps")
            if np.isnan(data[:, 1]).any():
                raise DataError(f"{self.path}: signal {name} contains NaN values at "
                                f"{int(np.isnan(data[:, 1]).sum())} samples")
            out[name] = (data[:, 0].astype(np.int64), data[:, 1])
        return out

    @property
    def extra(self) -> dict:
        return dict(self.h5["gefu"].attrs) if "gefu" in self.h5 else {}

    @property
    def condition(self) -> str:
        return str(self.extra.get("condition", "ddd17"))

    @property
    def split(self) -> str | None:
        """"train" or "test" for a recording made wholly for one split (gefu-sim collect
        --split), None for a DDD17 drive (split inside the recording by the protocol)."""
        value = self.extra.get("split")
        return None if value is None else str(value)

    def close(self) -> None:
        self.h5.close()

    # ------------------------------------------------------------------ packet stream
    def headers(self) -> Iterator[tuple[int, tuple]]:
        """(row, header tuple) of every valid row, reading only the header column."""
        for a in range(0, self.n_rows, READ_ROWS):
            b = min(a + READ_ROWS, self.n_rows)
            for i, h in enumerate(self._data[a:b, 1]):
                if len(h) == HEADER_SIZE:
                    yield a + i, HEADER.unpack(h.tobytes())

    def stream(self) -> Iterator[tuple[str, object, int]]:
        """("events", EVENT_DTYPE array, offset) and ("frame", (t_us, image), offset) in device
        order; offset = the current host − device estimate (µs)."""
        for kind, item, offset in self._packets():
            yield (kind, make_events(*item), offset) if kind == "events" else (kind, item, offset)

    def _packets(self) -> Iterator[tuple[str, object, int]]:
        """As stream(), with events as raw (x, y, t int64, p) arrays (no struct packing)."""
        wrap = 0
        last_t = None
        recent: list[int] = []
        h, w = DVS_SHAPE
        for a in range(0, self.n_rows, READ_ROWS):
            b = min(a + READ_ROWS, self.n_rows)
            try:
                block = self._data[a:b]
            except OSError as exc:
                raise DataError(f"{self.path}: dvs rows {a}-{b} unreadable (truncated or corrupt?): {exc}") from None
            for i, (host_ascii, head, payload) in enumerate(block):
                if len(head) != HEADER_SIZE:
                    continue
                etype, _, esize, _, _, capacity, _, _ = HEADER.unpack(head.tobytes())
                if etype not in (POLARITY, FRAME) or capacity <= 0:
                    continue  # special, IMU and other packets carry nothing gefu-sim uses
                if len(payload) < esize * capacity:
                    raise DataError(f"{self.path}: dvs row {a + i} is shorter than its header says (corrupt packet)")
                if etype == POLARITY:
                    x, y, ts, p = decode_polarity(payload, capacity)
                    if x.max() >= w or y.max() >= h:  # would land on another row (or plane) of the frame
                        raise DataError(f"{self.path}: dvs row {a + i} holds events outside the {w}×{h} sensor (x up "
                                        f"to {int(x.max())}, y up to {int(y.max())}): not a DAVIS346 recording, or corrupt")
                    t_first, t_last = int(ts[0]), int(ts[-1])
                else:
                    try:
                        t_frame, image = decode_frame(payload)
                    except ValueError as exc:
                        raise DataError(f"{self.path}: dvs row {a + i} holds {exc}: not a DAVIS346 recording, "
                                        f"or corrupt") from None
                    t_first = t_last = t_frame
                if last_t is not None and t_first + wrap < last_t - DEVICE_WRAP_US // 2:
                    wrap += DEVICE_WRAP_US  # the 31-bit device counter wrapped
                if last_t is not None and t_first + wrap < last_t - 1_000_000 and etype == POLARITY:
                    raise DataError(f"{self.path}: device timestamps go back by "
                                    f"{(last_t - t_first - wrap) / 1e6:.1f} s at dvs row {a + i}")
                if len(host_ascii):  # a row without its host stamp keeps the offset it would have pinned to 0
                    recent.append(int(host_ascii.tobytes()) - (t_last + wrap))
                    if len(recent) > OFFSET_MEMORY:
                        recent.pop(0)
                elif not recent:
                    raise DataError(f"{self.path}: dvs row {a + i} has no host timestamp and none came before it; "
                                    f"the events cannot be put on the signals' clock")
                offset = min(recent)
                if etype == POLARITY:
                    t = ts.astype(np.int64) + wrap
                    if self.rotate180:
                        x, y = (w - 1) - x, (h - 1) - y
                    last_t = max(last_t or t[-1], int(t[-1]))
                    yield "events", (x, y, t, p), offset
                else:
                    if self.rotate180:
                        image = image[::-1, ::-1].copy()
                    last_t = max(last_t or t_frame + wrap, t_frame + wrap)
                    yield "frame", (t_frame + wrap, image), offset

    def iter_windows(self, window_us: int, t_start_us: int | None = None) -> Iterator[Window]:
        """Consecutive windows (t, t + window_us] in device time, from the first event (or
        t_start_us), with their events and the APS frames that ended inside them. A window
        owns what is stamped at its end — events timed there, the frame whose exposure ends
        there — as a closed-loop step does: the emulator times events in (t_prev, t] and the
        env pairs a step's events with the frame ending at the step's end."""
        if window_us <= 0:
            raise ConfigError(f"window must be > 0 µs, got {window_us}")
        pending: list[np.ndarray] = []
        frames: list = []
        start = t_start_us
        offset = 0
        for kind, item, offset in self.stream():
            t_item = int(item["t"][0]) if kind == "events" else int(item[0])
            if start is None:
                start = t_item
            while t_item > start + window_us:
                yield self._cut(pending, frames, start, window_us, offset)
                start += window_us
            if kind == "events":
                pending.append(item)
            else:
                frames.append(item)
        if start is not None:
            while pending or frames:
                yield self._cut(pending, frames, start, window_us, offset)
                start += window_us

    def iter_counts(self, window_us: int) -> Iterator[WindowCounts]:
        """Like iter_windows, but each window's events arrive already binned into (2, H, W)
        ON/OFF counts: the fast path for building caches (no per-event structs)."""
        if window_us <= 0:
            raise ConfigError(f"window must be > 0 µs, got {window_us}")
        h, w = DVS_SHAPE
        n_px = h * w
        pending: list[np.ndarray] = []
        frames: list = []
        start = None
        offset = 0

        def emit():
            flat = np.concatenate(pending) if pending else np.zeros(0, np.int64)
            counts = np.bincount(flat, minlength=2 * n_px).astype(np.int32).reshape(2, h, w)
            done = [f for f in frames if f[0] <= start + window_us]
            frames[:] = [f for f in frames if f[0] > start + window_us]
            pending.clear()
            return WindowCounts(start, start + window_us, counts, int(flat.size), done, offset)

        for kind, item, offset in self._packets():  # noqa: B007 (emit() reads offset)
            if kind == "frame":
                start = item[0] if start is None else start
                while item[0] > start + window_us:
                    yield emit()
                    start += window_us
                frames.append(item)
                continue
            x, y, t, p = item
            flat = y.astype(np.int64) * w + x + (~p).astype(np.int64) * n_px  # OFF in the second plane
            start = int(t[0]) if start is None else start
            while t[-1] > start + window_us:
                k = int(np.searchsorted(t, start + window_us, side="right"))
                pending.append(flat[:k])
                flat, t = flat[k:], t[k:]
                yield emit()
                start += window_us
            pending.append(flat)
        if start is not None and (pending or frames):
            yield emit()

    @staticmethod
    def _cut(pending: list, frames: list, start: int, window_us: int, offset: int) -> Window:
        end = start + window_us
        ev = np.concatenate(pending) if pending else np.zeros(0, EVENT_DTYPE)
        k = int(np.searchsorted(ev["t"], end, side="right"))
        inside, rest = ev[:k], ev[k:]
        pending[:] = [rest] if len(rest) else []
        done = [f for f in frames if f[0] <= end]
        frames[:] = [f for f in frames if f[0] > end]
        return Window(start, end, inside[inside["t"] >= start], done, offset)

    def signal_covers(self, name: str, t_host_us: np.ndarray) -> np.ndarray:
        """Whether a signal was being recorded at each host time: within 1.5 sample periods of its
        first and last samples (one period is the staleness sample-and-hold has anywhere, the
        half more the USB and CAN latencies). Outside, `signal_at` could only hold the nearest
        value: DDD17 keeps whole 128-sample chunks of a signal, so at 10 Hz up to 12.7 s at a
        recording's end have events and frames but no newer label (Maqueda et al. drop those
        samples too)."""
        t = self.signals[name][0] if name in self.signals else np.zeros(0, np.int64)
        if len(t) < 2:
            return np.zeros(np.shape(t_host_us), bool)
        period = float(np.median(np.diff(t)))
        t_host_us = np.asarray(t_host_us)
        return (t_host_us >= t[0] - 1.5 * period) & (t_host_us <= t[-1] + 1.5 * period)

    def signal_at(self, name: str, t_host_us: np.ndarray) -> np.ndarray:
        """Sample-and-hold value of a signal at host times (the latest sample at or before)."""
        if name not in self.signals:
            raise DataError(f"{self.path}: no signal {name!r}; it has {', '.join(sorted(self.signals)) or 'none'}")
        t, v = self.signals[name]
        if len(t) == 0:
            raise DataError(f"{self.path}: signal {name} is empty")
        i = np.clip(np.searchsorted(t, t_host_us, side="right") - 1, 0, len(t) - 1)
        return v[i]


class ExportRecording:
    """A ddd20-utils export.py file: per-bin aps_frame, dvs_frame and signal columns."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.h5 = open_h5(self.path)
        kind = detect_format(self.h5)
        if kind != "export":
            raise DataError(f"{self.path}: not a ddd20-utils export (it looks {kind}); pass an export.py output")
        t = self.h5["timestamp"][:]
        self.n = _valid_length(t)
        if self.n == 0:
            raise DataError(f"{self.path}: the export holds no bins")
        self.timestamp_s = t[: self.n]
        if np.any(np.diff(self.timestamp_s) < 0):
            raise DataError(f"{self.path}: timestamp is not monotonic")
        self._check_frames()
        self.signals = {}
        for name in EXPORT_SIGNALS:
            if name in self.h5 and self.h5[name].shape[:1] == t.shape:
                values = self.h5[name][: self.n]
                if np.isnan(values).any():
                    raise DataError(f"{self.path}: signal {name} contains NaN values")
                self.signals[name] = values
        self.condition = "ddd17"

    def _check_frames(self) -> None:
        """Both frame columns, one frame per bin: `--export_aps 0` / `--export_dvs 0` store a
        scalar column instead, which the cache cannot use."""
        h, w = DVS_SHAPE
        for name, shapes in (("aps_frame", [(h, w)]), ("dvs_frame", [(h, w), (h, w, 2)])):
            data = self.h5.get(name)
            shape = None if data is None else tuple(data.shape)
            if shape is None or shape[0] < self.n or shape[1:] not in shapes:
                raise DataError(f"{self.path}: {name} is {'missing' if shape is None else f'of shape {shape}'}, not one "
                                f"{' or '.join('×'.join(map(str, x)) for x in shapes)} frame per bin ({self.n} bins); "
                                f"export with --export_aps 1 --export_dvs 1")
        if self.h5["aps_frame"].dtype != np.uint8:
            raise DataError(f"{self.path}: aps_frame is {self.h5['aps_frame'].dtype}, not uint8 grey levels")

    @property
    def bin_us(self) -> int | None:
        """The bins' width (µs, the median spacing of their start times); None for one bin."""
        return int(np.median(np.diff((self.timestamp_s * 1e6).astype(np.int64)))) if self.n > 1 else None

    def check_bins(self, window_us: int) -> None:
        """The bins must be `window_us` wide and regular, as the cache's protocol assumes: its
        split, look-ahead, K-frame sequences and event scaling all read one window per row.
        (An event-count export, `--binsize < 0`, has bins of varying length.)"""
        if self.n < 2:
            return
        d = np.diff((self.timestamp_s * 1e6).astype(np.int64))
        bin_us = int(np.median(d))  # = self.bin_us
        off = np.abs(d - bin_us) > 0.01 * bin_us
        if off.mean() > 0.01:
            raise DataError(f"{self.path}: its bins are irregular ({100 * off.mean():.0f} % differ from the median "
                            f"{bin_us / 1000:g} ms by over 1 %: an event-count export, --binsize < 0?); export with a "
                            f"fixed --binsize {window_us / 1e6:g}")
        if abs(bin_us - window_us) > 0.01 * window_us:
            raise DataError(f"{self.path}: its bins are {bin_us / 1000:g} ms wide but the cache's window is "
                            f"{window_us / 1000:g} ms; build the cache with --window {bin_us / 1000:g}ms or re-export "
                            f"with --binsize {window_us / 1e6:g}")

    def events_counts(self, i: int) -> np.ndarray:
        """(2, H, W) ON/OFF counts of bin i. export.py stores ON − OFF (N, H, W); Maqueda et
        al.'s reduce_to_frame_based.py stores both (N, H, W, 2)."""
        d = self.h5["dvs_frame"][i]
        if d.ndim == 3:
            return np.moveaxis(d, -1, 0).astype(np.int32)
        d = d.astype(np.int32)
        return np.stack([np.maximum(d, 0), np.maximum(-d, 0)])

    def aps(self, i: int) -> np.ndarray:
        return self.h5["aps_frame"][i]

    def close(self) -> None:
        self.h5.close()
