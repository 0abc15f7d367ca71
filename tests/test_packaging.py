"""The package as a wheel carries it: every module, model, config and sweep is declared in
pyproject.toml (fast), the built wheel holds exactly those files, and the app finds its
configs and sweeps inside an installed package as in a checkout. `.ci/run` installs the
wheel outside the checkout and runs `jlearn --help`, a named sweep and a small job there."""

import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from jlearn import app

ROOT = Path(app.paths.PACKAGE).resolve().parent


def _setuptools():
    with open(ROOT / "pyproject.toml", "rb") as fh:
        return tomllib.load(fh)["tool"]["setuptools"]


def _source(pkg: str, dirs: dict) -> Path:
    """The checkout folder of package `pkg` (package-dir mappings, else its dotted path)."""
    for name, d in dirs.items():
        if pkg == name or pkg.startswith(name + "."):
            return ROOT / d / pkg[len(name):].lstrip(".").replace(".", "/")
    return ROOT / pkg.replace(".", "/")


def _checkout_files(pkg: str, packages, dirs) -> set:
    """Files of `pkg`'s folder that belong to it (none of another listed package's)."""
    d = _source(pkg, dirs)
    inner = [_source(q, dirs) for q in packages if q != pkg and _source(q, dirs).is_relative_to(d)]
    return {p for p in d.rglob("*") if p.is_file() and "__pycache__" not in p.parts
            and not any(p.is_relative_to(i) for i in inner)}


def _declared():
    """wheel path -> checkout path of every file pyproject.toml ships, and every file of the
    packages' folders."""
    conf = _setuptools()
    packages, dirs, data = conf["packages"], conf.get("package-dir", {}), conf["package-data"]
    shipped, present = {}, set()
    for pkg in packages:
        d = _source(pkg, dirs)
        files = _checkout_files(pkg, packages, dirs)
        present |= files
        chosen = {p for p in files if p.suffix == ".py" and p.parent == d}
        chosen |= {p for g in data.get(pkg, ()) for p in d.glob(g) if p.is_file()}
        for p in chosen:
            shipped[str(Path(*pkg.split("."), p.relative_to(d)))] = p
    return shipped, present


def test_every_package_config_and_sweep_file_is_declared():
    conf = _setuptools()
    packages = set(conf["packages"])
    subpackages = {".".join(p.parent.relative_to(ROOT).parts)
                   for p in (ROOT / "jlearn").rglob("__init__.py")}
    assert subpackages <= packages, sorted(subpackages - packages)
    assert conf["package-dir"] == {"jlearn.configs": "configs", "jlearn.sweeps": "sweeps"}
    shipped, present = _declared()
    assert set(shipped.values()) == present, sorted(map(str, present - set(shipped.values())))
    for folder, pkg in (("configs", "jlearn/configs"), ("sweeps", "jlearn/sweeps")):
        files = [p for p in (ROOT / folder).rglob("*") if p.is_file()]
        assert files and all(
            str(Path(pkg, p.relative_to(ROOT / folder))) in shipped for p in files), folder
    assert "jlearn/worlds/models/planar3.xml" in shipped and "jlearn/configs/config.yaml" in shipped


def test_the_app_finds_configs_and_sweeps_in_a_package_or_a_checkout(tmp_path):
    assert Path(app.CONFIG_DIR) == ROOT / "configs" and Path(app.SWEEPS_DIR) == ROOT / "sweeps"
    pkg = tmp_path / "site" / "jlearn"
    (pkg / "configs").mkdir(parents=True)
    (pkg / "sweeps").mkdir()
    assert app.packaged("configs", str(pkg)) == str(pkg / "configs")
    assert app.packaged("sweeps", str(pkg)) == str(pkg / "sweeps")
    bare = tmp_path / "checkout" / "jlearn"
    bare.mkdir(parents=True)
    assert app.packaged("sweeps", str(bare)) == str(tmp_path / "checkout" / "sweeps")


def test_a_named_sweep_runs_from_any_folder(tmp_path):
    """`jlearn -cn NAME` finds sweeps/NAME.yaml from outside the checkout, and the command a
    report records is the user's."""
    r = subprocess.run([sys.executable, "-m", "jlearn", "-cn", "seeds_100", "--cfg", "job"],
                       capture_output=True, text=True, timeout=180, cwd=tmp_path,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr[-3000:]
    assert "sweep_name: seeds_100" in r.stdout and "runs: 100" in r.stdout
    argv = sys.argv
    try:
        sys.argv = ["jlearn", *app.SWEEPS_ARGS, "-cn", "seeds_100", "progress=false"]
        assert app._command() == "jlearn -cn seeds_100 progress=false"
    finally:
        sys.argv = argv


@pytest.mark.slow
def test_the_built_wheel_holds_exactly_the_declared_files(tmp_path):
    """Built from a copy of what pyproject.toml names (the build writes beside its source)."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src)
    for name in ("jlearn", "configs", "sweeps"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps",
                        "--wheel-dir", str(tmp_path / "dist"), str(src)],
                       capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    (wheel,) = (tmp_path / "dist").glob("jlearn-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = {n for n in z.namelist() if ".dist-info/" not in n}
    shipped, _ = _declared()
    assert names == set(shipped), (sorted(names - set(shipped)), sorted(set(shipped) - names))
