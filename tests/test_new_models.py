"""Past the paper's models (issue 17): fusion at mid and late depth, Xu et al.'s FCN-LSTM, a
Transformer backbone — their shapes, sequence sampling, per-env recurrent state, the late gate,
and that each overfits a tiny cache and drives in the closed loop."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from gefu_sim.data.cache import Cache, open_with
from gefu_sim.data.protocol import TEST, TRAIN
from gefu_sim.data.sequences import cache_segments, segment_ids, sequence_rows
from gefu_sim.data.torch_dataset import CacheDataset
from gefu_sim.models.backbones import VIT_TINY, learning_rate, resnet
from gefu_sim.models.networks import GEFULate, build_model, count_parameters
from gefu_sim.models.profiles import get_profile
from gefu_sim.models.train import input_spec, train_policy
from gefu_sim.policies.specs import PolicySpec, load_policy_spec
from gefu_sim.sensors.inputs import event_source

TINY = dict(input_size=32, batch_size=8, epochs=1, patience=5, augment=False, bf16="off", num_workers=0,
            max_train_samples=None)
NEW = {"mid": ("mid", "dbl", "profile"), "late": ("late", "dbl", "profile"), "xu": ("xu", "aps", "profile"),
       "cmb_vit": ("gefu", "cmb", "transformer"), "dvs_voxel": ("gefu", "dvs_voxel", "profile"),
       "cmb_voxel": ("gefu", "cmb_voxel", "profile"), "dvs_timesurface": ("gefu", "dvs_timesurface", "profile")}
ARCH = {"mid": "mid", "late": "late", "xu": "xu"}  # the others are GEFU@1


def _spec(name: str, checkpoint: Path | None = None) -> PolicySpec:
    model, strategy, backbone = NEW[name]
    return PolicySpec(name=name, type="gefu", description="test", model=model, strategy=strategy, backbone=backbone,
                      checkpoint=str(checkpoint) if checkpoint else "checkpoints/{name}_{profile}.safetensors")


def test_shipped_specs_name_the_new_models():
    for name, (model, strategy, backbone) in NEW.items():
        spec = load_policy_spec(name)
        assert (spec.model, spec.strategy, spec.backbone) == (model, strategy, backbone)
    assert load_policy_spec("xu").sequence_frames == 4 and load_policy_spec("cmb").sequence_frames == 1
    assert load_policy_spec("cmb_vit").backbone_for(get_profile("quick")) == "vit_tiny"
    assert load_policy_spec("cmb_vit").backbone_for(get_profile("paper")) == "swin_t"


def test_shapes_and_parameter_counts_of_the_new_networks():
    x6, x3 = torch.rand(2, 6, 64, 64), torch.rand(2, 3, 64, 64)
    gefu1, gefu2 = count_parameters(build_model("gefu1", "resnet18")), count_parameters(build_model("gefu2", "resnet18"))
    mid, late = build_model("mid", "resnet18").eval(), build_model("late", "resnet18").eval()
    with torch.no_grad():
        assert mid(x6).shape == late(x6).shape == (2, 1)
    # mid: two stems to layer2 (resnet18: 128 channels) + a 1×1 mix (256→128, BN) + one layer3-4 and the head
    stem = sum(p.numel() for n, p in resnet("resnet18").named_parameters() if n.split(".")[0] in
               ("conv1", "bn1", "layer1", "layer2"))
    assert count_parameters(mid) == gefu1 + stem + 256 * 128 + 2 * 128
    assert count_parameters(late) == 2 * gefu1 + (2 * 512 * 64 + 64) + (64 + 1)  # two GEFU@1 + the gate
    assert gefu2 < count_parameters(late)
    xu = build_model("xu", "resnet18", frames=4).eval()
    with torch.no_grad():
        assert xu(torch.rand(2, 12, 64, 64)).shape == (2, 1)
    lstm = 4 * (512 * 128 + 128 * 128 + 2 * 128)
    assert count_parameters(xu) == gefu1 - (512 * 1024 + 1024 + 1024 + 1) + lstm + 129
    with pytest.raises(ValueError, match="12 channels"):
        xu(torch.rand(1, 3, 64, 64))
    vit = build_model("gefu1", "vit_tiny", input_size=64).eval()
    with torch.no_grad():
        assert vit(x3).shape == (2, 1)
    per_layer = 12 * VIT_TINY["hidden_dim"] ** 2  # attention 4d² + MLP 2·d·4d, weights only
    assert per_layer * VIT_TINY["num_layers"] < count_parameters(vit) < 1.2 * per_layer * VIT_TINY["num_layers"] + 1.1e6
    assert count_parameters(build_model("gefu1", "swin_t", input_size=64)) == pytest.approx(28.3e6, rel=0.01)


def test_temporal_inputs_widen_only_the_first_convolution():
    from gefu_sim.config import ConfigError
    from gefu_sim.models.backbones import adapt_first_conv

    gefu1 = count_parameters(build_model("gefu1", "resnet18"))
    for channels in (5, 6):  # dvs_voxel, cmb_voxel
        net = build_model("gefu1", "resnet18", in_channels=channels).eval()
        with torch.no_grad():
            assert net(torch.rand(2, channels, 64, 64)).shape == (2, 1)
        assert count_parameters(net) == gefu1 + (channels - 3) * 64 * 7 * 7  # conv1: 64 × C × 7 × 7, no bias
    for backbone, channels in (("vit_tiny", 5), ("swin_t", 6)):
        with torch.no_grad():
            assert build_model("gefu1", backbone, input_size=64, in_channels=channels)(
                torch.rand(1, channels, 64, 64)).shape == (1, 1)
    # the adapted kernel answers a constant image as the RGB one did
    conv = torch.nn.Conv2d(3, 8, 3, bias=False)
    wide = adapt_first_conv(conv, 5)
    with torch.no_grad():
        torch.testing.assert_close(wide(torch.ones(1, 5, 4, 4)), conv(torch.ones(1, 3, 4, 4)))
    with pytest.raises(ConfigError, match="3-channel"):
        build_model("gefu2", "resnet18", in_channels=5)


def test_the_dilated_encoder_keeps_resolution_and_matches_torchvisions_dilation():
    import torchvision

    ours = resnet("resnet50", dilate_last=True).eval()
    ref = torchvision.models.resnet50(replace_stride_with_dilation=[False, False, True]).eval()
    ref.load_state_dict(ours.state_dict())
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.allclose(ours(x), ref(x), atol=1e-5)
    body = torch.nn.Sequential(*list(resnet("resnet18", dilate_last=True).children())[:-2])  # BasicBlocks too
    assert body(x).shape[-2:] == (4, 4)  # output stride 16, not 32


def test_sequences_never_cross_a_recording_or_split_boundary(tiny_cache):
    cache = Cache(tiny_cache)
    seg = cache_segments(cache)
    for i in range(len(cache)):
        rows = sequence_rows(seg, i, 4)
        assert rows[-1] == i and np.all(np.diff(rows) >= 0) and len(rows) == 4
        assert len(set(cache.recording[rows])) == 1
        assert len({int(cache.split[r] in (TEST, 3)) for r in rows}) == 1  # all test-like or all train-like
        assert np.all(seg[rows] == seg[i])
    # a hand-made stretch: a recording change and a train→test change both start a new segment
    ids = segment_ids(np.array([0, 0, 0, 1, 1, 1]), np.array([TRAIN, TRAIN, TEST, TRAIN, TRAIN, TRAIN]),
                      np.array([0.05, 0.10, 0.15, 0.05, 0.10, 0.15]), 0.05, np.zeros(6, bool))
    assert ids.tolist() == [0, 0, 1, 2, 2, 2]
    assert sequence_rows(ids, 2, 3).tolist() == [2, 2, 2] and sequence_rows(ids, 5, 4).tolist() == [3, 3, 4, 5]


def test_a_sequence_never_reads_a_window_from_the_other_stretch_of_the_protocol():
    """With a 300 ms look-ahead the windows before each boundary are dropped (their labels are
    in the other stretch); the first training sample after 60 s must not read them as frames."""
    from types import SimpleNamespace

    from gefu_sim.data.protocol import ProtocolConfig, split_codes

    t = np.round(np.arange(1, 2401) * 0.05, 3)  # two minutes split by the protocol
    cfg = ProtocolConfig(lookahead_ms=300.0)
    cache = SimpleNamespace(protocol=cfg, t_s=t, recording=np.zeros(len(t), int), split=split_codes(t, cfg))
    seg = cache_segments(cache)
    first_train = int(np.flatnonzero((t > 60) & (cache.split == TRAIN))[0])
    assert t[first_train] == 60.05
    rows = sequence_rows(seg, first_train, 4)
    assert (t[rows] > 60.0 - 1e-9).all()  # not the dropped (59.95, 60.00] window of test time
    stretch_of = np.floor_divide(t - 0.05 + 1e-9, 60) * 2 + ((t - 0.05) % 60 >= 40 - 1e-9)
    for i in range(len(t)):  # nowhere does a sequence mix stretches
        assert len(set(stretch_of[sequence_rows(seg, i, 4)])) == 1


def test_sequences_are_cut_where_training_validates():
    """A minute recorded wholly for training validates from 48 s (the last 20 % of its stretch):
    the segments break there, not at the protocol-split recordings' 32 s, so a validation
    sample's older frames are never training samples."""
    from types import SimpleNamespace

    from gefu_sim.data.protocol import ProtocolConfig
    from gefu_sim.models.train import validation_mask

    t = np.round(np.arange(1, 1201) * 0.05, 2)  # 0.05 … 60 s
    cache = SimpleNamespace(protocol=ProtocolConfig(), t_s=t, recording=np.zeros(len(t), int),
                            split=np.full(len(t), TRAIN))
    seg = cache_segments(cache)
    val = validation_mask(cache, np.arange(len(t)))
    assert t[np.flatnonzero(np.diff(seg)) + 1].tolist() == [48.0] == [t[val][0]]
    first_val = int(np.flatnonzero(val)[0])
    assert val[sequence_rows(seg, first_val + 1, 4)].all()  # its history stays in validation


