"""The training cache: recordings → aligned, cropped, split samples in one chunked HDF5 file.

Layout (N samples; S×S the crop):
  aps           uint8  (N, S, S)      latest APS frame at the window's end (sample-and-hold)
  events        uint8  (N, 2, S, S)   ON/OFF counts of the window, saturating at 255
  steering_deg  float32 (N,)          steering-wheel angle at window end + look-ahead (ISO)
  speed_kmh     float32 (N,)
  t_s           float64 (N,)          window end, s since the recording's first event
  recording     int16  (N,)           index into attrs["sources"]
  condition     int16  (N,)           index into attrs["conditions"]
  split         uint8  (N,)           0 train, 1 test, 2 train sample dropped (balancing/slow),
                                       3 test sample below the scoring speed
  voxel         uint8  (N, 5, S, S)   optional: the window's voxel grid, as stored codes
  time_surface  uint8  (N, 2, S, S)   optional: the time surface at the window's end, as codes
attrs: gefu_format="cache", protocol, crop, sources, conditions, event_scaling and
label_scaling (JSON, fitted on the kept training samples), fingerprint, rotate180.

The temporal representations (gefu_sim/sensors/event_representations.py) are added on demand
by `add_representation` — by training a policy that reads one, or `gefu-sim dataset build
--representations` — from the same raw recordings, so a cache and its checkpoints stay valid.

Built streaming, one recording and one batch at a time (memory independent of length),
into a temporary file renamed on success.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from gefu_sim.atomic import atomic_path
from gefu_sim.data.ddd17_format import DVS_SHAPE
from gefu_sim.data.protocol import DROPPED, SLOW, TEST, TRAIN, LabelScaling, ProtocolConfig, balance, split_codes
from gefu_sim.data.reader import DataError, ExportRecording, RawRecording, detect_format, open_h5
from gefu_sim.sensors.event_representations import REPRESENTATIONS, RepresentationStream
from gefu_sim.sensors.inputs import EventScaling, EventStatsAccumulator, crop

CROP = 200
BATCH = 256
CHUNK = 32
# Training reads samples in random order, so a compressed chunk is decompressed whole for one
# sample: with 32 event frames per chunk (2.5 MB, past h5py's 1 MB chunk cache) one read took
# 7 ms, which capped quick training at ~50 samples/s; one frame per chunk reads in 0.4 ms at
# the same file size. Uncompressed APS chunks are read partially, so they keep CHUNK.
EVENT_CHUNK = 1


# Version 2: windows are (t, t + w] (a window owns the events and the APS frame stamped at its
# end, as a closed-loop step does); version 1 paired each window's events with the frame of
# its start. Caches and checkpoints built on version 1 are rebuilt (their fingerprint differs).
# Version 3: a recording split by the protocol classes a window by the time it covers, and drops
# the windows whose look-ahead label crosses a train/test boundary (protocol.split_codes).
# Version 4: a raw recording's windows whose label (or speed) time lies outside its signals'
# span are left out, rather than labelled with the nearest sample (RawRecording.signal_covers).
WINDOW_VERSION = 4


def fingerprint(paths: list[Path], cfg: ProtocolConfig, crop_px: int, rotate180: bool = False) -> str:
    """Identity of a cache's inputs: the protocol, the crop, the rotation and each source's name,
    size and modification time (make's and rsync's quick check). The folder is left out so that
    a checkout moved or renamed with its data (mv, cp -a) keeps its cache and checkpoints."""
    h = hashlib.sha256(cfg.to_json().encode() + str(crop_px).encode() + f"windows v{WINDOW_VERSION}".encode()
                       + (b" rotated 180" if rotate180 else b""))
    for p in paths:
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def expand_sources(sources: list[str | Path]) -> list[Path]:
    """Files, or folders of .hdf5/.h5 files, in a stable order."""
    out = []
    for s in map(Path, sources):
        if s.is_dir():
            found = sorted([*s.glob("*.hdf5"), *s.glob("*.h5")])
            if not found:
                raise DataError(f"{s}: folder holds no .hdf5/.h5 recordings")
            out.extend(found)
        elif s.exists():
            out.append(s)
        else:
            raise DataError(f"{s}: no such file or folder")
    return out


class _Samples:
    """Append-only writer of the cache's datasets, batch by batch."""

    def __init__(self, h5: h5py.File, crop_px: int) -> None:
        self.h5, self.n = h5, 0
        s = crop_px
        spec = {
            "aps": ((s, s), np.uint8), "events": ((2, s, s), np.uint8), "steering_deg": ((), np.float32),
            "speed_kmh": ((), np.float32), "t_s": ((), np.float64), "recording": ((), np.int16),
            "condition": ((), np.int16), "split": ((), np.uint8),
        }
        for name, (shape, dtype) in spec.items():
            # Measured on sim data: lzf shrinks the sparse event counts ~9x but APS frames only ~1.4x
            # at most of the write time, so APS stays uncompressed.
            compression, chunk = ("lzf", EVENT_CHUNK) if name == "events" else (None, CHUNK)
            h5.create_dataset(name, (0, *shape), dtype=dtype, maxshape=(None, *shape), chunks=(chunk, *shape),
                              compression=compression)

    def append(self, batch: dict[str, np.ndarray]) -> None:
        k = len(batch["split"])
        for name, values in batch.items():
            ds = self.h5[name]
            ds.resize((self.n + k, *ds.shape[1:]))
            ds[self.n : self.n + k] = values
        self.n += k


