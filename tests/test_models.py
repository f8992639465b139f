"""Models, training (determinism, resume, DDP), checkpoints, metrics, open-loop CLI."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from sklearn.metrics import explained_variance_score, mean_squared_error

from gefu_sim.evaluation.metrics import bootstrap, direction_accuracy, explained_variance, rmse
from gefu_sim.models.checkpoint import CheckpointError, load_checkpoint, load_tensors, save_checkpoint, unfinished_training
from gefu_sim.models.networks import GEFU1, GEFU2, PilotNet, build_model, count_parameters
from gefu_sim.models.profiles import get_profile
from gefu_sim.models.train import train_policy
from gefu_sim.policies.specs import PolicySpec

sys.path.insert(0, str(Path(__file__).parent))

TINY = dict(input_size=32, batch_size=8, epochs=2, patience=5, augment=False, bf16="off", num_workers=0,
            max_train_samples=None)


def spec(strategy="cmb", model="gefu", name=None, checkpoint=None):
    return PolicySpec(name=name or strategy, type="gefu", description="test", model=model, strategy=strategy,
                      checkpoint=str(checkpoint) if checkpoint else "checkpoints/{name}_{profile}.safetensors")


def test_parameter_counts():
    gefu1 = count_parameters(GEFU1("resnet50"))
    assert gefu1 == pytest.approx(25.6e6, rel=0.01)
    head = 2048 * 1024 + 1024 + 1024 + 1
    assert count_parameters(GEFU2("resnet50")) == 2 * (gefu1 - head) + (2 * 2048 * 1024 + 1024 + 1025)
    assert count_parameters(PilotNet()) < 1e6


def test_a_model_overfits_a_tiny_dataset():
    torch.manual_seed(0)
    model = build_model("gefu1", "resnet18")
    x = torch.rand(16, 3, 32, 32)
    y = torch.linspace(-1, 1, 16)[:, None]
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(60):
        loss = torch.nn.functional.mse_loss(model(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    model.eval()
    assert torch.nn.functional.mse_loss(model(x), y).item() < losses[0] / 10


def test_metrics_equal_scikit_learn():
    rng = np.random.default_rng(0)
    y, p = rng.normal(0, 10, 500), rng.normal(0, 10, 500) * 0.5 + 0.3 * rng.normal(0, 10, 500)
    assert rmse(y, p) == pytest.approx(np.sqrt(mean_squared_error(y, p)))
    assert explained_variance(y, p) == pytest.approx(explained_variance_score(y, p))
    assert direction_accuracy([5, -5, 0.5, 3], [1, 2, -1, -1]) == pytest.approx(1 / 3)
    value, lo, hi = bootstrap(y, p, n_boot=300)["rmse_deg"]
    assert lo < value < hi


def test_block_resamples_stay_inside_their_recording_and_one_sample_blocks_are_iid():
    from gefu_sim.evaluation.metrics import block_indices

    groups = np.array([0] * 7 + [1] * 3 + [2] * 12)  # a recording shorter than a block wraps within itself
    idx = block_indices(groups, 5, 200, np.random.default_rng(0))
    assert idx.shape == (200, 22)
    blocks = idx[:, :20].reshape(200, 4, 5)
    assert (groups[blocks] == groups[blocks[..., :1]]).all()  # one recording per block
    step = np.diff(blocks, axis=-1)  # consecutive, or a wrap back to the recording's start
    assert np.isin(step, [1, -6, -2, -11]).all()
    iid = block_indices(groups, 1, 50, np.random.default_rng(1))
    assert np.array_equal(iid, np.random.default_rng(1).integers(0, 22, (50, 22)))


def test_block_bootstrap_covers_autocorrelated_errors_where_the_iid_one_is_too_narrow():
    """Errors of consecutive 50 ms windows, AR(1) with a 1 s correlation time (the quick study's
    models: 0.46 at 1 s): the spread of RMSE over independent drives is what the interval should
    reach; resampling single samples misses most of it."""
    rng = np.random.default_rng(0)
    n, phi = 600, np.exp(-0.05 / 1.0)

    def drive():
        e = np.zeros(n)
        for k in range(1, n):
            e[k] = phi * e[k - 1] + np.sqrt(1 - phi**2) * rng.standard_normal()
        return e

    y = 10 * np.sin(np.arange(n) * 0.05 / 3)  # the road's steering, the same on every drive
    truth = np.std([rmse(y, y + 5 * drive()) for _ in range(200)])  # over independent drives
    widths = {1: [], 60: []}
    for _ in range(8):
        p = y + 5 * drive()
        for block in widths:
            _, lo, hi = bootstrap(y, p, n_boot=400, block=block)["rmse_deg"]
            widths[block].append((hi - lo) / (2 * 1.96))  # the interval's implied sd
    assert np.mean(widths[1]) < 0.4 * truth  # i.i.d.: far too narrow
    assert 0.6 * truth < np.mean(widths[60]) < 1.5 * truth  # 3 s blocks: about right


def test_explained_variance_is_nan_for_labels_that_do_not_vary():
    assert np.isnan(explained_variance(np.full(7, 0.1), np.zeros(7)))
    assert explained_variance(np.array([0.1, 0.2, 0.3]), np.array([0.1, 0.2, 0.3])) == 1.0


def test_checkpoint_round_trip_and_mismatch_errors(tmp_path):
    model = build_model("gefu1", "resnet18")
    save_checkpoint(tmp_path / "m.safetensors", model, {"architecture": "gefu1", "backbone": "resnet18", "strategy": "cmb"})
    loaded, meta = load_checkpoint(tmp_path / "m.safetensors", strategy="cmb", backbone="resnet18")
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), k
    assert json.loads((tmp_path / "m.json").read_text())["strategy"] == "cmb"
    with pytest.raises(CheckpointError, match="strategy is 'cmb' but 'dbl'"):
        load_checkpoint(tmp_path / "m.safetensors", strategy="dbl")
    with pytest.raises(CheckpointError, match="backbone is 'resnet18' but 'resnet50'"):
        load_checkpoint(tmp_path / "m.safetensors", backbone="resnet50")
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.safetensors")


def test_checkpoint_loads_without_pickle_and_round_trips_exactly(tmp_path, monkeypatch):
    import pickle

    from gefu_sim.models.checkpoint import FORMAT

    torch.manual_seed(1)
    model = build_model("gefu1", "resnet18")
    with torch.no_grad():  # every tensor, buffers included, away from its init: a skipped load cannot pass
        for v in model.state_dict().values():
            v.copy_(torch.randint_like(v, 1000, 10**6) if not v.is_floating_point() else torch.randn_like(v))
    meta = {"architecture": "gefu1", "backbone": "resnet18", "strategy": "cmb", "window_ms": 50.0,
            "label_scaling": {"mean_deg": -1.25, "std_deg": 7.5}, "conditions": ["day", "night"], "note": "° ü"}
    save_checkpoint(tmp_path / "m.safetensors", model, meta)

    def refuse(*args, **kwargs):
        raise AssertionError("a checkpoint load went through pickle")

    for target, name in ((pickle, "loads"), (pickle, "load"), (pickle, "Unpickler"), (torch, "load"),
                         (torch.serialization, "load")):
        monkeypatch.setattr(target, name, refuse)
    loaded, loaded_meta = load_checkpoint(tmp_path / "m.safetensors", strategy="cmb")
    saved, got = model.state_dict(), loaded.state_dict()
    assert saved.keys() == got.keys()
    for k in saved:
        assert saved[k].dtype == got[k].dtype and torch.equal(saved[k], got[k]), k
    assert {k: loaded_meta[k] for k in meta} == meta and loaded_meta["format"] == FORMAT
    assert json.loads((tmp_path / "m.json").read_text()) == loaded_meta  # the readable copy says the same


@pytest.mark.slow
def test_training_is_deterministic_and_resumes(tiny_cache, tmp_path, monkeypatch):
    profile = get_profile("quick", **TINY)
    a = train_policy(spec(), tiny_cache, profile, tmp_path / "a.safetensors", progress=False)
    wa = load_tensors(tmp_path / "a.safetensors")
    assert (tmp_path / "a.log.csv").read_text().count("\n") == a["epochs"] + 1
    # A second run, interrupted during epoch 2 and resumed, ends bit for bit where the first did:
    # that is the determinism (epoch 1 was trained afresh) and the resume in one check.
    import gefu_sim.models.train as train_mod

    real_evaluate, calls = train_mod._evaluate, []

    def interrupted(*args):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_evaluate(*args)

    monkeypatch.setattr(train_mod, "_evaluate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train_policy(spec(), tiny_cache, profile, tmp_path / "c.safetensors", progress=False)
    assert (tmp_path / "c.resume.safetensors").exists()
    # the best epoch so far is on disk, but it is not the training's result
    assert (tmp_path / "c.safetensors").exists()
    assert "stopped after epoch 1" in unfinished_training(tmp_path / "c.safetensors")
    resumed_epochs = []

    def counted(*args):
        resumed_epochs.append(1)
        return real_evaluate(*args)

    monkeypatch.setattr(train_mod, "_evaluate", counted)
    train_policy(spec(), tiny_cache, profile, tmp_path / "c.safetensors", progress=False)
    assert len(resumed_epochs) == a["epochs"] - 1  # it resumed at epoch 2, it did not start over
    wc = load_tensors(tmp_path / "c.safetensors")
    assert wa.keys() == wc.keys() and all(torch.equal(wa[k], wc[k]) for k in wa)
    assert not (tmp_path / "c.resume.safetensors").exists()
    assert unfinished_training(tmp_path / "c.safetensors") is None


def test_a_corrupt_resume_file_is_refused_with_the_fix(tiny_cache, tmp_path):
    from gefu_sim.models.checkpoint import resume_state_path

    resume_state_path(tmp_path / "m.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="m.resume.safetensors.*delete it or pass --no-resume"):
        train_policy(spec(), tiny_cache, get_profile("quick", **TINY), tmp_path / "m.safetensors", progress=False)
    assert not (tmp_path / "m.safetensors").exists()


def torchrun(script: Path, *args: str, timeout_s: float = 180) -> str:
    """Run `script` on 2 gloo processes; a hang fails the test (after stopping every rank) instead of
    blocking it. Returns stdout and stderr together."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(script), *args]
    # TMPDIR: torchrun's agent leaves a torchelastic_* folder in the temp dir; this keeps it in the test's
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TMPDIR": str(script.parent)}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)  # torchrun's agent then stops the ranks (each in its own session)
        try:
            out, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        pytest.fail(f"2-process training did not finish in {timeout_s} s (hung?):\n{out[-3000:]}")
    assert proc.returncode == 0, out[-3000:]
    return out