def test_a_sequence_item_stacks_its_frames_with_one_augmentation(tiny_cache):
    from gefu_sim.data.protocol import AugmentConfig

    cache = Cache(tiny_cache)
    spec_in = input_spec("aps", cache, get_profile("quick", **TINY))
    idx = cache.indices(TRAIN)
    one = CacheDataset(cache, idx, spec_in, AugmentConfig(), seed=3)
    seq = CacheDataset(cache, idx, spec_in, AugmentConfig(), seed=3, frames=4)
    k = 10
    x1, y1 = one[k]
    x4, y4 = seq[k]
    assert x4.shape == (12, 32, 32) and torch.equal(x4[-3:], x1) and torch.equal(y4, y1)


def test_late_fusions_gate_is_a_probability_and_reaches_the_open_loop_csv(tiny_cache, tmp_path):
    from gefu_sim.evaluation.open_loop import evaluate_offline

    model = GEFULate("resnet18").eval()
    with torch.no_grad():
        model(torch.rand(5, 6, 32, 32) * 4 - 2)
    assert model.last_gate.shape == (5,) and bool(((model.last_gate >= 0) & (model.last_gate <= 1)).all())
    spec = _spec("late", tmp_path / "late.safetensors")
    train_policy(spec, tiny_cache, get_profile("quick", **TINY), spec.checkpoint_path(), progress=False)
    evaluate_offline([spec], tiny_cache, tmp_path / "ol", progress=False, n_boot=50)
    with open(tmp_path / "ol" / "cache" / "predictions_late.csv") as fh:
        rows = list(csv.DictReader(fh))
    gates = np.array([float(r["gate_aps"]) for r in rows])
    assert len(gates) == np.sum(Cache(tiny_cache).split == TEST) and np.all((gates >= 0) & (gates <= 1))