def _raw_samples(rec: RawRecording, cfg: ProtocolConfig, crop_px: int):
    """Yield per-window (aps, events, t_end_us, host_offset, n_events) of a raw recording."""
    latest = None
    for win in rec.iter_counts(cfg.window_us):
        if win.frames:
            latest = win.frames[-1][1]
        if latest is None:
            continue  # no APS frame yet: nothing to pair the events with
        yield (crop(latest, crop_px, crop_px), np.minimum(crop(win.counts, crop_px, crop_px), 255).astype(np.uint8),
               win.t_end_us, win.host_offset_us, win.n_events)


def build_cache(sources: list[str | Path], out: str | Path, cfg: ProtocolConfig = ProtocolConfig(),
                crop_px: int = CROP, rotate180: bool = False, progress: bool = True,
                scaling: tuple[EventScaling, LabelScaling] | None = None) -> dict:
    """Turn recordings (raw or export) into a training cache. Returns a summary dict.

    scaling: the (event, label) scaling to store instead of fitting them on the training
    samples — for a test-only cache (a sweep's recordings), which has none to fit on and is
    scored by models that bring their own."""
    paths = expand_sources(sources)
    out = Path(out)
    if out.exists() and out.resolve() in {p.resolve() for p in paths}:
        raise DataError(f"{out}: --out is one of the sources (it would be replaced by the cache); pick another path")
    kinds = [_validate(p, rotate180, cfg) for p in paths]  # every source checked before any work
    rng = np.random.default_rng(cfg.seed)
    conditions: list[str] = []
    stats = EventStatsAccumulator()
    n_events = 0
    train_labels = []
    with atomic_path(out) as tmp:
        with h5py.File(tmp, "w") as h5:
            samples = _Samples(h5, crop_px)
            for rec_index, (path, kind) in enumerate(zip(tqdm(paths, desc="dataset build", unit="recording",
                                                                   disable=not progress), kinds)):
                if kind == "raw":
                    n_events += _add_raw(RawRecording(path, rotate180=rotate180), rec_index, cfg, crop_px, samples,
                                         conditions, stats, train_labels, rng, progress)
                elif kind == "export":
                    _add_export(ExportRecording(path), rec_index, cfg, crop_px, samples, conditions, stats,
                                train_labels, rng, rotate180)
            if samples.n == 0:
                raise DataError("the sources produced no samples (are the recordings shorter than one window?)")
            if scaling is None and not np.concatenate(train_labels or [np.zeros(0)]).size:
                raise DataError("no training samples: recordings shorter than the split's train_s, or all dropped "
                                "by balancing or the training speed threshold")
            h5.attrs["gefu_format"] = "cache"
            h5.attrs["protocol"] = cfg.to_json()
            h5.attrs["crop"] = crop_px
            h5.attrs["sources"] = json.dumps([str(p) for p in paths])
            h5.attrs["conditions"] = json.dumps(conditions)
            events_scaling, labels_scaling = scaling or (stats.finish(), LabelScaling.fit(np.concatenate(train_labels)))
            h5.attrs["event_scaling"] = json.dumps(events_scaling.to_dict())
            h5.attrs["label_scaling"] = json.dumps(labels_scaling.to_dict())
            h5.attrs["fingerprint"] = fingerprint(paths, cfg, crop_px, rotate180)
            h5.attrs["rotate180"] = bool(rotate180)
            split = h5["split"][:]
            summary = {"out": str(out), "samples": int(samples.n), "events": int(n_events),
                       "train": int(np.sum(split == TRAIN)), "test": int(np.sum(split == TEST)),
                       "dropped": int(np.sum(split == DROPPED)), "test_slow": int(np.sum(split == SLOW)),
                       "recordings": len(paths)}
    return summary