@pytest.mark.slow
def test_ddp_two_processes_match_one_on_the_same_global_batch(tiny_cache, tmp_path):
    pilot = dict(name="pilot", type="gefu", description="t", model="pilotnet", strategy="aps")
    tiny64 = {**TINY, "input_size": 64}  # the same spec and profile in both runs
    script = tmp_path / "ddp_train.py"
    script.write_text(f"""
import sys
from pathlib import Path
from gefu_sim.models.profiles import get_profile
from gefu_sim.models.train import train_policy
from gefu_sim.policies.specs import PolicySpec
spec = PolicySpec(**{pilot!r})
profile = get_profile("quick", **{tiny64!r})
train_policy(spec, {str(tiny_cache)!r}, profile, Path(sys.argv[1]), progress=False, resume=False)
""")
    # the one-process run here, on one thread like each rank (a child process would spend ~6 s importing)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train_policy(PolicySpec(**pilot), tiny_cache, get_profile("quick", **tiny64), tmp_path / "one.safetensors",
                     progress=False, resume=False)
    finally:
        torch.set_num_threads(threads)
    torchrun(script, str(tmp_path / "two.safetensors"))
    one, two = load_tensors(tmp_path / "one.safetensors"), load_tensors(tmp_path / "two.safetensors")
    for k in one:
        assert torch.allclose(one[k], two[k], atol=1e-4, rtol=1e-3), k
    assert json.loads((tmp_path / "two.json").read_text())["world_size"] == 2


