"""Model benchmark: training samples/s and inference latency (batch 1 and 32) per model and
profile, fp32 beside bf16 autocast + channels_last, measured in the same run (2 cores)."""

from __future__ import annotations

from pathlib import Path

import torch

from gefu_sim.bench.common import median_seconds, print_table, write_results
from gefu_sim.machine import cpu_has_bf16_matmul
from gefu_sim.models.networks import build_model, count_parameters, input_channels
from gefu_sim.models.train import default_device

CASES = [  # (model, architecture, backbone, input side, profile, input channels)
    ("GEFU@1", "gefu1", "resnet50", 200, "paper", 3),
    ("GEFU@2", "gefu2", "resnet50", 200, "paper", 6),
    ("GEFU@1", "gefu1", "resnet18", 64, "quick", 3),
    ("GEFU@2", "gefu2", "resnet18", 64, "quick", 6),
    ("PilotNet", "pilotnet", "none", 64, "quick", 3),
    # issue 17's models at the quick profile's size, beside GEFU@1 above
    ("mid", "mid", "resnet18", 64, "quick", 6),
    ("late", "late", "resnet18", 64, "quick", 6),
    ("Xu FCN-LSTM (K = 4)", "xu", "resnet18", 64, "quick", 12),
    ("GEFU@1", "gefu1", "vit_tiny", 64, "quick", 3),
    ("GEFU@1 dvs_voxel", "gefu1", "resnet18", 64, "quick", 5),
    ("GEFU@1 cmb_voxel", "gefu1", "resnet18", 64, "quick", 6),
]


def _model(arch: str, backbone: str, side: int, channels: int) -> torch.nn.Module:
    """The network for `channels` input channels (networks.input_channels: only GEFU@1 widens)."""
    return build_model(arch, backbone, input_size=side, in_channels=input_channels(arch, channels))


def measure(arch: str, backbone: str, side: int, channels: int, bf16: bool, repeats: int, device: torch.device) -> dict:
    torch.manual_seed(0)
    model = _model(arch, backbone, side, channels).to(device)
    fmt = torch.channels_last if bf16 else torch.contiguous_format
    model = model.to(memory_format=fmt)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    def infer(batch):
        x = torch.rand(batch, channels, side, side, device=device).contiguous(memory_format=fmt)

        def run():
            with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                model(x)
            sync()
        return run

    model.eval()
    lat1 = median_seconds(infer(1), repeats)
    lat32 = median_seconds(infer(32), max(2, repeats // 3))
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    x = torch.rand(32, channels, side, side, device=device).contiguous(memory_format=fmt)
    y = torch.rand(32, 1, device=device)

    def step():
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            pred = model(x)
        loss = torch.nn.functional.mse_loss(pred.float(), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sync()

    train_s = median_seconds(step, max(2, repeats // 3), warmup=1)
    return {"latency_b1_ms": 1000 * lat1, "latency_b32_ms": 1000 * lat32, "train_samples_per_s": 32 / train_s}


def run(out_dir: Path, repeats: int = 5) -> list[dict]:
    device = default_device()
    rows = []
    for name, arch, backbone, side, profile, channels in CASES:
        fp32 = measure(arch, backbone, side, channels, False, repeats, device)
        bf16 = measure(arch, backbone, side, channels, True, repeats, device)
        for precision, r in (("fp32", fp32), ("bf16+channels_last", bf16)):
            rows.append({"model": name, "backbone": backbone, "input": side, "profile": profile, "precision": precision,
                         "channels": channels, "parameters": count_parameters(_model(arch, backbone, side, channels)),
                         **r, "train_speedup_vs_fp32": r["train_samples_per_s"] / fp32["train_samples_per_s"],
                         "b1_speedup_vs_fp32": fp32["latency_b1_ms"] / r["latency_b1_ms"]})
    extra = {"device": torch.cuda.get_device_name(0) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads",
             "amx_or_avx512_bf16": cpu_has_bf16_matmul(), "torch": torch.__version__,
             "targets": {"GEFU@1 resnet50 200 batch-1 latency_ms": 30, "bf16 train speedup": 1.5}}
    write_results("models", rows, out_dir, extra)
    print_table(rows, ["model", "backbone", "input", "parameters", "precision", "latency_b1_ms", "latency_b32_ms",
                       "train_samples_per_s", "train_speedup_vs_fp32"])
    return rows