def _validate(path: Path, rotate180: bool, cfg: ProtocolConfig) -> str:
    """Open a source once (the readers check streams, clocks and signals); its format."""
    with open_h5(path) as probe:
        kind = detect_format(probe)
    if kind == "raw":
        rec = RawRecording(path, rotate180=rotate180)
        for needed in ("steering_wheel_angle", "vehicle_speed"):
            if needed not in rec.signals or len(rec.signals[needed][0]) == 0:
                rec.close()
                raise DataError(f"{path}: missing signal {needed}; DDD17 recordings carry it in /{needed}/data")
        rec.close()
    elif kind == "export":
        rec = ExportRecording(path)
        missing = [n for n in ("steering_wheel_angle", "vehicle_speed") if n not in rec.signals]
        try:
            if missing:
                raise DataError(f"{path}: the export lacks the {missing[0]} column")
            rec.check_bins(cfg.window_us)
        finally:
            rec.close()
    else:
        raise DataError(f"{path}: neither a raw DDD17 recording nor a ddd20-utils export"
                        + (" (it is already a gefu-sim cache)" if kind == "cache" else ""))
    return kind


def recording_split(t_s: np.ndarray, cfg: ProtocolConfig, role: str | None) -> np.ndarray:
    """Split codes of a recording's windows: all TRAIN or all TEST for a recording made for one
    split, else the protocol's split inside the recording."""
    if role is None:
        return split_codes(t_s, cfg)
    if role not in ("train", "test"):
        raise DataError(f"recording split {role!r} is neither train nor test")
    return np.full(len(t_s), TRAIN if role == "train" else TEST, np.uint8)


def _finish_batch(batch, rec_index, cond_index, t0_us, cfg, rng, stats, train_labels, samples, steering, speed, role=None):
    t_s = (np.array(batch["t_end"]) - t0_us) * 1e-6
    split = balance(recording_split(t_s, cfg, role), steering, speed, cfg, rng)
    events = np.stack(batch["events"])
    stats.update(events[split == TRAIN])
    train_labels.append(steering[split == TRAIN])
    samples.append({
        "aps": np.stack(batch["aps"]), "events": events, "steering_deg": steering.astype(np.float32),
        "speed_kmh": speed.astype(np.float32), "t_s": t_s, "recording": np.full(len(t_s), rec_index, np.int16),
        "condition": np.full(len(t_s), cond_index, np.int16), "split": split,
    })


def _condition_index(conditions: list[str], name: str) -> int:
    if name not in conditions:
        conditions.append(name)
    return conditions.index(name)


def _add_raw(rec, rec_index, cfg, crop_px, samples, conditions, stats, train_labels, rng, progress) -> int:
    cond = _condition_index(conditions, rec.condition)
    batch = {"aps": [], "events": [], "t_end": [], "offset": []}
    t0 = None
    n_events = 0
    total = (rec.host_end_us - rec.host_start_us) / cfg.window_us
    bar = tqdm(total=int(total), desc=rec.path.name, unit="window", disable=not progress, leave=False)

    def flush():
        t_end = np.array(batch["t_end"])
        host = t_end + np.array(batch["offset"])
        label_host = host + int(cfg.lookahead_ms * 1000)
        # a window whose label or speed time lies outside the signals' recording has no label of
        # its own (sample-and-hold would freeze the last one): it is left out of the cache
        keep = rec.signal_covers("steering_wheel_angle", label_host) & rec.signal_covers("vehicle_speed", host)
        if keep.any():
            kept = {k: [x for x, ok in zip(v, keep) if ok] for k, v in batch.items()}
            _finish_batch(kept, rec_index, cond, t0, cfg, rng, stats, train_labels, samples,
                          rec.signal_at("steering_wheel_angle", label_host[keep]),
                          rec.signal_at("vehicle_speed", host[keep]), rec.split)
        for v in batch.values():
            v.clear()

    for aps, events, t_end, offset, n in _raw_samples(rec, cfg, crop_px):
        t0 = t_end - cfg.window_us if t0 is None else t0
        batch["aps"].append(aps)
        batch["events"].append(events)
        batch["t_end"].append(t_end)
        batch["offset"].append(offset)
        n_events += n
        bar.update(1)
        if len(batch["t_end"]) >= BATCH:
            flush()
    if batch["t_end"]:
        flush()
    bar.close()
    rec.close()
    return n_events


