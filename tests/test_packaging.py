"""The wheel ships the whole package: every module, the Hydra configs, the C/C++ sources, the firmware, the
thesis' numbers — whatever lies under ``motionparallax/``."""

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "motionparallax"
BUILT = {".pyc", ".pyo", ".so", ".o"}  # what a build or a run leaves in the tree, never shipped


def package_files() -> list[str]:
    """The files under motionparallax/, relative to the repository: git's list where this is a checkout (a
    clean clone has no others), else a walk without byte-code and build products."""
    try:
        out = subprocess.run(
            ["git", "-C", str(ROOT), "ls-files", "-z", "motionparallax"], capture_output=True, check=True
        ).stdout.decode()
        files = [f for f in out.split("\0") if f and (ROOT / f).is_file()]
        if files:
            return sorted(files)
    except (OSError, subprocess.CalledProcessError):
        pass
    return sorted(
        str(p.relative_to(ROOT))
        for p in PACKAGE.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix not in BUILT
    )


def test_every_data_file_is_matched_by_the_package_data_globs():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    matched = set()
    for package, patterns in setuptools["package-data"].items():
        folder = ROOT / package.replace(".", "/")
        for pattern in patterns:
            matched.update(str(p.relative_to(ROOT)) for p in folder.glob(pattern) if p.is_file())
    data = [f for f in package_files() if not f.endswith(".py")]
    assert data, "no data files found: the configs at least should be there"
    missing = sorted(set(data) - matched)
    assert not missing, f"not shipped (add them to [tool.setuptools.package-data] in pyproject.toml): {missing}"


def test_every_module_folder_is_a_package():
    """``packages.find`` only takes folders with an ``__init__.py``: a module elsewhere would be left out."""
    folders = {(ROOT / f).parent for f in package_files() if f.endswith(".py")}
    assert not sorted(str(d.relative_to(ROOT)) for d in folders if not (d / "__init__.py").is_file())


@pytest.mark.slow
def test_the_wheel_holds_every_file_of_the_package(tmp_path):
    """Build the wheel from a copy of the tracked files (what a clean clone has) and list it."""
    src = tmp_path / "src"
    for rel in [*package_files(), "pyproject.toml", "README.md"]:
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, src / rel)
    res = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", str(src), "-w", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    (wheel,) = tmp_path.glob("motionparallax-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = sorted(set(package_files()) - names)
    assert not missing, f"{wheel.name} lacks {missing}"
    for needed in [
        "motionparallax/conf/config.yaml",
        "motionparallax/conf/hydra/launcher/slurm.yaml",
        "motionparallax/conf/hydra/sweeper/optuna_nac.yaml",
        "motionparallax/accel/csrc/step.cpp",
        "motionparallax/accel/csrc/matching_pursuit.c",
        "motionparallax/reference/thesis.yaml",
        "motionparallax/sources/rig/firmware/xytable/xytable.ino",
    ]:
        assert needed in names
    entry_points = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    scripts = zipfile.ZipFile(wheel).read(entry_points).decode()
    assert all(f"{app} = motionparallax.apps." in scripts for app in ("mp-train", "mp-evaluate", "mp-infer"))