def test_the_fcn_lstm_keeps_its_state_per_env_and_clears_it_on_reset(tiny_cache, tmp_path):
    from gefu_sim.policies.base import EnvControl, GefuPolicy

    spec = _spec("xu", tmp_path / "xu.safetensors")
    train_policy(spec, tiny_cache, get_profile("quick", **TINY), spec.checkpoint_path(), progress=False)
    rng = np.random.default_rng(0)
    frames = [{"aps": rng.integers(0, 255, (2, 260, 346), dtype=np.uint8),
               "dvs": rng.integers(0, 3, (2, 2, 260, 346)).astype(np.uint16)} for _ in range(6)]

    def drive(clear_at: int | None) -> np.ndarray:
        policy = GefuPolicy("xu", spec.checkpoint_path(), "aps")
        policy.reset(EnvControl(16.0, 0.5), 2)
        out = []
        for k, obs in enumerate(frames):
            if k == clear_at:
                policy.clear(0)  # env 0's episode restarts; env 1's goes on
            out.append(policy.act(obs, {}).ravel())
        return np.array(out)

    plain, cleared = drive(None), drive(3)
    np.testing.assert_array_equal(plain[:, 1], cleared[:, 1])  # the other env did not notice
    assert not np.array_equal(plain[3:, 0], cleared[3:, 0])  # env 0 forgot its older frames
    fresh = drive(0)  # clearing before the first step is the same as a new episode
    np.testing.assert_array_equal(fresh, plain)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(NEW))
