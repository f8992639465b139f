"""Look at a scenario: the expert drives it while APS | DVS | top-down panels are recorded."""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from gefu_sim.env.registration import make_env
from gefu_sim.env.scenario import load_scenario
from gefu_sim.media import save_png, write_video


def drive_panels(scenario, seconds: float, seed: int = 0, every: int = 1, desc: str | None = None):
    """Yield (step, panel RGB uint8, info) while the expert drives `seconds` of `scenario`."""
    sc = load_scenario(scenario)
    env = make_env(sc, render_mode="rgb_array")
    try:
        obs, info = env.reset(seed=seed)
        n = int(round(seconds * sc.policy_hz))
        for k in tqdm(range(n), desc=desc or f"render {sc.name}", unit="step"):
            obs, _, terminated, truncated, info = env.step(env.unwrapped.expert_action())
            if k % every == 0 or k == n - 1:
                yield k, env.render(), info
            if terminated or truncated:
                return
    finally:
        env.close()


def render_video(scenario, seconds: float, out: Path, seed: int = 0) -> dict:
    sc = load_scenario(scenario)
    frames = 0

    def panels():
        nonlocal frames
        for _, panel, _ in drive_panels(sc, seconds, seed):
            frames += 1
            yield panel

    write_video(out, panels(), fps=sc.policy_hz)
    return {"scenario": sc.name, "frames": frames, "seconds": frames / sc.policy_hz, "out": str(out)}


def still(scenario, at_s: float, out: Path, seed: int = 0) -> Path:
    """One APS | DVS | top-down panel after `at_s` seconds of driving."""
    *_, last = drive_panels(scenario, at_s, seed, every=10**9)  # one panel: `every` is longer than any drive
    save_png(out, last[1])
    return out


# When to take each README still: stop_and_go at a standstill, tunnel at its entrance.
STILL_TIMES_S = {"stop_and_go": 16.0, "tunnel": 11.0}


def demo(out_dir: Path, seed: int = 0) -> list[Path]:
    """The main job until the closed loop lands: stills of every condition and a night video."""
    from gefu_sim.env.scenario import scenario_names

    paths = [still(name, STILL_TIMES_S.get(name, 3.0), out_dir / f"{name}.png", seed) for name in scenario_names()]
    render_video("night", 6.0, out_dir / "night.mp4", seed)
    return paths + [out_dir / "night.mp4"]


__all__ = ["demo", "drive_panels", "render_video", "still"]
