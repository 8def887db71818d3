"""Capturing sweeps on the (emulated) rig, resuming an interrupted capture, and training from the dataset."""

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose as hcompose
from hydra import initialize_config_dir

from motionparallax.apps.capture import capture
from motionparallax.runtime.cli import CONF_DIR
from motionparallax.sources.rig import RigError
from motionparallax.sources.rig.dataset import SweepDataset

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_projection import measure_shift  # noqa: E402

CONF = Path(CONF_DIR)
pytestmark = pytest.mark.skipif(shutil.which("g++") is None, reason="the emulator compiles the firmware with g++")


def capture_cfg(out, *over):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return hcompose("capture", [f"out={out}", "emulate=true", "interactive=false", "depths=[0.4,0.7,1.0]", *over])


def test_capture_on_the_emulator_writes_a_complete_dataset(tmp_path):
    data = capture(capture_cfg(tmp_path / "ds"), log=lambda *_: None)
    assert data.depths() == [0.4, 0.7, 1.0]
    m = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert m["frames_per_sweep"] == 5 and m["lateral_step_m"] == pytest.approx(0.03) and m["camera"]["width"] == 640
    frames = data.frames(0.7).astype(np.float64)
    f = m["camera"]["focal_px"]
    # The camera rode the table 3 cm between frames: the object moved f·b/d px.
    assert measure_shift(frames[1], frames[2], slice(200, 280), slice(300, 400)) == pytest.approx(
        f * 0.03 / 0.7, abs=0.1
    )


def test_interrupted_capture_resumes_without_redoing_or_losing_frames(tmp_path):
    out = tmp_path / "ds"
    # The link drops at the 19th reply: ID?, CFG?, then HOME + 5 × (POS?, MOVE) per sweep, so in the second one.
    with pytest.raises(RigError, match="connection lost|no complete reply"):
        capture(capture_cfg(out, "emulator.fault=disconnect", "emulator.fault_after=19"), log=lambda *_: None)
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("*.png")}
    part = SweepDataset(out)
    assert part.depths() == [0.4] and 5 <= len(before) < 10  # the first sweep complete, not the second
    assert not list(out.glob("*.tmp"))  # nothing half-written
    data = capture(capture_cfg(out), log=lambda *_: None)
    assert data.depths() == [0.4, 0.7, 1.0]
    after = {p.name: p.stat().st_mtime_ns for p in out.glob("*.png")}
    assert len(after) == 15 and all(after[k] == v for k, v in before.items())  # earlier frames kept, not redone


@pytest.mark.slow
def test_train_and_evaluate_from_a_recorded_dataset(tmp_path, subprocess_env):
    import subprocess

    from motionparallax.apps.train import run_training

    capture(capture_cfg(tmp_path / "ds", "depths=[0.4,0.5,0.6,0.7,0.8,0.9,1.0]"), log=lambda *_: None)
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = hcompose(
            "config",
            [
                "task=parallax_rig",
                "data=recorded",
                f"data.path={tmp_path / 'ds'}",
                "train.steps=30",
                "train.log_every=10",
                "train.progress=false",
                "task.depth.calibration_sweeps=1",
            ],
        )
    summary = run_training(cfg, tmp_path / "run")
    assert summary["depth_fit"]["split_sizes"]["train"] >= 1
    ev = tmp_path / "ev"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.evaluate",
            "task=parallax",
            f"checkpoint={tmp_path / 'run'}",
            "parallax.sweeps_per_depth=1",
            "parallax.random_uniform=0",
            "parallax.random_depths=[0.5]",
            f"hydra.run.dir={ev}",
        ],
        check=True,
        env=subprocess_env,
        capture_output=True,
        timeout=300,
    )
    m = json.loads((ev / "metrics.json").read_text())
    assert [r["depth_m"] for r in m["depth_table"]] == pytest.approx([0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0])
