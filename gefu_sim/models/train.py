"""Training a GEFU policy on a cache (`gefu-sim train`), single process or under torchrun.

MSE on the normalised label (clipped at mean ± 3σ, scaled to [−1, 1]), Adam, cosine learning
rate over the profile's epochs, early stopping on a validation part of the training split
(the last 20 % of every training window: the 8 s before each test part), deterministic
data order and augmentation per (seed, epoch), resume from the last finished epoch, a
progress bar and a per-epoch CSV log (TensorBoard too when it is installed).

Multi-process: `torchrun --nproc_per_node=N -m gefu_sim.cli train ...` runs DistributedData-
Parallel (gloo on CPU, NCCL on GPU); each rank takes an equal share of every global batch, so
the gradient equals the single-process one on the same global batch (exactly for PilotNet; for
the ResNets on CPU, BatchNorm normalises each rank's share with that share's own statistics).
On GPU BatchNorm is SyncBatchNorm. On CPU it cannot be (torch 2.14: DistributedDataParallel
refuses SyncBatchNorm on CPU modules, "SyncBatchNorm layers only work with GPU modules", and
its forward wants a GPU tensor), so after every epoch the BatchNorm running statistics are
averaged over the ranks: every rank validates, and rank 0 saves, the same weights. Every
decision that changes control flow (improved, early stop, where a resume starts) is taken from
numbers gathered from all ranks and summed in rank order, so it is bit-identical on every rank
and no rank can stop while another waits in a collective. Validation is split over the ranks.
"""

from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader
from tqdm import tqdm

from gefu_sim.atomic import atomic_write_text
from gefu_sim.data.cache import Cache, open_with
from gefu_sim.data.ddd17_format import DVS_SHAPE
from gefu_sim.data.protocol import TRAIN, AugmentConfig, validation_gap_rows, validation_rows
from gefu_sim.data.reader import DataError
from gefu_sim.data.torch_dataset import CacheDataset
from gefu_sim.machine import cpu_has_bf16_matmul
from gefu_sim.models.backbones import input_size_for, learning_rate
from gefu_sim.models.checkpoint import (
    load_tensors,
    optimizer_tensors,
    read_resume_meta,
    remove_resume_state,
    restore_optimizer,
    resume_state_path,
    save_checkpoint,
    save_tensors,
)
from gefu_sim.models.networks import architecture_for, build_model, count_parameters, input_channels
from gefu_sim.models.profiles import TrainProfile
from gefu_sim.policies.specs import PolicySpec
from gefu_sim.sensors.inputs import InputSpec


def default_device(device: str | None = None) -> torch.device:
    """`device` if given, else CUDA where there is one, else the CPU: where training, inference
    and their benchmarks run."""
    return torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))


def use_bf16(profile: TrainProfile, device: torch.device) -> bool:
    if profile.bf16 != "auto":
        return profile.bf16 == "on"
    return torch.cuda.is_bf16_supported() if device.type == "cuda" else cpu_has_bf16_matmul()


# How validation samples are chosen (recorded in each checkpoint: a study retrains its models
# when it changes). v2: a recording made wholly for training validates on the last 20 % of each
# of its sequences; v1 applied the protocol's 40 s train part to such recordings too, which put
# 28 of every 60 s (43 % of the training samples) into validation.
# v3: in a recording split by the protocol, the stretch ends at train_s less the look-ahead (where
# its last training window ends), so the share stays 20 % at any look-ahead; and a training
# window whose look-ahead label lies in validation time is not trained on.
VALIDATION = "last 20% of each training stretch (v3)"
# How a K-frame model's sequences are cut (data/sequences.py): v3 at the validation boundary
# above and at the protocol's stretches (v2 had no stretch cut, so a window dropped at a
# boundary carried test time into the next training sequence; v1 cut at the older rule's 32 s).
# Recorded in every checkpoint; `reproduce` retrains a K-frame model trained under another.
SEQUENCES = "segments at validation_rows and protocol_stretch (v3)"


def validation_mask(cache: Cache, idx: np.ndarray) -> np.ndarray:
    """(len(idx),) bool: the training samples `idx` that validate — the last 20 % of each
    training stretch (data.protocol.validation_rows, the rule the K-frame sequences are cut at)."""
    return _split_training(cache, idx)[1]


