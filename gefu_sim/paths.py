"""Where gefu-sim finds its spec files and where it writes its outputs.

Specs (scenario files `envs/*.toml`, policy specs `policies/*.toml`, study definitions
`studies/*.toml`, sweep definitions `sweeps/*.toml`) ship inside the package: the repository's
top-level `envs/`, `policies/`, `studies/` and `sweeps/` are installed as `gefu_sim.specs_envs`,
`gefu_sim.specs_policies`, `gefu_sim.specs_studies` and `gefu_sim.specs_sweeps` (pyproject.toml
maps them), and read through importlib.resources,
so a plain `pip install .` works from any folder. A folder of the same name in the current
directory (the workspace) takes precedence, file by file; a `.toml` path given on the command
line is used as it is.

Outputs (data/, checkpoints/, results/) are relative to the current directory, never to the
package: run from the checkout they land in the checkout, as before; run from elsewhere they
land there, and an installed package never writes into site-packages.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from gefu_sim.config import ConfigError

SPEC_KINDS = {"envs": "gefu_sim.specs_envs", "policies": "gefu_sim.specs_policies", "studies": "gefu_sim.specs_studies",
              "sweeps": "gefu_sim.specs_sweeps"}


def workspace() -> Path:
    """The folder outputs are relative to: the current directory at call time."""
    return Path.cwd()


def _packaged(kind: str):
    return resources.files(SPEC_KINDS[kind])


def spec_names(kind: str) -> list[str]:
    """Names of the specs of `kind` ("envs", "policies", "studies" or "sweeps"), user folder and packaged ones."""
    names = {p.name[:-5] for p in _packaged(kind).iterdir() if p.name.endswith(".toml")}
    user = workspace() / kind
    if user.is_dir():
        names |= {p.stem for p in user.glob("*.toml")}
    return sorted(names)


def find_spec(kind: str, name: str) -> Path | None:
    """The file for spec `name`: ./<kind>/<name>.toml if present, else the packaged one."""
    user = workspace() / kind / f"{name}.toml"
    if user.is_file():
        return user
    packaged = _packaged(kind) / f"{name}.toml"
    if packaged.is_file():
        # Installed packages are plain folders (wheel or editable install), so this is a real path.
        return Path(str(packaged))
    return None


# What a spec of each kind is called in messages
NOUNS = {"envs": "scenario", "policies": "policy", "studies": "study", "sweeps": "sweep"}


def spec_path(kind: str, name_or_path: str | Path) -> Path:
    """The file of a spec given by name (find_spec) or as a .toml path (taken as given: reading
    it reports a missing file). An unknown name is one ConfigError listing the known ones."""
    text = str(name_or_path)
    if text.endswith(".toml"):
        return Path(text)
    path = find_spec(kind, text)
    if path is None:
        raise ConfigError(f"unknown {NOUNS[kind]} {text!r}; choose one of {', '.join(spec_names(kind))} "
                          "or pass a .toml path")
    return path


def shown_path(path: Path) -> str:
    """How a spec file is named in messages: relative to the workspace when inside it,
    `<package>/<kind>/<file>` for a packaged one."""
    path = Path(path)
    try:
        return str(path.resolve().relative_to(workspace().resolve()))
    except ValueError:
        pass
    for kind in SPEC_KINDS:
        folder = Path(str(_packaged(kind)))
        if path.resolve().parent == folder.resolve():
            return f"<gefu-sim>/{kind}/{path.name}"
    return str(path)

