"""Open-loop evaluation (`gefu-sim evaluate-offline`): the paper's Table II, Fig. 2, Fig. 3.

Each policy's checkpoint predicts the steering of every test sample of a cache (or of
recordings, cached first with the checkpoint's window); predictions, metrics with bootstrap
95 % intervals (overall and per condition), a markdown table beside the paper's reported
DDD17 numbers and the figures go to results/open_loop/<data>/.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gefu_sim.atomic import atomic_open, atomic_write_text
from gefu_sim.data.cache import Cache, build_cache, expand_sources, fingerprint, open_with
from gefu_sim.data.protocol import TEST, ProtocolConfig
from gefu_sim.data.reader import detect_format, open_h5
from gefu_sim.data.sequences import cache_segments, sequence_rows
from gefu_sim.errors import UserError
from gefu_sim.evaluation.metrics import BLOCK_S, bootstrap
from gefu_sim.policies.base import seed_name
from gefu_sim.policies.gefu_model import GefuModel
from gefu_sim.policies.specs import PolicySpec

# Table II of the paper (reported on DDD17; not reproduced here): (approach, input, EVA, RMSE deg)
PAPER_TABLE_II = [
    ("Bojarski et al. (PilotNet)", "grayscale", 0.16, 9.02),
    ("Xu et al. (FCN-LSTM)", "grayscale", 0.30, 8.19),
    ("Maqueda et al. 2018", "events", 0.82, 4.10),
    ("GEFU@1 APS", "grayscale ×3", 0.47, 3.66),
    ("GEFU@1 DVS", "ON, OFF, zeros", 0.79, 2.30),
    ("GEFU@1 CMB", "ON, OFF, grayscale", 0.83, 2.08),
    ("GEFU@2 DBL", "two ResNets, fused at pooling", 0.76, 2.45),
]
INPUT_NAMES = {"aps": "grayscale ×3", "dvs": "ON, OFF, zeros", "cmb": "ON, OFF, grayscale",
               "dbl": "grayscale ×3 + ON, OFF, zeros", "maqueda": "(ON − OFF) ×3",
               "dvs_voxel": "voxel grid, 5 bins", "cmb_voxel": "voxel grid (5 bins) + grayscale",
               "dvs_timesurface": "ON, OFF time surfaces, zeros"}
MODEL_NAMES = {"pilotnet": "PilotNet", "xu": "Xu et al. FCN-LSTM", "mid": "GEFU mid fusion (layer2)",
               "late": "GEFU late fusion (gated)"}


def approach_name(strategy: str, model: str, backbone: str = "") -> str:
    """The Table II row's name of a (strategy, model) pair; a Transformer backbone is named."""
    if model in MODEL_NAMES:
        name = MODEL_NAMES[model]
    elif strategy == "maqueda":
        name = "Maqueda et al. ON−OFF"
    else:
        name = f"{'GEFU@2' if strategy == 'dbl' else 'GEFU@1'} {strategy.upper()}"
    return name + (f", {backbone}" if backbone.startswith(("vit", "swin")) else "") + " (ours)"


# Which cache a folder's rows were scored on: metrics.csv merges policies scored one run after
# another, which is only a table of one data set while the cache stays the same.
DATA_FILE = "data.json"


def model_protocol(model: GefuModel) -> ProtocolConfig:
    """The protocol of the cache `model` was trained on (its checkpoint's), or the default one
    with its window for a checkpoint that predates the field."""
    stored = model.meta.get("protocol")
    return ProtocolConfig(**json.loads(stored)) if stored else ProtocolConfig(window_ms=model.window_ms)