def _split_training(cache: Cache, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(train, validate) bool masks over the training samples `idx`. A sample before the
    validation boundary whose look-ahead label lies past it is in neither (validation_gap_rows)."""
    args = (cache.t_s, cache.recording, cache.split, cache.protocol)
    val = validation_rows(*args)[idx]
    if not val.any() or val.all():  # tiny caches: fall back to the last 10 % in time
        val = np.zeros(len(idx), bool)
        val[int(0.9 * len(idx)):] = True
        return ~val, val
    return ~val & ~validation_gap_rows(*args)[idx], val


def input_spec(strategy: str, cache: Cache, profile: TrainProfile, backbone: str = "resnet18") -> InputSpec:
    """The crop and resize a model trains on: the profile's size, or the size a backbone fixes
    (ViT-B/16: 224)."""
    wanted = profile.input_size or cache.crop
    size = input_size_for(backbone, wanted) if backbone != "none" else wanted
    return InputSpec(strategy=strategy, crop_height=cache.crop, crop_width=cache.crop, size=None if size == cache.crop else size)


class _Distributed:
    def __init__(self) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))  # set by torchrun
        self.rank = int(os.environ.get("RANK", "0"))
        self.active = self.world > 1
        if self.active and not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")

    def close(self) -> None:
        if self.active and dist.is_initialized():
            dist.destroy_process_group()

    def gather(self, values: np.ndarray, device: torch.device) -> np.ndarray:
        """(K,) values of this rank → (world, K) float64, row r from rank r; the same on every rank.

        A gather rather than an all_reduce: the backend picks an all_reduce's summation order,
        while a sum of the gathered rows in rank order is the same arithmetic on every rank.
        """
        local = torch.as_tensor(np.asarray(values, np.float64), device=device)
        if not self.active:
            return local.cpu().numpy()[None]
        rows = [torch.empty_like(local) for _ in range(self.world)]
        dist.all_gather(rows, local)  # NCCL needs `device` to be this rank's GPU
        return torch.stack(rows).cpu().numpy()

    def sum(self, values: np.ndarray, device: torch.device) -> np.ndarray:
        """(K,) → (K,) float64 sum over ranks, bit-identical on every rank (see gather)."""
        rows = self.gather(values, device)
        total = rows[0].copy()
        for row in rows[1:]:  # an explicit order: no reduction algorithm in between
            total += row
        return total


def _rank_order(n_train: int, batch: int, seed: int, epoch: int, limit: int | None, rank: int, world: int):
    """This rank's sample positions for the epoch: an equal slice of every global batch."""
    perm = np.random.default_rng((seed, epoch)).permutation(n_train)
    if limit:
        perm = perm[:limit]
    n_batches = len(perm) // batch
    if n_batches == 0:
        raise ValueError(f"training split ({len(perm)} samples) is smaller than one batch ({batch})")
    global_batches = perm[: n_batches * batch].reshape(n_batches, batch)
    return global_batches[:, rank::world].reshape(-1)


def _evaluate(model, loader, device, bf16: bool) -> tuple[np.ndarray, np.ndarray]:
    """(predictions (N,), labels (N,)), normalised, on this rank's share of validation (N may be 0)."""
    model.eval()
    preds, labels = [np.zeros(0, np.float32)], [np.zeros(0, np.float32)]
    with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
        for x, y in loader:
            x = x.to(device).contiguous(memory_format=torch.channels_last)
            preds.append(model(x).float().cpu().numpy()[:, 0])
            labels.append(y.numpy()[:, 0])
    return np.concatenate(preds), np.concatenate(labels)


def _average_batchnorm_statistics(model: torch.nn.Module, ddp: _Distributed, device: torch.device) -> None:
    """Replace every BatchNorm's running_mean, running_var and num_batches_tracked by their mean
    over the ranks, in place. Each rank's running statistics have seen that rank's share of the
    last batch (DistributedDataParallel broadcasts rank 0's buffers before each forward, not
    after), so without this the ranks would validate different models and could disagree."""
    if not ddp.active:
        return
    buffers = [b for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
               for b in (m.running_mean, m.running_var, m.num_batches_tracked) if b is not None]
    if not buffers:  # PilotNet
        return
    # float64 holds float32 statistics and int64 batch counts below 2**53 exactly.
    flat = torch.cat([b.detach().double().flatten() for b in buffers]).cpu().numpy()
    mean = ddp.sum(flat, device) / ddp.world
    offset = 0
    with torch.no_grad():
        for b in buffers:
            chunk = torch.from_numpy(mean[offset:offset + b.numel()]).view(b.shape)
            b.copy_(chunk if b.is_floating_point() else chunk.round())
            offset += b.numel()


def train_policy(spec: PolicySpec, cache_path: str | Path, profile: TrainProfile, checkpoint: str | Path,
                 seed: int = 0, resume: bool = True, progress: bool = True, imagenet_weights: str | None = None,
                 device: str | None = None, log_dir: str | Path | None = None) -> dict:
    """Train `spec` on the cache; writes the best checkpoint and returns a summary."""
    ddp = _Distributed()
    dev = default_device(device)
    if dev.type == "cuda" and ddp.active:
        dev = torch.device("cuda", ddp.rank % torch.cuda.device_count())
    checkpoint = Path(checkpoint)
    resume_path = resume_state_path(checkpoint)
    log_path = Path(log_dir or checkpoint.parent) / f"{checkpoint.stem}.log.csv"
    try:
        cache = Cache(cache_path)
        arch = architecture_for(spec.strategy, spec.model)
        backbone = spec.backbone_for(profile)
        spec_in = input_spec(spec.strategy, cache, profile, backbone)
        if spec_in.event_source not in ("counts", *cache.representations):
            if ddp.active:
                raise DataError(f"{cache_path}: add the {spec_in.event_source} representation before a distributed "
                                f"run: `gefu-sim dataset build --representations {spec_in.event_source} ...`")
            cache = open_with(cache_path, [spec_in.event_source], progress)
        frames = spec.sequence_frames
        size = spec_in.size or cache.crop
        train_all = cache.indices(TRAIN)
        train_mask, val_mask = _split_training(cache, train_all)
        train_idx, val_idx = train_all[train_mask], train_all[val_mask]
        batch = profile.batch_size
        if batch % ddp.world:
            raise ValueError(f"batch size {batch} is not divisible by the {ddp.world} processes")

        torch.manual_seed(seed)
        model = build_model(arch, backbone, imagenet_weights, input_size=size, frames=frames,
                            in_channels=input_channels(arch, spec_in.channels))
        model = model.to(dev).to(memory_format=torch.channels_last)
        if ddp.active and dev.type == "cuda":
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        # fused: one kernel over all parameters; the per-tensor loop (the CPU default) took 14 % of a quick
        # epoch (profiled: 0.68 s per step for DBL against ~0.1 s fused), for the same update
        lr = learning_rate(backbone, profile.lr)
        opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=profile.weight_decay, fused=True)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=profile.epochs)
        bf16 = use_bf16(profile, dev)
        config = {"policy": spec.name, "strategy": spec.strategy, "model": spec.model, "architecture": arch,
                  "backbone": backbone, "profile": profile.to_dict(), "seed": seed, "world_size": ddp.world,
                  "bf16": bf16, "data_fingerprint": cache.fingerprint, "validation": VALIDATION,
                  "sequences": SEQUENCES}
        if frames > 1:  # only where it matters: older checkpoints' configs (and resume files) stay valid
            config["frames"] = frames
        if lr != profile.lr:
            config["lr"] = lr
        start_epoch, best, bad_epochs = 0, math.inf, 0
        rmeta = read_resume_meta(resume_path) if resume else None
        if rmeta is not None:
            if rmeta.get("config") == config:
                tensors = load_tensors(resume_path)
                model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
                restore_optimizer(opt, tensors, rmeta["optimizer"])
                sched.load_state_dict(rmeta["scheduler"])
                start_epoch, best, bad_epochs = rmeta["next_epoch"], rmeta["best"], rmeta["bad_epochs"]
                if ddp.rank == 0 and progress:
                    print(f"resuming {spec.name} at epoch {start_epoch + 1}")
        # Ranks that resume from different epochs would wait on each other forever; all of them
        # see the gathered rows, so all of them raise here together.
        starts = ddp.gather(np.array([start_epoch, best, bad_epochs]), dev)
        if not (starts == starts[0]).all():
            raise ValueError(f"{resume_path}: the {ddp.world} processes would resume from different states "
                             f"(epoch, best, bad epochs per rank: {starts.tolist()}); give them all the same file "
                             "or start over with --no-resume")
        net = torch.nn.parallel.DistributedDataParallel(model) if ddp.active else model

        augment_cfg = AugmentConfig() if profile.augment else None
        train_ds = CacheDataset(cache, train_idx, spec_in, augment_cfg, seed=seed, frames=frames)
        val_ds = CacheDataset(cache, val_idx[ddp.rank::ddp.world], spec_in, frames=frames)  # ranks split validation
        # the training set's workers must restart each epoch (each copy holds its epoch for the
        # augmentation); validation's are the same every epoch, and keep running
        loader_args = {"num_workers": profile.num_workers, "persistent_workers": False}
        val_loader = DataLoader(val_ds, batch_size=64, num_workers=profile.num_workers,
                                persistent_workers=profile.num_workers > 0)
        tb = _tensorboard(log_path.parent / "tb" / checkpoint.stem) if ddp.rank == 0 else None
        if ddp.rank == 0 and start_epoch == 0:
            log_path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(log_path, "epoch,train_loss,val_loss,val_rmse_deg,lr,seconds,samples_per_s\n")
        t_start = time.perf_counter()
        epoch = start_epoch
        for epoch in range(start_epoch, profile.epochs):
            train_ds.set_epoch(epoch)
            order = _rank_order(len(train_idx), batch, seed, epoch, profile.max_train_samples, ddp.rank, ddp.world)
            loader = DataLoader(torch.utils.data.Subset(train_ds, order.tolist()), batch_size=batch // ddp.world,
                                shuffle=False, drop_last=True, **loader_args)
            net.train()
            t0 = time.perf_counter()
            losses = []
            bar = tqdm(loader, desc=f"train {spec.name} epoch {epoch + 1}/{profile.epochs}", unit="batch",
                       disable=not progress or ddp.rank != 0, leave=False)
            for x, y in bar:
                x = x.to(dev, non_blocking=True).contiguous(memory_format=torch.channels_last)
                y = y.to(dev)
                with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
                    pred = net(x)
                loss = torch.nn.functional.mse_loss(pred.float(), y)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                losses.append(loss.item())
                bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
            sched.step()
            seconds = time.perf_counter() - t0
            _average_batchnorm_statistics(model, ddp, dev)
            p, yv = _evaluate(model, val_loader, dev, bf16)
            err_deg = cache.label_scaling.degrees(p) - cache.label_scaling.degrees(yv)
            # One gather per epoch; every rank derives the same losses, hence the same decisions.
            sse, sse_deg, n_val, train_sum, n_batches = ddp.sum(np.array([
                np.sum((p.astype(np.float64) - yv) ** 2), np.sum(err_deg.astype(np.float64) ** 2), len(p),
                np.sum(losses), len(losses)]), dev)
            val_loss, train_loss = float(sse / n_val), float(train_sum / n_batches)
            rmse_deg = math.sqrt(sse_deg / n_val)
            improved = val_loss < best - 1e-6
            best, bad_epochs = (val_loss, 0) if improved else (best, bad_epochs + 1)
            if ddp.rank == 0:
                row = [epoch + 1, train_loss, val_loss, rmse_deg, opt.param_groups[0]["lr"], seconds,
                       len(order) * ddp.world / seconds]
                with open(log_path, "a", newline="") as fh:
                    csv.writer(fh).writerow([f"{v:.6g}" if isinstance(v, float) else v for v in row])
                if tb is not None:
                    for name, value in zip(("train_loss", "val_loss", "val_rmse_deg"), row[1:4]):
                        tb.add_scalar(name, value, epoch + 1)
                if progress:
                    print(f"epoch {epoch + 1}: train {train_loss:.4f}  val {val_loss:.4f}  "
                          f"val RMSE {rmse_deg:.2f} deg  {row[-1]:.0f} samples/s" + ("  (best)" if improved else ""))
                if improved:
                    save_checkpoint(checkpoint, model, {
                        **config, "input": spec_in.__dict__, "window_ms": cache.protocol.window_ms,
                        "protocol": cache.protocol.to_json(), "sensor_hw": list(DVS_SHAPE), "rotate180": cache.rotate180,
                        "event_scaling": cache.event_scaling.to_dict(), "label_scaling": cache.label_scaling.to_dict(),
                        "conditions": cache.conditions, "epoch": epoch + 1, "val_loss": val_loss,
                        "val_rmse_deg": rmse_deg, "parameters": count_parameters(model), "data": str(cache_path)})
                opt_tensors, opt_meta = optimizer_tensors(opt)
                save_tensors(resume_path, {**{f"model.{k}": v for k, v in model.state_dict().items()}, **opt_tensors},
                             {"config": config, "optimizer": opt_meta, "scheduler": sched.state_dict(),
                              "next_epoch": epoch + 1, "best": best, "bad_epochs": bad_epochs})
            if bad_epochs >= profile.patience:
                break
        if ddp.rank == 0:
            remove_resume_state(resume_path)
        return {"checkpoint": str(checkpoint), "epochs": epoch + 1, "best_val_loss": best, "log": str(log_path),
                "seconds": time.perf_counter() - t_start, "train_samples": len(train_idx), "val_samples": len(val_idx),
                "bf16": bf16, "world_size": ddp.world}
    finally:
        ddp.close()


def _tensorboard(path: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(path))