@pytest.mark.slow
def test_ddp_resnet_ranks_stop_together_with_identical_weights(tiny_cache, tmp_path):
    # A ResNet (BatchNorm) on 2 CPU processes, with validation rigged so the ranks' own shares
    # disagree: epoch 1 looks bad on rank 0 only, epoch 2 far worse on rank 1 only. Deciding per
    # rank, rank 1 would stop after epoch 2 (patience 1) while rank 0 went on and waited forever.
    script = tmp_path / "ddp_resnet.py"
    script.write_text(f"""
import json, os, sys
from pathlib import Path
from safetensors.torch import save_file
import gefu_sim.models.train as train_mod
from gefu_sim.models.profiles import get_profile
from gefu_sim.policies.specs import PolicySpec
out, rank = Path(sys.argv[1]), int(os.environ["RANK"])
real_evaluate, calls = train_mod._evaluate, []

def rigged(model, loader, device, bf16):
    calls.append(1)
    # the weights this rank validates (and, on rank 0, saves)
    save_file({{k: v.contiguous() for k, v in model.state_dict().items()}},
              str(out / f"rank{{rank}}_epoch{{len(calls)}}.safetensors"))
    p, y = real_evaluate(model, loader, device, bf16)
    return p + {{(0, 1): 100.0, (1, 2): 1000.0}}.get((rank, len(calls)), 0.0), y

train_mod._evaluate = rigged
spec = PolicySpec(name="resnet", type="gefu", description="t", model="gefu", strategy="cmb")
profile = get_profile("quick", **{ {**TINY, "backbone": "resnet18", "epochs": 3, "patience": 1,
                                    "max_train_samples": 32}!r})
summary = train_mod.train_policy(spec, {str(tiny_cache)!r}, profile, out / "ckpt.safetensors", progress=False,
                                 resume=False)
(out / f"rank{{rank}}.json").write_text(json.dumps(summary))
""")
    torchrun(script, str(tmp_path))
    for rank in (0, 1):
        assert json.loads((tmp_path / f"rank{rank}.json").read_text())["epochs"] == 2  # both stopped early
    for epoch in (1, 2):
        r0, r1 = (load_tensors(tmp_path / f"rank{r}_epoch{epoch}.safetensors") for r in (0, 1))
        assert r0.keys() == r1.keys() and any(k.endswith("running_var") for k in r0)
        for k in r0:  # parameters and BatchNorm buffers alike
            assert torch.equal(r0[k], r1[k]), (epoch, k)
    # The checkpoint is the best epoch, 1 (the agreed loss of epoch 2 is worse), as validated.
    assert json.loads((tmp_path / "ckpt.json").read_text())["epoch"] == 1
    saved, validated = load_tensors(tmp_path / "ckpt.safetensors"), load_tensors(tmp_path / "rank0_epoch1.safetensors")
    assert saved.keys() == validated.keys() and all(torch.equal(saved[k], validated[k]) for k in saved)


