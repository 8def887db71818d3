"""Online training on the rig (``data=serial``): the g++-compiled emulator over socket://, real pyserial."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest
from hydra import compose as hcompose
from hydra import initialize_config_dir

from motionparallax.apps.evaluate import run_evaluation
from motionparallax.apps.train import run_training
from motionparallax.runtime.checkpoint import load_checkpoint
from motionparallax.runtime.cli import CONF_DIR
from motionparallax.runtime.factory import build_geometry, build_sweep_source, check_common
from motionparallax.runtime.schema import ConfigError
from motionparallax.sources.images import ImageError
from motionparallax.sources.rig import RigEmulator, RigError
from motionparallax.sources.rig.online import open_serial_source

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import default_signals
from test_projection import measure_shift  # noqa: E402

CONF = Path(CONF_DIR)
pytestmark = pytest.mark.skipif(shutil.which("g++") is None, reason="the emulator compiles the firmware with g++")

# Replies per sweep on the emulator: HOME, then per stop POS? and MOVE (the driver's move) and POS? (the virtual
# camera reading where the table is); ID? and CFG? once when the port is opened.
REPLIES_PER_SWEEP = 1 + 3 * 5


def serial_cfg(*over, name="config"):
    base = (
        [
            "task=parallax_rig",
            "data=serial",
            "data.emulate=true",
            "train.progress=false",
            "train.log_every=50",
            "task.depth.calibration_sweeps=1",
        ]
        if name == "config"
        else []
    )
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return hcompose(name, [*base, *over])


def emulators_running() -> list[int]:
    """This process' live children that run the firmware's host build (the emulator)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        name, rest = text[text.index("(") + 1 : text.rindex(")")], text[text.rindex(")") + 2 :].split()
        if name.startswith("motionparallax") and int(rest[1]) == os.getpid() and rest[0] != "Z":
            pids.append(int(stat.parent.name))
    return pids


def object_shift(frames: np.ndarray, k: int) -> float:
    """How far the object moved left from frame k to k+1 (px), in a block on the object at every training depth."""
    return measure_shift(
        frames[k].astype(np.float64), frames[k + 1].astype(np.float64), slice(200, 280), slice(300, 400)
    )


@pytest.mark.slow
def test_training_moves_the_table_and_learns_from_its_frames(tmp_path):
    cfg = serial_cfg("train.steps=300")
    summary = run_training(cfg, tmp_path / "run")
    rig = summary["rig"]["training"]
    # The schedule dwells 5 pairs × 15 actions = 75 steps per depth: the reset and the depth changes at steps
    # 75, 150, 225, 300 make 5 sweeps of 5 stops, 4 × 3 cm from 10 mm.
    assert (rig["sweeps"], rig["homes"], rig["moves"], rig["frames"], rig["cache_hits"]) == (5, 5, 25, 25, 0)
    assert rig["positions_mm"] == [10.0, 40.0, 70.0, 100.0, 130.0]
    assert rig["emulator_replies"] == 2 + 5 * REPLIES_PER_SWEEP  # the emulator's own count: the table did move
    assert summary["rig"]["moves_per_step"] == pytest.approx(25 / 300)
    cal = summary["rig"]["calibration"]  # one sweep per training depth, read depth by depth: one capture each
    assert (cal["sweeps"], cal["moves"]) == (7, 35) and summary["depth_fit"]["split_sizes"]["train"] >= 1

    # The frames training learnt from last (the env's state in the checkpoint) came off the table: the camera
    # moved right 3 cm per frame, so the object moved f·b/d px to the left.
    env = load_checkpoint(tmp_path / "run")["run_state"]["env"]
    frames, depth = env["_frames"][0].numpy(), float(env["_depth"][0])
    f = build_geometry(cfg.task).camera.focal_px
    for k in range(4):
        assert object_shift(frames, k) == pytest.approx(f * 0.03 / depth, abs=0.15)
    assert not emulators_running()  # training's end stopped the table, closed the port and the emulator

    ev = serial_cfg(
        f"checkpoint={tmp_path / 'run'}",
        "task=parallax",
        "parallax.sweeps_per_depth=1",
        "parallax.random_depths=[0.45]",
        "parallax.random_uniform=0",
        name="evaluate",
    )
    m = run_evaluation(ev, tmp_path / "ev")  # fresh captures on a fresh emulated rig, training's and another depth
    assert m["images"] == "serial:emulator"
    assert [r["depth_m"] for r in m["depth_table"]] == pytest.approx([0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0])
    assert [r["depth_m"] for r in m["depth_table_random"]] == [0.45]
    assert not emulators_running()