def test_each_new_model_overfits_a_tiny_cache_and_drives(tiny_cache, tmp_path, name):
    from gefu_sim.env.scenario import load_scenario
    from gefu_sim.evaluation.closed_loop import evaluate_closed_loop
    from gefu_sim.policies.base import make_policy

    spec = _spec(name, tmp_path / f"{name}.safetensors")
    cache = open_with(tiny_cache, [event_source(spec.strategy)], progress=False)  # a temporal input's dataset
    profile = get_profile("quick", **TINY)
    ds = CacheDataset(cache, cache.indices(TRAIN)[:16], input_spec(spec.strategy, cache, profile, spec.backbone_for(profile)),
                      frames=spec.sequence_frames)
    x = torch.stack([ds[k][0] for k in range(16)])
    y = torch.linspace(-1, 1, 16)[:, None]  # distinct targets: the net must tell the samples apart
    torch.manual_seed(0)
    model = build_model(ARCH.get(name, "gefu1"), spec.backbone_for(profile), input_size=32, frames=spec.sequence_frames,
                        in_channels=x.shape[1] if name not in ARCH else 3)
    opt = torch.optim.Adam(model.parameters(), lr=learning_rate(spec.backbone_for(profile), 1e-3))
    losses = []
    # until the loss has stayed under a tenth of its start for 10 steps: the ResNets get there in
    # 15-25 steps, the ViT in ~220 (the synthetic samples differ little once resized to 32 px, sd
    # across samples 0.017). Stopping there, not at a fixed count, saves ~4 min of the suite on an
    # fp32 CPU (late: 0.55 s a step).
    for _ in range(300):
        loss = torch.nn.functional.mse_loss(model(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if len(losses) > 10 and max(losses[-10:]) < losses[0] / 10:
            break
    assert max(losses[-10:]) < losses[0] / 10, (losses[0], losses[-10:])
    train_policy(spec, tiny_cache, profile, spec.checkpoint_path(), progress=False)
    policy = make_policy(spec)
    sc = load_scenario("day")
    result = evaluate_closed_loop(policy, [sc], episodes=1, seconds=20 / sc.policy_hz, n_envs=1, out_dir=None, progress=False)
    assert result["per_episode"][0]["survival_s"] > 0 and result["episodes_run"] == 1