def resolve_data(data: str | Path, model: GefuModel, cache_dir: Path = Path("data/cache")) -> Path:
    """A cache path as it is, or recordings (files/folders) cached once per fingerprint with
    `model`'s protocol, rotation and normalisation — a noise-free test drive has no training
    samples to fit a scaling on, and the models normalise with their own checkpoint's anyway."""
    path = Path(data)
    if path.is_file():
        with open_h5(path) as h5:
            if detect_format(h5) == "cache":
                return path
    sources = expand_sources([data])
    cfg = model_protocol(model)
    rotate180 = bool(model.meta.get("rotate180", False))  # turned as the model's training data were
    target = cache_dir / f"{path.stem}-{fingerprint(sources, cfg, 200, rotate180)}.h5"
    if not target.exists():
        build_cache(sources, target, cfg, rotate180=rotate180, scaling=(model.event_scaling, model.label_scaling))
    return target


def predict_split(model: GefuModel, cache: Cache, split: int = TEST, batch: int = 64, progress: bool = True):
    """(indices, predictions in degrees, gate values or None) over a split; a K-frame model reads
    each sample's K windows (gefu_sim/data/sequences.py), a gated model reports its gate."""
    idx = cache.indices(split)
    segments = cache_segments(cache) if model.frames > 1 else None

    def item(i: int) -> np.ndarray:
        if segments is None:
            return model.inputs(*cache.sample(i, model.spec.event_source))
        return np.concatenate([model.inputs(*cache.sample(int(r), model.spec.event_source))
                               for r in sequence_rows(segments, i, model.frames)])

    preds, gates = [], []
    for a in tqdm(range(0, len(idx), batch), desc="predict", unit="batch", disable=not progress, leave=False):
        preds.append(model.predict_deg(np.stack([item(int(i)) for i in idx[a : a + batch]])))
        if model.last_gate is not None:
            gates.append(model.last_gate)
    gate = np.concatenate(gates) if gates else None
    return idx, np.concatenate(preds) if preds else np.zeros(0), gate


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    with atomic_open(path, newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def evaluate_offline(specs: list[PolicySpec], data: str | Path, out_root: Path = Path("results/open_loop"),
                     profile: str | None = None, progress: bool = True, n_boot: int = 1000,
                     training_seeds: Mapping[str, Sequence[int]] | None = None) -> dict:
    """Score each spec's checkpoint on the cache's test split; `training_seeds` (policy → seeds)
    scores a study's further seeds too, filed as `<name>_seed<k>` (seed_name)."""
    models = {}
    for spec in specs:
        if spec.type != "gefu":
            raise UserError(f"policy {spec.name} ({spec.type}) has no open-loop model; evaluate-offline scores "
                            f"GEFU/PilotNet checkpoints")
        for seed in (training_seeds or {}).get(spec.name, (0,)):
            ckpt = spec.checkpoint_path(profile, training_seed=seed)
            if not ckpt.exists():
                raise UserError(f"policy {seed_name(spec.name, seed)}: checkpoint {ckpt} is missing; train it with "
                                f"`gefu-sim train --policy {spec.name} --data CACHE`")
            models[seed_name(spec.name, seed)] = (spec, GefuModel(ckpt, strategy=spec.strategy))
    cache_path = resolve_data(data, next(iter(models.values()))[1])
    cache = open_with(cache_path, (m.spec.event_source for _, m in models.values()), progress)
    if not len(cache.indices(TEST)):
        raise UserError(f"{cache_path}: no test samples (recordings shorter than the split's 40 s training part?)")
    for name, (_spec, model) in models.items():  # every model fits the data before anything is written
        if model.window_ms != cache.protocol.window_ms:
            raise UserError(f"policy {name} was trained with {model.window_ms} ms windows but {cache_path} has "
                            f"{cache.protocol.window_ms} ms; build a cache with --window {model.window_ms:g}ms")
        trained = model_protocol(model)
        # a checkpoint from before the rotation was stored says nothing about it
        if "rotate180" in model.meta and bool(model.meta["rotate180"]) != cache.rotate180:
            raise UserError(f"policy {name} was trained on images {'' if model.meta['rotate180'] else 'not '}turned by "
                            f"180° but {cache_path}'s are{'' if cache.rotate180 else ' not'}; build a cache "
                            f"{'with' if model.meta['rotate180'] else 'without'} --rotate180")
        # a checkpoint from before the protocol was stored says nothing about its look-ahead
        if "protocol" in model.meta and trained.lookahead_ms != cache.protocol.lookahead_ms:
            raise UserError(f"policy {name} was trained on labels {trained.lookahead_ms:g} ms ahead but {cache_path}'s "
                            f"are {cache.protocol.lookahead_ms:g} ms ahead; build a cache with --lookahead-ms "
                            f"{trained.lookahead_ms:g}")
    out = out_root / Path(data).stem
    _forget_other_data(out, cache.fingerprint, progress)
    # named before the first prediction file: a run cut off halfway leaves a folder that says
    # which cache its files are from, so the next run on another one clears them
    atomic_write_text(out / DATA_FILE, json.dumps({"cache": str(cache_path), "fingerprint": cache.fingerprint}))
    results = {}
    for name, (_spec, model) in models.items():
        idx, pred, gate = predict_split(model, cache, progress=progress)
        y = cache.steering_deg[idx]
        # late fusion's gate per sample: the weight on the grayscale branch (1 − it on the events)
        gate_cells = [[] for _ in idx] if gate is None else [[f"{g:.4f}"] for g in gate]
        _write_csv(out / f"predictions_{name}.csv",
                   ["index", "t_s", "recording", "condition", "steering_deg", "predicted_deg",
                    *([] if gate is None else ["gate_aps"])],
                   [[int(i), f"{cache.t_s[i]:.3f}", int(cache.recording[i]), cache.conditions[cache.condition[i]],
                     f"{y[k]:.4f}", f"{pred[k]:.4f}", *gate_cells[k]] for k, i in enumerate(idx)])
        condition = np.array(cache.conditions, dtype=object)[cache.condition[idx]]
        results[name] = score(y, pred, cache.recording[idx], condition, cache.protocol.window_ms, n_boot)
    write_metrics(out, results, {name: (spec.strategy, spec.model, model.meta.get("backbone", ""))
                                  for name, (spec, model) in models.items()})
    from gefu_sim.evaluation.figures import figure_gallery, figure_sequence

    figure_sequence(out, cache)
    figure_gallery(out, cache)
    return {"out": str(out), "cache": str(cache_path), "results": results}


def _forget_other_data(out: Path, fingerprint: str, progress: bool) -> None:
    """Remove a folder's metrics, table and predictions when they were scored on another cache
    than `fingerprint` (the same --data name, rebuilt or replaced): merged into this run's
    table they would put two data sets side by side, and the figures pair predictions with
    this cache's samples by position. A folder from before DATA_FILE is kept as it is."""
    stored = out / DATA_FILE
    if not stored.exists():
        return
    try:
        before = json.loads(stored.read_text()).get("fingerprint")
    except (ValueError, AttributeError):
        before = None
    if before == fingerprint:
        return
    old = [out / "metrics.csv", out / "table_ii.md", stored, *out.glob("predictions_*.csv")]
    if progress:
        print(f"{out}: scored on another cache before; its {len(old) - 3} prediction files and table start over")
    for path in old:
        path.unlink(missing_ok=True)


def score(y: np.ndarray, pred: np.ndarray, recording: np.ndarray, condition: np.ndarray, window_ms: float,
          n_boot: int = 1000) -> dict[str, dict]:
    """{group: {metric: (value, lo, hi), "n"}} over all samples ("all") and each condition. y,
    pred: (N,) degrees in time order within each recording; recording, condition: (N,) labels of
    each sample. Intervals: metrics.bootstrap with BLOCK_S blocks of consecutive windows."""
    block = max(1, round(BLOCK_S * 1000 / window_ms))
    groups = {"all": np.ones(len(y), bool)} | {str(c): condition == c for c in dict.fromkeys(condition)}
    return {g: {**bootstrap(y[m], pred[m], n_boot=n_boot, block=block, groups=recording[m]), "n": int(m.sum())}
            for g, m in groups.items() if m.sum() > 1}


def rescored(out: Path, window_ms: float, n_boot: int = 1000) -> tuple[dict, dict]:
    """(results, info) for `write_metrics`: the metrics of `out` again from its
    predictions_<policy>.csv (the per-sample predictions evaluate_offline stored), with today's
    intervals — for a change of the statistics, no model is run. Reads only."""
    with open(out / "metrics.csv") as fh:
        info = {r["policy"]: (r["strategy"], r["model"], r.get("backbone", "")) for r in csv.DictReader(fh)}
    results = {}
    for name in info:
        with open(out / f"predictions_{name}.csv") as fh:
            rows = list(csv.DictReader(fh))
        y, pred = (np.array([float(r[k]) for r in rows]) for k in ("steering_deg", "predicted_deg"))
        results[name] = score(y, pred, np.array([int(r["recording"]) for r in rows]),
                              np.array([r["condition"] for r in rows], dtype=object), window_ms, n_boot)
    return results, info


def write_metrics(out: Path, results: dict, info: dict[str, tuple[str, str, str]], merge: bool = True) -> Path:
    """metrics.csv (merged with earlier policies on the same data unless not `merge`) and
    table_ii.md; info: policy → (strategy, model, backbone)."""
    path = out / "metrics.csv"
    rows = {}
    if path.exists() and merge:
        with open(path) as fh:
            for r in csv.DictReader(fh):
                rows[(r["policy"], r["condition"])] = r
    for name, groups in results.items():
        strategy, model, backbone = info[name]
        for g, m in groups.items():
            rows[(name, g)] = {"policy": name, "strategy": strategy, "model": model, "backbone": backbone,
                               "condition": g, "n": m["n"],
                               **{f"{k}{suffix}": f"{v[i]:.4f}" for k, v in m.items() if k != "n"
                                  for i, suffix in ((0, ""), (1, "_lo"), (2, "_hi"))}}
    header = ["policy", "strategy", "model", "backbone", "condition", "n", "rmse_deg", "rmse_deg_lo", "rmse_deg_hi",
              "eva", "eva_lo", "eva_hi", "direction_acc", "direction_acc_lo", "direction_acc_hi"]
    ordered = sorted(rows.values(), key=lambda r: (r["policy"], r["condition"]))
    _write_csv(path, header, [[r.get(h, "") for h in header] for r in ordered])
    write_table_ii(out)
    return path


def write_table_ii(out: Path) -> Path:
    """table_ii.md from out/metrics.csv: the paper's Table II, then one row per scored policy and
    training seed (whole test split)."""
    with open(out / "metrics.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["condition"] == "all"]
    lines = [f"# Open-loop results on `{out.name}` (test split)", "",
             "| approach | policy | input | EVA | RMSE (deg) | direction acc. | source |", "|---|---|---|---|---|---|---|"]
    for approach, inp, eva, rmse in PAPER_TABLE_II:
        lines.append(f"| {approach} | | {inp} | {eva:.2f} | {rmse:.2f} | | reported in the paper, on DDD17 |")
    for r in sorted(rows, key=lambda r: r["policy"]):
        label = approach_name(r["strategy"], r["model"], r.get("backbone", ""))
        lines.append(f"| {label} | {r['policy']} | {INPUT_NAMES.get(r['strategy'], r['strategy'])} | {float(r['eva']):.2f} "
                     f"[{float(r['eva_lo']):.2f}, {float(r['eva_hi']):.2f}] | {float(r['rmse_deg']):.2f} "
                     f"[{float(r['rmse_deg_lo']):.2f}, {float(r['rmse_deg_hi']):.2f}] | {float(r['direction_acc']):.2f} | "
                     f"gefu-sim, measured on {out.name} |")
    lines += ["", "Brackets: bootstrap 95 % intervals. Per-condition rows are in metrics.csv. The paper's numbers are "
              "DDD17 results copied from its Table II for orientation; ours come from this repository's code on the data "
              "named above, so the two are not directly comparable. `_seed<k>`: the same model trained with seed k."]
    atomic_write_text(out / "table_ii.md", "\n".join(lines) + "\n")
    return out / "table_ii.md"