def _add_export(rec: ExportRecording, rec_index, cfg, crop_px, samples, conditions, stats, train_labels, rng,
                rotate180: bool = False) -> None:
    cond = _condition_index(conditions, rec.condition)
    turn = (lambda a: a[..., ::-1, ::-1]) if rotate180 else (lambda a: a)  # as RawRecording turns frames and events
    t_us = (rec.timestamp_s * 1e6).astype(np.int64)
    bin_us = rec.bin_us or cfg.window_us  # checked to be the window (ExportRecording.check_bins)
    steps = int(round(cfg.lookahead_ms * 1000 / max(bin_us, 1)))
    steer_all = rec.signals["steering_wheel_angle"]
    # a bin whose look-ahead label lies past the export's last bin has none of its own (the raw
    # path leaves such windows out too: RawRecording.signal_covers)
    n = rec.n - steps
    for a in range(0, max(n, 0), BATCH):
        idx = np.arange(a, min(a + BATCH, n))
        batch = {
            "aps": [crop(turn(rec.aps(i)), crop_px, crop_px) for i in idx],
            "events": [np.minimum(crop(turn(rec.events_counts(i)), crop_px, crop_px), 255).astype(np.uint8) for i in idx],
            "t_end": list(t_us[idx] + bin_us),  # export timestamps are bin starts
        }
        steering = steer_all[idx + steps]
        speed = rec.signals["vehicle_speed"][idx]
        _finish_batch(batch, rec_index, cond, t_us[0], cfg, rng, stats, train_labels, samples, steering, speed)
    rec.close()


