"""Faults of issue 20: each one ends in one line (rc 2, or 130/143 for a signal) and loses nothing.

Rows: two runs into one directory, empty / non-finite / hand-damaged checkpoints, too many eyes for the
memory, a full disk (before and during a run), a read-only checkpoints folder, temp files left by SIGKILL,
SIGINT/SIGTERM during start-up and capture, the rig on another port on resume, a config typo, a camera
that stops delivering frames; and the SIGKILL loop: ≥ 10 kills, each resumed with ``train.resume=auto``.
"""

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from conftest import default_signals

from motionparallax.runtime.checkpoint import CheckpointError, load_checkpoint, remove_stale_temps
from motionparallax.runtime.rundir import RunDirError, RunLock, check_writable

SMALL = ["train.progress=false", "data.builtin_count=3", "data.builtin_size=200", "train.num_envs=1"]
TRAIN = [sys.executable, "-m", "motionparallax.apps.train"]


def one_line_error(res, rc=2, match=""):
    """The app failed with ``rc`` and exactly one line on stderr, starting ``error:``."""
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == rc, (res.returncode, res.stderr[-3000:])
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr[-3000:]
    assert match in lines[0], lines[0]
    return lines[0]


def run(args, env, timeout=300, **kw):
    return subprocess.run(args, env=env, capture_output=True, text=True, timeout=timeout, **kw)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A small finished vergence run (20 steps, a checkpoint every 10)."""
    from hydra import compose, initialize_config_dir

    from motionparallax.apps.train import run_training
    from motionparallax.runtime.cli import CONF_DIR

    out = tmp_path_factory.mktemp("trained")
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", ["train.steps=20", "train.checkpoint_every=10", "train.log_every=10", *SMALL])
    run_training(cfg, out)
    return out


def damaged(tmp_path, trained, edit, name="damaged.pt"):
    ck = dict(torch.load(trained / "checkpoints" / "last.pt", weights_only=True))
    edit(ck)
    path = tmp_path / name
    torch.save(ck, path)
    return path


def _nan(ck):
    key = next(iter(ck["coder"]))
    ck["coder"][key] = ck["coder"][key].clone()
    ck["coder"][key].view(-1)[0] = float("nan")


def _inf_agent(ck):
    key = next(k for k, v in ck["agent"]["loss"].items() if v.is_floating_point())
    ck["agent"]["loss"][key] = torch.full_like(ck["agent"]["loss"][key], float("inf"))


def _wrong_shape(ck):
    key = next(iter(ck["coder"]))
    ck["coder"][key] = torch.zeros(3, 5)


def _missing_tensor(ck):
    ck["agent"] = {"loss": dict(ck["agent"]["loss"])}
    del ck["agent"]["loss"][next(iter(ck["agent"]["loss"]))]


def _missing_entry(ck):
    del ck["coder"]


def _bad_config(ck):
    ck["config"] = "just: [a, broken"


DAMAGE = {
    "nan": (_nan, "holds NaN or inf"),
    "inf": (_inf_agent, "holds NaN or inf"),
    "wrong_shape": (_wrong_shape, "do not fit its config"),
    "missing_tensor": (_missing_tensor, "do not fit"),
    "missing_entry": (_missing_entry, "no coder entry"),
    "bad_config": (_bad_config, "config does not parse"),
}


# --- row: two trainings into one run directory ---------------------------------------------------------
def test_a_second_run_into_a_held_directory_is_refused(tmp_path, compose):
    from motionparallax.apps.train import run_training

    with RunLock(tmp_path, app="another-run"):
        with pytest.raises(
            RunDirError,
            match=rf"hydra.run.dir={tmp_path} is in use by pid {os.getpid()} on .*"
            "another-run",
        ):
            run_training(compose(["train.steps=5", *SMALL]), tmp_path)
        assert not (tmp_path / "checkpoints").exists()  # refused before writing anything
    run_training(compose(["train.steps=5", *SMALL]), tmp_path)  # the lock went with its holder
    assert load_checkpoint(tmp_path)["step"] == 5


@pytest.mark.slow
def test_two_trainings_into_one_directory_the_second_is_refused(tmp_path, subprocess_env):
    runs = tmp_path / "run"
    first = subprocess.Popen(
        [*TRAIN, "train.steps=1000000", "train.checkpoint_every=50", *SMALL, f"hydra.run.dir={runs}"],
        env=subprocess_env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_signals,
    )
    try:
        deadline = time.time() + 120
        while not (runs / "checkpoints" / "step_00000050.pt").exists() and time.time() < deadline:
            time.sleep(0.2)
        before = (runs / "checkpoints" / "step_00000050.pt").read_bytes()
        res = run(
            [*TRAIN, "train.steps=100", "train.checkpoint_every=50", *SMALL, f"hydra.run.dir={runs}"], subprocess_env
        )
        one_line_error(res, 2, f"is in use by pid {first.pid} on ")
        assert first.poll() is None  # the first goes on, its checkpoints its own
        assert (runs / "checkpoints" / "step_00000050.pt").read_bytes() == before
    finally:
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=120)
    assert first.returncode == 0
    res = run([*TRAIN, "train.steps=10", *SMALL, "train.resume=auto", f"hydra.run.dir={runs}"], subprocess_env)
    assert res.returncode == 0, res.stderr  # a resume of the finished run takes the directory


# --- rows: empty, non-finite and hand-damaged checkpoints ------------------------------------------------
def test_an_empty_checkpoint_is_one_checkpoint_error_everywhere(tmp_path, compose):
    from motionparallax.apps.train import run_training
    from motionparallax.depth.disparity import VergenceAgent
    from motionparallax.depth.estimator import DepthEstimator

    empty = tmp_path / "empty.pt"
    empty.touch()
    for load in (load_checkpoint, VergenceAgent.from_checkpoint, DepthEstimator.from_checkpoint):
        with pytest.raises(CheckpointError, match=r"empty \(0 bytes\)"):
            load(empty)
    with pytest.raises(CheckpointError, match=r"empty \(0 bytes\)"):
        run_training(compose(["train.steps=5", f"train.resume={empty}", *SMALL]), tmp_path / "resumed")


@pytest.mark.parametrize("kind", list(DAMAGE))
def test_a_damaged_checkpoint_is_one_checkpoint_error(tmp_path, trained, compose, kind):
    from motionparallax.apps.train import run_training
    from motionparallax.depth.disparity import VergenceAgent

    edit, match = DAMAGE[kind]
    path = damaged(tmp_path, trained, edit)
    with pytest.raises(CheckpointError, match=match) as e:
        VergenceAgent.from_checkpoint(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)
    with pytest.raises(CheckpointError, match=match):
        run_training(
            compose(
                ["train.steps=30", "train.checkpoint_every=10", "train.log_every=10", f"train.resume={path}", *SMALL]
            ),
            tmp_path / "resumed",
        )


def test_a_parallax_loader_refuses_a_vergence_checkpoint_with_a_checkpoint_error(trained):
    from motionparallax.depth.estimator import DepthEstimator

    with pytest.raises(CheckpointError, match="no depth head"):
        DepthEstimator.from_checkpoint(trained)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["empty", "nan", "wrong_shape", "missing_entry"])
def test_evaluate_and_infer_refuse_a_bad_checkpoint_in_one_line(tmp_path, trained, subprocess_env, kind):
    if kind == "empty":
        path, match = tmp_path / "empty.pt", "empty (0 bytes)"
        path.touch()
    else:
        edit, match = DAMAGE[kind]
        path = damaged(tmp_path, trained, edit)
    res = run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.evaluate",
            f"checkpoint={path}",
            "trials=5",
            f"hydra.run.dir={tmp_path / 'eval'}",
        ],
        subprocess_env,
    )
    one_line_error(res, 2, match)
    res = run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.infer",
            f"checkpoint={path}",
            f"frames={trained / 'checkpoints' / '*.pt'}",
        ],
        subprocess_env,
    )
    one_line_error(res, 2, match)


# --- row: too many eyes for the memory -------------------------------------------------------------------
def test_num_envs_beyond_the_memory_is_refused_before_any_work(tmp_path, compose):
    from motionparallax.apps.train import run_training
    from motionparallax.runtime.resources import ResourceError

    with pytest.raises(ResourceError, match=r"train.num_envs=100000000: needs at least .* of memory .* lower"):
        run_training(compose(["train.steps=5", *SMALL[:3], "train.num_envs=100000000"]), tmp_path)


@pytest.mark.slow
def test_num_envs_beyond_the_memory_cli(tmp_path, subprocess_env):
    res = run(
        [*TRAIN, "train.steps=5", *SMALL[:3], "train.num_envs=100000000", f"hydra.run.dir={tmp_path}"], subprocess_env
    )
    one_line_error(res, 2, "train.num_envs=100000000: needs at least")


# --- rows: a full disk, a read-only checkpoints folder ---------------------------------------------------
def _mount(target: Path, *options: str) -> None:
    target.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root and mount(8)")
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(target)], capture_output=True, text=True
    )
    if res.returncode:
        pytest.skip(f"mounting a tmpfs is refused here: {res.stderr.strip()}")


def _umount(target: Path) -> None:
    subprocess.run(["umount", "-l", str(target)], capture_output=True)


def test_a_disk_too_small_for_the_run_is_refused_at_the_start(tmp_path, compose):
    from motionparallax.apps.train import run_training
    from motionparallax.runtime.resources import ResourceError

    disk = tmp_path / "disk"
    _mount(disk, "size=1500k")
    try:
        with pytest.raises(ResourceError, match=r"free, but the run's 11 checkpoints need about"):
            run_training(compose(["train.steps=100", "train.checkpoint_every=10", *SMALL]), disk / "run")
        assert not list((disk / "run" / "checkpoints").iterdir())
    finally:
        _umount(disk)


@pytest.mark.slow
def test_disk_full_during_training_ends_in_one_line_naming_the_last_good_checkpoint(tmp_path, subprocess_env):
    disk = tmp_path / "disk"
    _mount(disk, "size=24m")
    try:
        runs = disk / "run"
        proc = subprocess.Popen(
            [
                *TRAIN,
                "train.steps=1000",
                "train.checkpoint_every=40",
                "train.log_every=20",
                *SMALL,
                f"hydra.run.dir={runs}",
            ],
            env=subprocess_env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=default_signals,
        )
        deadline = time.time() + 120
        while not (runs / "checkpoints" / "last.pt").exists() and time.time() < deadline:
            time.sleep(0.05)
        with open(disk / "filler", "wb") as f:  # fill the disk: the next checkpoint cannot be written
            try:
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
            except OSError:
                pass
        _, err = proc.communicate(timeout=300)
        res = subprocess.CompletedProcess(proc.args, proc.returncode, "", err)
        line = one_line_error(res, 2, "ENOSPC")
        assert "training stopped and the last good checkpoint is" in line
        last_good = line.split("the last good checkpoint is ")[1].split(". ")[0]
        assert load_checkpoint(last_good)["step"] % 40 == 0  # intact
        assert not [p for p in (runs / "checkpoints").iterdir() if p.name.endswith(".tmp")]
    finally:
        _umount(disk)


@pytest.mark.slow
def test_a_read_only_checkpoints_folder_is_refused_before_training(tmp_path, subprocess_env):
    runs = tmp_path / "run"
    _mount(runs / "checkpoints", "ro", "size=100k")
    try:
        res = run([*TRAIN, "train.steps=20", *SMALL, f"hydra.run.dir={runs}"], subprocess_env)
        one_line_error(res, 2, f"hydra.run.dir/checkpoints={runs / 'checkpoints'}: not writable")
        assert not (runs / "tb").exists()  # before any work
    finally:
        _umount(runs / "checkpoints")


def test_the_write_check_probes_even_where_os_access_says_yes(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "access", lambda *a: False)
    with pytest.raises(RunDirError, match="not writable"):
        check_writable(tmp_path, "out")
    monkeypatch.undo()
    if shutil.which("chattr") is None:
        pytest.skip("no chattr")
    folder = tmp_path / "frozen"
    folder.mkdir()
    if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode:
        pytest.skip("chattr +i is refused here")
    try:
        monkeypatch.setattr(os, "access", lambda *a: True)  # where access says yes (NFS root squash, ACLs) ...
        with pytest.raises(RunDirError, match="cannot write there"):  # ... the probe finds out
            check_writable(folder, "out")
    finally:
        subprocess.run(["chattr", "-i", str(folder)], capture_output=True)


# --- row: temp files of an interrupted write ---------------------------------------------------------------
def test_temp_files_of_an_interrupted_write_are_removed_at_the_next_start(tmp_path, trained, compose):
    from motionparallax.apps.train import run_training

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    ours = [run / "checkpoints" / ".last.pt.k2j_9xqa.tmp", run / ".train_summary.json.abcdefgh.tmp"]
    others = [run / "checkpoints" / "notes.tmp", run / "checkpoints" / ".last.pt.tmp", run / "tb" / ".x.abcdefgh.tmp"]
    for p in ours + others:
        p.write_bytes(b"partial")
    run_training(
        compose(["train.steps=30", "train.checkpoint_every=10", "train.log_every=10", "train.resume=auto", *SMALL]), run
    )
    assert not any(p.exists() for p in ours) and all(p.exists() for p in others)
    assert load_checkpoint(run)["step"] == 30


def test_capture_removes_its_own_temp_frames(tmp_path):
    out = tmp_path / "data"
    out.mkdir()
    stale = out / ".d00400mm_k0.png.a1b2c3d4.tmp"
    stale.write_bytes(b"partial")
    keep = out / "d00400mm_k0.png"
    keep.write_bytes(b"frame")
    assert remove_stale_temps(out) == [stale]
    assert keep.exists() and not stale.exists()


@pytest.mark.skipif(shutil.which("g++") is None, reason="the emulator compiles the firmware with g++")
def test_capture_cleans_and_locks_its_folder(tmp_path, compose):
    from motionparallax.apps.capture import capture

    out = tmp_path / "data"
    out.mkdir()
    stale = out / ".d00400mm_k0.png.a1b2c3d4.tmp"
    stale.write_bytes(b"partial")
    cfg = compose([f"out={out}", "emulate=true", "interactive=false", "depths=[0.4]", "steps=2"], name="capture")
    with RunLock(out, app="another-capture"):
        with pytest.raises(RunDirError, match="out=.* is in use by"):
            capture(cfg, log=lambda *_: None)
    assert stale.exists()  # not touched while another process owns the folder
    data = capture(cfg, log=lambda *_: None)
    assert data.depths() == [0.4] and not stale.exists()
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


# --- row: SIGINT / SIGTERM during start-up, capture, evaluation ------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize(
    "sig,rc,delay",
    [(signal.SIGINT, 130, 0.5), (signal.SIGTERM, 143, 0.5), (signal.SIGINT, 130, 3.0), (signal.SIGTERM, 143, 3.0)],
)
def test_a_signal_during_start_up_ends_in_one_line(tmp_path, subprocess_env, sig, rc, delay):
    proc = subprocess.Popen(
        [*TRAIN, "train.steps=100", *SMALL, f"hydra.run.dir={tmp_path}"],
        env=subprocess_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_signals,
    )
    time.sleep(delay)  # importing torch (0.5 s), or Hydra composing / the env building (3 s)
    if proc.poll() is not None or (tmp_path / "tb").exists():
        proc.kill()
        pytest.skip("the start-up was over before the signal")
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    one_line_error(subprocess.CompletedProcess(proc.args, proc.returncode, out, err), rc, f"interrupted by {sig.name}")
    assert not (tmp_path / "checkpoints").exists() or not [
        p for p in (tmp_path / "checkpoints").iterdir() if p.name.endswith(".tmp")
    ]


@pytest.mark.parametrize(
    "name,raised,rc", [("SIGINT", "KeyboardInterrupt", 130), ("SIGTERM", 'Interrupted("SIGTERM")', 143)]
)
def test_an_interrupt_inside_string_code_still_exits_with_its_code(tmp_path, subprocess_env, name, raised, rc):
    """A signal that lands while code made from a string runs (a dataclass or namedtuple being made) leaves a
    flag in CPython that made ``python -m`` die by SIGINT (rc −2) after printing the one line: the start-up
    test flaked on it.  Raised there on purpose, under ``-m`` as the apps run: the line and 130 / 143."""
    (tmp_path / "interrupted_app.py").write_text(
        "from motionparallax.runtime.signals import Interrupted, exit_on_signals\n"
        "with exit_on_signals():\n"
        f"    exec('raise {raised}', {{'Interrupted': Interrupted}})\n"
    )
    env = {**subprocess_env, "PYTHONPATH": os.pathsep.join([str(tmp_path), subprocess_env.get("PYTHONPATH", "")])}
    res = run([sys.executable, "-m", "interrupted_app"], env, timeout=60)
    one_line_error(res, rc, f"interrupted by {name}")


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("g++") is None, reason="the emulator compiles the firmware with g++")
@pytest.mark.parametrize("sig,rc", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_during_capture_ends_in_one_line(tmp_path, subprocess_env, sig, rc):
    out = tmp_path / "data"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.capture",
            f"out={out}",
            "emulate=true",
            "interactive=true",
            "depths=[0.4,0.5]",
            "steps=2",
        ],
        env=subprocess_env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_signals,
    )
    proc.stdin.write("\n")  # the first depth: confirmed; the second waits at the prompt
    proc.stdin.flush()
    deadline = time.time() + 120
    while not (out / "manifest.json").exists() and time.time() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)
    proc.send_signal(sig)
    # Give the app time to handle the signal before its input closes: communicate() closes it at once, and on a
    # busy machine the app could read that end of input first.  (Then close it: the emulator's cleanup needs it.)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)
    stdout, err = proc.communicate(timeout=60)
    one_line_error(
        subprocess.CompletedProcess(proc.args, proc.returncode, stdout, err), rc, f"interrupted by {sig.name}"
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert len(manifest["sweeps"][0]["frames"]) == 3  # every frame captured before the signal kept
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.slow
def test_sigterm_during_evaluation_ends_in_one_line(tmp_path, trained, subprocess_env):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.evaluate",
            f"checkpoint={trained}",
            "trials=200",
            "tracking.steps_per_disparity=100000",
            f"hydra.run.dir={tmp_path}",
        ],
        env=subprocess_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_signals,
    )
    time.sleep(8)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    one_line_error(subprocess.CompletedProcess(proc.args, proc.returncode, out, err), 143, "interrupted by SIGTERM")
    assert not (tmp_path / "metrics.json").exists()


# --- row: the rig on another port on resume ------------------------------------------------------------
def test_the_rig_may_move_to_another_port_or_camera_on_resume(compose):
    from motionparallax.runtime.resume import config_differences

    rig = ["task=parallax_rig", "data=serial", "train.num_envs=1"]
    old = compose([*rig, "data.url=socket://localhost:5000", "data.camera=0"])
    new = compose([*rig, "data.url=socket://localhost:5001", "data.camera=2", "data.camera_timeout=9"])
    assert config_differences(old, new) == []
    assert config_differences(old, compose([*rig, "data.url=socket://localhost:5000", "data.baudrate=9600"]))


# --- row: a config typo ------------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_mistyped_key_is_one_line_rc_2(tmp_path, subprocess_env):
    res = run([*TRAIN, "coder.kk=3", f"hydra.run.dir={tmp_path}"], subprocess_env)
    one_line_error(res, 2, "coder.kk=3: coder.kk is not a setting; did you mean coder.k=3?")


# --- row: a camera that stops delivering frames ------------------------------------------------------------
class StalledCapture:
    """A ``cv2.VideoCapture`` stand-in whose ``read()`` delivers ``frames`` frames, then blocks."""

    def __init__(self, frames: int = 1) -> None:
        self.frames, self.released = frames, False
        self.unblock = threading.Event()

    def isOpened(self):  # noqa: N802 - cv2's name
        return True

    def set(self, *a):
        return True

    def get(self, prop):
        return 0.0

    def read(self):
        if self.frames > 0:
            self.frames -= 1
            import numpy as np

            return True, np.zeros((4, 6, 3), np.uint8)
        self.unblock.wait()
        return False, None

    def release(self):
        self.released = True


def test_a_camera_that_stops_delivering_ends_in_a_rig_error(tmp_path):
    from motionparallax.sources.rig import RigError
    from motionparallax.sources.rig.camera import CameraError, RigCamera

    fake = StalledCapture(frames=1)
    cam = RigCamera(0, timeout=0.3, capture=fake)
    assert cam.grab().shape == (4, 6)
    t0 = time.perf_counter()
    with pytest.raises(RigError, match=r"camera '0': no frame within 0.3 s") as e:
        cam.grab()
    assert 0.25 < time.perf_counter() - t0 < 2.0 and isinstance(e.value, CameraError)
    with pytest.raises(CameraError, match="stalled earlier"):
        cam.grab()
    cam.close()
    assert not fake.released  # a read still blocked in the device: not released under it
    fake.unblock.set()


# --- the SIGKILL loop ----------------------------------------------------------------------------------
def _same_state(a: dict, b: dict) -> None:
    for part in ("coder",):
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), k
    for k in a["agent"]["loss"]:
        assert torch.equal(a["agent"]["loss"][k], b["agent"]["loss"][k]), k
    for k, v in a["optimizer"]["state"].items():
        for kk, t in v.items():
            assert (
                torch.equal(t, b["optimizer"]["state"][k][kk])
                if isinstance(t, torch.Tensor)
                else t == b["optimizer"]["state"][k][kk]
            )
    assert str(a["history"]) == str(b["history"])  # NaN-safe
    assert a["step"] == b["step"]


@pytest.mark.slow
def test_sigkills_resumed_with_auto_leave_no_temp_file_and_equal_an_uninterrupted_run(tmp_path, subprocess_env):
    """``MP_TEST_KILLS`` SIGKILLs (default 10; the closing note's run used 20), each resumed with
    ``train.resume=auto``: no temp file left, the final checkpoint equal to an uninterrupted run's."""
    import random

    want = int(os.environ.get("MP_TEST_KILLS", "10"))
    steps = 120 * want
    args = [f"train.steps={steps}", "train.log_every=25", "train.checkpoint_every=10", "seed=11", *SMALL]
    subprocess.run(
        [*TRAIN, *args, f"hydra.run.dir={tmp_path / 'full'}"],
        check=True,
        env=subprocess_env,
        capture_output=True,
        timeout=600,
    )
    runs = tmp_path / "killed"
    last = runs / "checkpoints" / "last.pt"
    rng = random.Random(1)
    kills, temps_seen, steps_at_kill = 0, 0, []
    for _ in range(3 * want):
        before = last.stat().st_ino if last.exists() else None
        proc = subprocess.Popen(
            [*TRAIN, *args, "train.resume=auto", f"hydra.run.dir={runs}"],
            env=subprocess_env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=default_signals,
        )
        if kills < want:
            # Once this attempt has written a checkpoint of its own, SIGKILL it at a random moment soon after
            # (mid-step, mid-write or between): no handler runs.
            deadline = time.time() + 120
            while (
                proc.poll() is None and time.time() < deadline and (not last.exists() or last.stat().st_ino == before)
            ):
                time.sleep(0.01)
            time.sleep(rng.uniform(0.0, 0.4))
            proc.kill()
            proc.communicate(timeout=60)
            if proc.returncode == -signal.SIGKILL:
                kills += 1
                temps_seen += len([p for p in runs.rglob("*.tmp")])
                steps_at_kill.append(load_checkpoint(runs)["step"])  # every checkpoint left behind loads
            elif proc.returncode == 0:
                break
        else:
            _, err = proc.communicate(timeout=600)
            assert proc.returncode == 0, err
            break
    assert kills >= want, (kills, steps_at_kill)
    assert steps_at_kill == sorted(steps_at_kill) and steps_at_kill[-1] < steps
    assert not list(runs.rglob("*.tmp")), list(runs.rglob("*.tmp"))  # the next start removed each one
    full, resumed = load_checkpoint(tmp_path / "full"), load_checkpoint(runs)
    _same_state(full, resumed)
    assert resumed["step"] == steps
    print(f"kills={kills} temp files seen after the kills={temps_seen} steps at the kills={steps_at_kill}")


def test_a_disk_or_memory_failure_in_the_middle_is_one_line():
    import errno

    from motionparallax.runtime.resources import resource_failure

    full = resource_failure(
        OSError(errno.ENOSPC, "No space left on device", "/r/checkpoints/last.pt"),
        120,
        "/r/checkpoints/step_00000080.pt",
    )
    assert str(full).startswith(
        "step 120: cannot write /r/checkpoints/last.pt (ENOSPC: No space left on device); "
        "training stopped and the last good checkpoint is /r/checkpoints/step_00000080.pt"
    )
    assert "EFBIG" in str(resource_failure(OSError(errno.EFBIG, "File too large"), 3, None))
    oom = resource_failure(
        RuntimeError(
            "[enforce fail at alloc_cpu.cpp:117] DefaultCPUAllocator: can't allocate "
            "memory: you tried to allocate 4000000000000 bytes.\nmore"
        ),
        None,
        None,
    )
    assert "out of memory" in str(oom) and "\n" not in str(oom) and "no checkpoint had been written yet" in str(oom)
    assert resource_failure(RuntimeError("shape mismatch"), 1, None) is None