@pytest.mark.slow
def test_train_and_evaluate_offline_cli_end_to_end(tiny_cache, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # recordings given as --data are cached under ./data/cache
    policy = tmp_path / "tiny_cmb.toml"
    policy.write_text(f'type = "gefu"\ndescription = "t"\nstrategy = "cmb"\ncheckpoint = "{tmp_path}/cmb.safetensors"\n')
    from cli_inprocess import run_main as run
    r = run("train", "--policy", str(policy), "--data", str(tiny_cache), "--epochs", "1", "--batch-size", "8", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout.strip().splitlines()[-1])["epochs"] == 1
    r = run("evaluate-offline", "--policy", str(policy), "--data", str(tiny_cache), "--out-dir", str(tmp_path / "ol"),
            "--bootstrap", "100")
    assert r.returncode == 0, r.stderr[-2000:]
    out = tmp_path / "ol" / "cache"
    for name in ("metrics.csv", "table_ii.md", "fig2_sequence.png", "fig3_wrong_direction.png", "predictions_tiny_cmb.csv"):
        assert (out / name).exists(), name
    table = (out / "table_ii.md").read_text()
    assert "reported in the paper, on DDD17" in table and "GEFU@1 CMB (ours)" in table
    # a noise-free test drive (no training samples to fit a scaling on) is scored with the model's own
    from gefu_sim.data.cache import Cache, build_cache
    from gefu_sim.data.protocol import LabelScaling, ProtocolConfig
    from gefu_sim.policies.specs import load_policy_spec
    from gefu_sim.sensors.inputs import EventScaling
    from test_data import synthetic_recording

    synthetic_recording(tmp_path / "drive_test.hdf5", seconds=2.0, seed=5, split="test")
    r = run("evaluate-offline", "--policy", str(policy), "--data", str(tmp_path / "drive_test.hdf5"), "--out-dir",
            str(tmp_path / "ol"), "--bootstrap", "100")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "tiny_cmb" in (tmp_path / "ol" / "drive_test" / "metrics.csv").read_text()
    # a second policy scored on the same data joins the folder's table; another cache under the same
    # name starts the folder over (its rows and predictions would sit beside a different data set)
    twin = tmp_path / "tiny_twin.toml"
    twin.write_text(policy.read_text())
    assert run("evaluate-offline", "--policy", str(twin), "--data", str(tiny_cache), "--out-dir", str(tmp_path / "ol"),
               "--bootstrap", "50").returncode == 0
    assert {"tiny_cmb", "tiny_twin"} <= set((out / "metrics.csv").read_text().replace(",", " ").split())
    other = tmp_path / "other" / "cache.h5"
    build_cache([tmp_path / "drive_test.hdf5"], other, ProtocolConfig(), progress=False,
                scaling=(EventScaling(1.0, 1.0), LabelScaling(0.0, 1.0)))
    r = run("evaluate-offline", "--policy", str(twin), "--data", str(other), "--out-dir", str(tmp_path / "ol"),
            "--bootstrap", "50")
    assert r.returncode == 0 and "scored on another cache before" in r.stdout
    assert "tiny_cmb" not in (out / "metrics.csv").read_text() and not (out / "predictions_tiny_cmb.csv").exists()
    # a run cut off halfway on the other cache still names it, so the next run on this one clears its files
    from gefu_sim.evaluation import open_loop

    def cut_off(*args, **kwargs):
        raise KeyboardInterrupt

    real, open_loop.predict_split = open_loop.predict_split, cut_off
    try:
        with pytest.raises(KeyboardInterrupt):
            open_loop.evaluate_offline([load_policy_spec(str(twin))], tiny_cache, tmp_path / "ol", progress=False)
    finally:
        open_loop.predict_split = real
    assert json.loads((out / "data.json").read_text())["fingerprint"] == Cache(tiny_cache).fingerprint
    ahead = tmp_path / "ahead.h5"  # labels 100 ms ahead: not what the model learned to predict
    build_cache([tmp_path / "drive_test.hdf5"], ahead, ProtocolConfig(lookahead_ms=100.0), progress=False,
                scaling=(EventScaling(1.0, 1.0), LabelScaling(0.0, 1.0)))
    r = run("evaluate-offline", "--policy", str(policy), "--data", str(ahead), "--out-dir", str(tmp_path / "ol"))
    assert r.returncode == 2 and "trained on labels 0 ms ahead" in r.stderr and "--lookahead-ms 0" in r.stderr
    turned = tmp_path / "turned.h5"  # DDD20's Ford Focus: not what the model was trained on
    build_cache([tmp_path / "drive_test.hdf5"], turned, ProtocolConfig(), rotate180=True, progress=False,
                scaling=(EventScaling(1.0, 1.0), LabelScaling(0.0, 1.0)))
    r = run("evaluate-offline", "--policy", str(policy), "--data", str(turned), "--out-dir", str(tmp_path / "ol"))
    assert r.returncode == 2 and "not turned by 180° but" in r.stderr and "build a cache without --rotate180" in r.stderr
    r = run("evaluate-offline", "--policy", "nosuch", "--data", str(tiny_cache))
    assert r.returncode == 2 and "unknown policy 'nosuch'" in r.stderr
    missing = tmp_path / "missing.toml"
    missing.write_text(f'type = "gefu"\ndescription = "t"\ncheckpoint = "{tmp_path}/none.safetensors"\n')
    r = run("evaluate-offline", "--policy", str(missing), "--data", str(tiny_cache))
    assert r.returncode == 2 and "checkpoint" in r.stderr and "gefu-sim train" in r.stderr


def test_validation_is_the_last_fifth_of_each_training_stretch():
    """A recording split by the protocol validates on [32, 40) s of each minute; one recorded
    wholly for training on the last 20 % of each sequence, a short last one included."""
    from types import SimpleNamespace

    from gefu_sim.data.protocol import TEST, TRAIN, ProtocolConfig
    from gefu_sim.models.train import validation_mask

    t = np.arange(0.0, 90.0, 0.5)
    mixed_split = np.where(np.mod(t, 60.0) < 40.0, TRAIN, TEST)
    cache = SimpleNamespace(protocol=ProtocolConfig(), t_s=np.concatenate([t, t]),
                            recording=np.repeat([0, 1], len(t)),
                            split=np.concatenate([mixed_split, np.full(len(t), TRAIN)]).astype(np.uint8))
    idx = np.flatnonzero(cache.split == TRAIN)
    val = validation_mask(cache, idx)
    t_val, rec_val = cache.t_s[idx][val], cache.recording[idx][val]
    phase = np.mod(t_val[rec_val == 0], 60.0)
    assert phase.min() == 32.0 and phase.max() == 39.5
    whole = t_val[rec_val == 1]
    assert np.array_equal(whole, np.concatenate([np.arange(48.0, 60.0, 0.5), np.arange(84.0, 90.0, 0.5)]))


def test_bf16_inference_runs_a_bf16_copy_close_to_the_fp32_model(tiny_cache, tmp_path):
    """Where a checkpoint's profile says bf16 (as "auto" does on AMX), GefuModel predicts with a
    bf16 copy of the weights at every batch size (a row must not depend on how episodes were
    batched); the copy's angles stay within bf16 rounding of the fp32 ones."""
    from gefu_sim.policies.gefu_model import GefuModel

    ckpt = tmp_path / "bf16.safetensors"
    train_policy(spec(), tiny_cache, get_profile("quick", **{**TINY, "epochs": 1, "bf16": "on"}), ckpt, progress=False)
    m = GefuModel(ckpt, strategy="cmb")
    assert m._bf16_model is not None and next(m._bf16_model.parameters()).dtype == torch.bfloat16
    assert next(m.model.parameters()).dtype == torch.float32
    x = np.random.default_rng(0).random((16, 3, 32, 32), dtype=np.float32)
    with torch.no_grad():
        fp32 = m.label_scaling.degrees(m.model(torch.from_numpy(x)).numpy()[:, 0])
    assert m.precision == "bf16"
    bf16 = m.predict_deg(x)
    # batch 1 runs the bf16 copy too (before, it ran fp32: a resumed run's last episode differed)
    np.testing.assert_allclose(m.predict_deg(x[:1]), bf16[:1], rtol=0.02, atol=0.05)
    assert not np.allclose(m.predict_deg(x[:1]), fp32[:1], rtol=1e-5, atol=1e-4)
    assert not np.array_equal(bf16, fp32)  # the copy did run
    # bf16 keeps 8 bits of mantissa (~0.4 % per rounding); through a ResNet-18 that came to 0.24 deg
    # against a spread of 4.8 deg here: the bound is 4x that, far below what wrong weights would give
    assert np.max(np.abs(bf16 - fp32)) < 0.1 * (np.ptp(fp32) + np.mean(np.abs(fp32))), (bf16, fp32)


def test_the_policy_fingerprint_names_the_inference_precision(tiny_cache, tmp_path, monkeypatch):
    """A checkpoint with bf16 = "auto" runs bf16 on a CPU with bf16 matmul and fp32 on one
    without: its rows differ, so its closed-loop key (the policy fingerprint) must too."""
    import gefu_sim.models.train as train_mod
    from gefu_sim.pipeline import policy_fingerprint

    ckpt = tmp_path / "auto.safetensors"
    train_policy(spec(), tiny_cache, get_profile("quick", **{**TINY, "epochs": 1, "bf16": "auto"}), ckpt, progress=False)
    s = spec(checkpoint=ckpt)
    monkeypatch.setattr(train_mod, "cpu_has_bf16_matmul", lambda: True)
    with_bf16 = policy_fingerprint(s, "quick")
    monkeypatch.setattr(train_mod, "cpu_has_bf16_matmul", lambda: False)
    without = policy_fingerprint(s, "quick")
    assert with_bf16 != without and without == policy_fingerprint(s, "quick")


def test_validation_keeps_its_share_with_a_label_look_ahead():
    """With a 5 s look-ahead the protocol's training windows end by 35 s of each minute: the last
    fifth of that (from 28 s) validates. The earlier rule (from 32 s) kept 8.7 % in validation."""
    from gefu_sim.data.protocol import TRAIN, ProtocolConfig, split_codes, validation_rows

    cfg = ProtocolConfig(lookahead_ms=5000.0)
    t_end = np.arange(0.05, 600.0, 0.05)  # ten minutes of 50 ms windows
    split = split_codes(t_end, cfg)
    val = validation_rows(t_end, np.zeros(len(t_end), int), split, cfg)
    train = split == TRAIN
    assert np.mean(val[train]) == pytest.approx(0.2, abs=0.005)
    assert np.mod(t_end[val], 60.0).min() == pytest.approx(28.0, abs=1e-6)


def test_no_training_label_is_read_from_validation_time():
    """With a 300 ms look-ahead the 6 windows before each validation boundary would train on
    labels from validation time: they are neither trained on nor validated."""
    from types import SimpleNamespace

    from gefu_sim.data.protocol import TRAIN, ProtocolConfig, split_codes, validation_gap_rows
    from gefu_sim.models.train import _split_training

    cfg = ProtocolConfig(lookahead_ms=300.0)
    t_end = np.round(np.arange(0.05, 180.0, 0.05), 6)  # three minutes of 50 ms windows
    split = split_codes(t_end, cfg)
    cache = SimpleNamespace(protocol=cfg, t_s=t_end, recording=np.zeros(len(t_end), int), split=split)
    gap = validation_gap_rows(t_end, cache.recording, split, cfg)
    boundary = 0.8 * (40.0 - 0.3)
    assert gap.sum() == 3 * 6 and np.all(np.abs(np.mod(t_end[gap], 60.0) - (boundary - 0.15)) < 0.15 + 1e-6)
    idx = np.flatnonzero(split == TRAIN)
    train, val = _split_training(cache, idx)
    assert not np.any(train & val) and not np.any(train & gap[idx]) and not np.any(val & gap[idx])
    assert np.all(t_end[idx][train] + 0.3 <= np.floor_divide(t_end[idx][train], 60.0) * 60.0 + boundary + 1e-6)
    assert np.array_equal(validation_gap_rows(t_end, cache.recording, split, ProtocolConfig()), np.zeros(len(t_end), bool))


def test_damaged_checkpoints_and_weights_files_are_named_in_one_line(tmp_path):
    """A checkpoint with bad JSON or missing metadata, and an ImageNet weights file that is no
    state dict, were a JSONDecodeError, a KeyError or an OSError from deep inside."""
    import pickle

    from safetensors.torch import save_file

    from gefu_sim.models.backbones import load_imagenet_weights
    from gefu_sim.policies.gefu_model import GefuModel

    model = build_model("gefu1", "resnet18")
    save_file({"w": torch.zeros(1)}, str(tmp_path / "bad_json.safetensors"), metadata={"gefu": "{not json"})
    with pytest.raises(CheckpointError, match="bad_json.safetensors: its gefu-sim metadata is not valid JSON"):
        load_checkpoint(tmp_path / "bad_json.safetensors")
    save_checkpoint(tmp_path / "bare.safetensors", model, {"backbone": "resnet18"})
    with pytest.raises(CheckpointError, match="bare.safetensors: its metadata lacks architecture"):
        load_checkpoint(tmp_path / "bare.safetensors")
    save_checkpoint(tmp_path / "half.safetensors", model, {"architecture": "gefu1", "backbone": "resnet18"})
    with pytest.raises(CheckpointError, match="half.safetensors: its metadata lacks input, window_ms, event_scaling"):
        GefuModel(tmp_path / "half.safetensors")
    (tmp_path / "trunc.pth").write_bytes(b"PK\x03\x04 cut short")
    (tmp_path / "objects.pth").write_bytes(pickle.dumps({"w": object()}, protocol=2))  # torch.load's own protocol
    for name, phrase in (("trunc.pth", "not a readable .pth/.safetensors state dict"),
                         ("objects.pth", "a pickle holding more than tensors, refused")):
        with pytest.raises(ValueError, match=phrase):
            load_imagenet_weights(build_model("gefu1", "resnet18").backbone, tmp_path / name)