class Cache:
    """Read access to a cache file (metadata at open; arrays on demand)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        with open_h5(self.path) as h5:
            if detect_format(h5) != "cache":
                raise DataError(f"{self.path}: not a gefu-sim cache; build one with `gefu-sim dataset build`")
            try:
                self._read_meta(h5)
            except (KeyError, ValueError, TypeError, OSError, AttributeError) as exc:  # ConfigError is a ValueError
                raise DataError(f"{self.path}: damaged cache ({type(exc).__name__}: {exc}); rebuild it with "
                                "`gefu-sim dataset build`") from None
        self._h5 = None

    def _read_meta(self, h5: h5py.File) -> None:
        """Attributes and per-sample columns (all but the images) of an open cache."""
        a = h5.attrs
        try:
            self.protocol = ProtocolConfig(**json.loads(a["protocol"]))
        except TypeError:  # written by an earlier protocol version (other fields)
            raise DataError(f"{self.path}: cache from an older gefu-sim protocol; rebuild it with "
                            "`gefu-sim dataset build`") from None
        self.crop = int(a["crop"])
        self.sources = json.loads(a["sources"])
        self.conditions = json.loads(a["conditions"])
        self.event_scaling = EventScaling.from_dict(json.loads(a["event_scaling"]))
        self.label_scaling = LabelScaling.from_dict(json.loads(a["label_scaling"]))
        self.fingerprint = str(a["fingerprint"])
        self.rotate180 = bool(a.get("rotate180", False))
        self.representations = tuple(n for n in REPRESENTATIONS if n in h5)
        self.split = h5["split"][:]
        self.steering_deg = h5["steering_deg"][:]
        self.speed_kmh = h5["speed_kmh"][:]
        self.condition = h5["condition"][:]
        self.t_s = h5["t_s"][:]
        self.recording = h5["recording"][:]
        for name in ("aps", "events"):
            if name not in h5:
                raise KeyError(f"no {name} dataset")

    def __len__(self) -> int:
        return len(self.split)

    def indices(self, split: int) -> np.ndarray:
        return np.flatnonzero(self.split == split)

    def sample(self, i: int, source: str = "counts") -> tuple[np.ndarray, np.ndarray]:
        """(aps S×S uint8, events C×S×S uint8) of sample i: the ON/OFF counts, or the codes of a
        temporal representation (source "voxel" or "time_surface"); opens the file per process."""
        if self._h5 is None or self._pid != os.getpid():
            self._h5, self._pid = h5py.File(self.path, "r"), os.getpid()
        if source != "counts" and source not in self.representations:
            raise DataError(f"{self.path}: the cache holds no {source} representation; add it with "
                            f"`gefu-sim dataset build --representations {source}`")
        return self._h5["aps"][i], self._h5["events" if source == "counts" else source][i]

    def __getstate__(self):  # DataLoader workers reopen the file themselves
        state = dict(self.__dict__)
        state["_h5"] = None
        return state


def _event_windows(rec: RawRecording, window_us: int):
    """(t_end_us, events) of a raw recording's windows, the same windows as iter_counts (both
    start at the first packet and cut (t, t + window_us]), with a flag: has an APS frame
    arrived by this window's end (the cache's rows start at the first such window)."""
    seen_frame = False
    for win in rec.iter_windows(window_us):
        seen_frame = seen_frame or bool(win.frames)
        yield win.t_end_us, win.events, seen_frame


def require_raw(sources: list[Path], name: str) -> None:
    """The temporal representation `name` is computed from events: every source must be a raw
    recording (a ddd20-utils export holds counts)."""
    for src in sources:
        with open_h5(src) as probe:
            if detect_format(probe) != "raw":
                raise DataError(f"{src}: a ddd20-utils export holds event counts, not events; the {name} "
                                "input needs the raw recordings")


def add_representation(path: str | Path, name: str, progress: bool = True) -> None:
    """Add the temporal representation `name` ("voxel", "time_surface") of every sample to a
    cache, in place, from its raw recordings: computed on the whole sensor over each recording's
    continuous event stream (the time surface carries its state from the recording's start, as
    the closed loop carries it from the episode's), then cropped like the counts. Written under
    a temporary name and renamed when complete, so an interrupted run leaves no half dataset."""
    if name not in REPRESENTATIONS:
        raise DataError(f"unknown event representation {name!r}; choose one of {', '.join(REPRESENTATIONS)}")
    cache = Cache(path)
    if name in cache.representations:
        return
    sources = [Path(s) for s in cache.sources]
    if any(not s.exists() for s in sources) or \
            fingerprint(sources, cache.protocol, cache.crop, cache.rotate180) != cache.fingerprint:
        raise DataError(f"{path}: its recordings are missing or changed since it was built; the {name} input is "
                        "computed from them: rebuild the cache with `gefu-sim dataset build`")
    require_raw(sources, name)  # before the cache is opened for writing
    window_us, s_px = cache.protocol.window_us, cache.crop
    h, w = DVS_SHAPE
    partial = f"{name}.partial"
    with h5py.File(path, "a") as h5:
        if partial in h5:
            del h5[partial]  # left by an interrupted run
        stream = RepresentationStream(name, w, h, window_us)
        ds = h5.create_dataset(partial, (len(cache), stream.channels, s_px, s_px), np.uint8,
                               chunks=(EVENT_CHUNK, stream.channels, s_px, s_px), compression="lzf")
        for rec_index, src in enumerate(tqdm(sources, desc=f"{name} representation", unit="recording",
                                             disable=not progress)):
            rows = np.flatnonzero(cache.recording == rec_index)
            rec = RawRecording(src, rotate180=cache.rotate180)
            stream.reset()
            k, t0 = 0, None
            for t_end, events, started in _event_windows(rec, window_us):
                codes = stream.window(events, t_end)
                if not started or k >= len(rows):
                    continue
                t0 = t_end - window_us if t0 is None else t0
                if (t_end - t0) < cache.t_s[rows[k]] * 1e6 - 1:
                    continue  # a window the cache left out (its label lay outside the signals' span)
                if abs((t_end - t0) - cache.t_s[rows[k]] * 1e6) > 1:
                    raise DataError(f"{path}: window {k} of {src.name} ends at {(t_end - t0) / 1e6:.6f} s, the cache's "
                                    f"row at {cache.t_s[rows[k]]:.6f} s; rebuild the cache with `gefu-sim dataset build`")
                ds[rows[k]] = crop(codes, s_px, s_px)
                k += 1
            rec.close()
            if k != len(rows):
                raise DataError(f"{path}: {src.name} gave {k} windows for the cache's {len(rows)}; rebuild the cache")
        h5.move(partial, name)


def open_with(path: str | Path, sources: Iterable[str] = (), progress: bool = True) -> Cache:
    """The cache at `path`, with every temporal representation in `sources` added first where it
    is missing ("counts" needs nothing): what training and scoring a policy call."""
    for source in dict.fromkeys(sources):
        if source != "counts" and source not in Cache(path).representations:
            add_representation(path, source, progress)
    return Cache(path)