def test_the_sweep_is_kept_while_the_depth_stays_and_the_rig_is_closed_after():
    cfg = serial_cfg("data.home=start")
    with build_sweep_source(cfg) as src:
        a = src.new_scene(0.5, None)
        assert src.new_scene(0.5, None) is a  # same depth: no motion
        assert (src.counts["sweeps"], src.counts["cache_hits"], src.counts["moves"]) == (1, 1, 5)
        b = src.new_scene(0.8, None)  # the object moved: a new sweep, no second HOME (data.home=start)
        assert (src.counts["sweeps"], src.counts["homes"], src.counts["moves"]) == (2, 1, 10)
        assert object_shift(b, 0) == pytest.approx(src.geometry.camera.shift_px(0.03, 0.8), abs=0.1)
        assert a.shape == (5, 480, 640) and a.dtype == np.float32
    assert not src.table.port.is_open and src.emulator.proc.poll() is not None and not emulators_running()


def test_a_real_camera_on_the_table_and_the_prompt(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(10):  # an image sequence stands in for the camera: cv2.VideoCapture reads it as a device
        cv2.imwrite(str(tmp_path / f"img_{i:03d}.png"), rng.integers(0, 256, (480, 640), dtype=np.uint8))

    @contextmanager
    def rig(*over, ask=input):
        """The table on its own port, as a device would be (the emulator takes one connection in its life)."""
        with RigEmulator() as emu:
            cfg = serial_cfg(
                "data.emulate=false",
                f"data.url={emu.url}",
                f"data.camera={tmp_path / 'img_%03d.png'}",
                "data.timeout=0.5",
                *over,
            )
            check_common(cfg)
            with open_serial_source(cfg, build_geometry(cfg.task), ask=ask) as src:
                yield src

    asked = []
    with rig(ask=asked.append) as src:
        frames = src.new_scene(0.7, None)
        assert asked == ["Place the object at 0.70 m and press Enter "] and src.counts["moves"] == 5
        assert np.array_equal(frames[2], cv2.imread(str(tmp_path / "img_002.png"), 0) / np.float32(255))

    def closed_stdin(_):
        raise EOFError

    with rig(ask=closed_stdin) as src, pytest.raises(ConfigError, match="stdin is closed.*data.interactive=false"):
        src.new_scene(0.7, None)
    with rig("data.interactive=false", "task.camera.width=320", "task.camera.height=240") as src:
        with pytest.raises(ImageError, match="frames of 640×480 px, but task.camera is 320×240"):
            src.new_scene(0.7, None)
    assert not emulators_running()


def test_lost_reply_mid_training_is_one_clear_error_within_the_timeout(tmp_path):
    # Reply 30 is in the second sweep (the first depth change, at step 75); no retries, so it is final.
    cfg = serial_cfg(
        "train.steps=300",
        "data.emulator.fault=no_reply",
        "data.emulator.fault_after=30",
        "data.timeout=0.5",
        "data.retries=0",
    )
    t0 = time.monotonic()
    with pytest.raises(RigError, match=r"XY table: '(MOVE|POS\?)[^']*' failed: no complete reply within"):
        run_training(cfg, tmp_path / "run")
    assert time.monotonic() - t0 < 10.0
    assert not emulators_running()


@pytest.mark.slow
def test_disconnect_mid_training_ends_the_app_with_one_line(tmp_path, subprocess_env):
    t0 = time.monotonic()
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.train",
            "task=parallax_rig",
            "data=serial",
            "data.emulate=true",
            "data.emulator.fault=disconnect",
            "data.emulator.fault_after=30",
            "data.timeout=0.5",
            "train.steps=300",
            "train.progress=false",
            f"hydra.run.dir={tmp_path}",
        ],
        capture_output=True,
        text=True,
        env=subprocess_env,
        timeout=90,
    )
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: XY table: ") and "connection lost" in lines[0], res.stderr
    assert time.monotonic() - t0 < 60.0


@pytest.mark.slow
def test_interrupted_training_stops_the_table_and_writes_its_checkpoint(tmp_path, subprocess_env):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.train",
            "task=parallax_rig",
            "data=serial",
            "data.emulate=true",
            "train.steps=100000",
            "train.checkpoint_every=50",
            "train.progress=false",
            f"hydra.run.dir={tmp_path}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=subprocess_env,
        preexec_fn=default_signals,
    )
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "checkpoints" / "step_00000050.pt").exists():  # training is under way
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads((tmp_path / "train_summary.json").read_text())
    assert summary["interrupted"] == "SIGINT" and summary["rig"]["training"]["moves"] >= 5


@pytest.mark.parametrize(
    "over, match",
    [
        (["data.emulate=false"], r"data.url is missing: give the XY table's port, data.url=/dev/ttyACM0"),
        (["train.num_envs=2"], r"train.num_envs=2: data=serial has one table and one object"),
        (["data.home=never"], r"data.home='never': expected one of sweep, start"),
        (["data.emulator.fault=smoke"], r"data.emulator.fault='smoke': expected one of no_reply"),
    ],
)
def test_bad_serial_config_is_one_clear_error_before_any_work(tmp_path, over, match):
    with pytest.raises(ConfigError, match=match):
        run_training(serial_cfg(*over), tmp_path / "run")
    assert not (tmp_path / "run").exists() and not emulators_running()
