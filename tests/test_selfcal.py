"""Self-calibration: changes of the body (perturb=), resuming onto a changed body, the motion test and the
ground-truth-free recalibration run."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from motionparallax.apps.train import run_training
from motionparallax.depth.estimator import DepthEstimator
from motionparallax.depth.recalibration import motion_gains
from motionparallax.runtime.checkpoint import load_checkpoint
from motionparallax.sources.binocular import HeadGeometry
from motionparallax.sources.cue_conflict import cue_conflict_set
from motionparallax.sources.images import ImageError
from motionparallax.sources.perturb import Perturbation, PerturbationError
from motionparallax.sources.projection import Camera, SweepGeometry

SMALL = ["data.builtin_count=3", "data.builtin_size=200", "train.progress=false"]


def _compose(overrides):
    from hydra import compose, initialize_config_dir

    from motionparallax.runtime.cli import CONF_DIR

    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides)


def test_perturbations_change_the_world_not_the_names():
    cam = Camera.from_fov(640, 480, 60.0)
    lateral, forward = SweepGeometry(cam), SweepGeometry(cam, motion="forward")
    step = Perturbation("lateral_step", 0.07)
    assert step.sweep(lateral).baseline == 0.07 and step.sweep(forward).baseline == 0.10  # forward steps stay
    lens = Perturbation("focal", 0.8)
    assert lens.sweep(forward).camera.focal_px == pytest.approx(0.8 * cam.focal_px)
    head = HeadGeometry(cam)
    assert Perturbation("eye_baseline", 0.08).head(head).eye_baseline == 0.08
    assert step.head(head).lateral_step == 0.07 and step.head(head).forward_step == 0.10
    assert lens.head(head).disparity_px(1.0) == pytest.approx(0.8 * head.disparity_px(1.0))
    assert Perturbation().head(head) == head and not Perturbation().active

    rng = np.random.default_rng(0)
    img = rng.random((60, 80)).astype(np.float32)
    blurred = Perturbation("blur", 2.0).right_eye(img)
    assert blurred.shape == img.shape and blurred.std() < 0.5 * img.std()
    low = Perturbation("misalign", 1.0).right_eye(img)
    np.testing.assert_allclose(low[11:50], img[10:49], atol=1e-5)  # the content one row lower
    assert Perturbation("lateral_step", 0.07).right_eye(img) is img

    for name, value in (("focal", -1.0), ("blur", 0.0), ("lateral_step", None), ("squint", 1.0)):
        with pytest.raises(PerturbationError, match="perturb"):
            Perturbation(name, value)


def test_bad_perturbation_is_one_line(subprocess_env, tmp_path):
    cmd = [sys.executable, "-m", "motionparallax.apps.train", "perturb=focal", "perturb.value=-2"]
    r = subprocess.run([*cmd, f"hydra.run.dir={tmp_path}"], capture_output=True, text=True, env=subprocess_env,
                       timeout=120)  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "perturb.value=-2.0: perturb=focal needs the factor on the focal length" in r.stderr.strip().splitlines()[-1]


def test_right_eye_defect_reaches_the_right_views_only():
    from motionparallax import accel
    from motionparallax.envs.vergence import encode_views, feature_count
    from motionparallax.runtime.factory import build_agent, build_coder, build_env, build_retina

    cfg = _compose([*SMALL, "perturb=misalign", "perturb.value=1", "coder=mp"])
    retina = build_retina(cfg.coder)
    coder = build_coder(cfg.coder, retina, torch.Generator().manual_seed(0))
    env = build_env(cfg, retina, coder, batch=3, seed=0, learn_coder=False)
    agent = build_agent(cfg.agent, feature_count(coder, cfg.task.combine), "cpu", torch.Generator().manual_seed(0))
    accel.select_step(cfg, env, agent)  # the training path: whatever implementation it picks must see the defect
    assert env.right_offset == 3 and env.stimuli == 3 and len(env.bank) == 6
    env.override_disparity = torch.zeros(3)
    env.reset()
    assert int(env._index.max()) < 3  # stimuli are drawn from the left eye's images only
    body = Perturbation("misalign", 1.0)
    s = env.bank.view
    for i in range(3):
        k, x, y = int(env._index[i]), int(env._x0[i]), int(env._y0[i])
        left = env.bank.images[k, y : y + s, x : x + s]
        right = torch.from_numpy(body.right_eye(env.bank.images[k].numpy()))[y : y + s, x : x + s]
        assert torch.equal(env.bank.images[k + 3, y : y + s, x : x + s], right) and not torch.equal(left, right)
    # what the eyes were shown on the training path (the native one-call step where it runs): the left crop of
    # the image, the right of its copy — the pooled activity and errors of exactly those views
    seen = env.observe_arrays(learn=False)
    idx, x0, y0 = env._index, env._x0, env._y0
    views = retina.crop(env.bank.images, torch.cat([idx, idx + 3]), torch.cat([x0, x0]).float(), torch.cat([y0, y0]))
    pooled, errors = encode_views(retina, coder, cfg.task.combine, views.contiguous(), None)
    torch.testing.assert_close(seen["pooled_activity"], pooled, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(seen["reconstruction_error"], errors, atol=1e-5, rtol=1e-4)
    same = retina.crop(env.bank.images, torch.cat([idx, idx]), torch.cat([x0, x0]).float(), torch.cat([y0, y0]))
    _, errors_same = encode_views(retina, coder, cfg.task.combine, same.contiguous(), None)
    assert (errors - errors_same).abs().max() > 1e-3  # the copy's views differ from the left eye's image's


def test_resume_onto_a_changed_body(tmp_path):
    first = tmp_path / "before"
    run_training(_compose([*SMALL, "train.steps=20", "train.log_every=10"]), first)
    after = tmp_path / "after"
    cfg = _compose([*SMALL, "train.steps=40", "train.log_every=10", f"train.resume={first}", "perturb=blur"])
    summary = run_training(cfg, after)
    assert summary["steps"] == 40 and summary["body_changes"] == [
        {"step": 20, "before": {"name": "none", "value": None}, "after": {"name": "blur", "value": 2.0}}
    ]
    ck = load_checkpoint(after / "checkpoints" / "last.pt")
    assert ck["step"] == 40 and "perturb" in ck["config"] and ck["body_changes"][0]["after"]["name"] == "blur"
    # A change of anything else is still refused, and the changed run resumes bit for bit as any run.
    from motionparallax.runtime.schema import ConfigError

    (first / ".hydra").mkdir()
    (first / ".hydra" / "overrides.yaml").write_text("- train.steps=20\n- data.builtin_count=3\n")
    with pytest.raises(ConfigError, match="agent.alpha.*made with: train.steps=20 data.builtin_count=3 — repeat"):
        run_training(_compose([*SMALL, "train.steps=40", f"train.resume={first}", "agent.alpha=0.5"]), tmp_path / "x")
    again = _compose([*SMALL, "train.steps=50", "train.log_every=10", f"train.resume={after}", "perturb=blur"])
    assert run_training(again, tmp_path / "again")["resumed_from"]["step"] == 40


def test_motion_gain_tells_a_scaled_cue():
    rng = np.random.default_rng(0)
    z = torch.from_numpy(rng.uniform(1.4, 2.0, 50))
    noise = lambda: torch.from_numpy(rng.normal(0, 0.01, 50))  # noqa: E731
    one = torch.ones(50)
    start = {"good": (z + noise(), one), "scaled": (1.25 * z + noise(), one), "blind": (z, torch.zeros(50))}
    end = {"good": (z - 0.4 + noise(), one), "scaled": (1.25 * (z - 0.4) + noise(), one), "blind": (z - 0.4, one)}
    # a stale head that saturates at 2 m: the far half barely moves, the near half too much — overall about 1
    saturated = lambda d: torch.where(d <= 1.6, 1.25 * d, 2.0 + 0.5 * (d - 1.6))  # noqa: E731
    start["saturated"], end["saturated"] = (saturated(z), one), (saturated(z - 0.4), one)
    cues = ["good", "scaled", "blind", "saturated"]
    gains, looks = motion_gains(start, end, cues, 0.4)
    assert gains["good"] == pytest.approx(1.0, abs=0.05) and gains["scaled"] == pytest.approx(1.25, abs=0.05)
    assert np.isnan(gains["blind"]) and looks == {"good": 50, "scaled": 50, "blind": 0, "saturated": 50}
    overall = float(((saturated(z) - saturated(z - 0.4)) / 0.4).median())
    assert abs(overall - 1.0) < 0.1 < abs(gains["saturated"] - 1.0)  # the halves tell what the whole hides


@pytest.fixture(scope="module")
def integrated_run(tmp_path_factory):
    runs = {}
    for name, over in {
        "stereo": ["train.steps=20", "train.log_every=10"],
        "parallax": ["task=parallax", "train.steps=40", "train.log_every=20", "task.depth.calibration_sweeps=2"],
    }.items():
        runs[name] = tmp_path_factory.mktemp(name)
        run_training(_compose([*over, *SMALL]), runs[name])
    out = tmp_path_factory.mktemp("integrated")
    cues = [f"task.cues.stereo={runs['stereo']}", f"task.cues.parallax={runs['parallax']}"]
    small = ["task.calibration.per_class=3", "task.calibration.classes=[photo]", "task.calibration.stereo_per_depth=2"]
    run_training(_compose(["task=integrated", *cues, *small, *SMALL]), out)
    return out


def _blind_looks(monkeypatch):
    """Every look a self-calibration makes from now on carries NaN for its depths; returns the real ``make_looks``."""
    from motionparallax.apps import selfcal

    real = selfcal.make_looks

    def blind(*args, **kwargs):
        looks = real(*args, **kwargs)
        return replace(looks, depth_m=np.full_like(looks.depth_m, np.nan))

    monkeypatch.setattr(selfcal, "make_looks", blind)
    return real


SELFCAL = ["train.steps=10", "selfcal.every=10", "selfcal.scenes=10", "selfcal.eval_scenes=4", *SMALL]


def test_recovery_metrics_report_the_readings_each_cue_accepts():
    """Beside every look's error, ``accepted`` gives each cue's share of the looks it does not reject and its
    fixation error and depth MAE over those alone (a rejected reading is not a depth the cue vouches for)."""
    from types import SimpleNamespace

    from motionparallax.apps.selfcal import recovery_metrics

    truth = np.array([1.0, 1.5, 1.5, 2.0])
    depth = torch.tensor([1.0, 2.5, 1.4, 2.0])  # errors 0, 1.0, 0.1, 0
    conf = torch.tensor([0.9, 0.0, 0.5, float("nan")])  # the second rejected, the last read by no one: rejected
    target = torch.tensor([600.0 / z for z in truth])
    vergence = target + torch.tensor([0.1, 3.0, -0.3, 0.0])
    readings = {"stereo": (depth, conf), "stereo_vergence": (vergence, conf)}
    est = SimpleNamespace(
        cues=["stereo"],
        world=SimpleNamespace(disparity_px=lambda z: 600.0 / z),
        fuse=lambda r: SimpleNamespace(depth_m=r["stereo"][0]),
    )
    looks = SimpleNamespace(read=lambda est: readings, depth_m=truth)
    out = recovery_metrics(est, looks)
    assert out["depth_mae_m"]["stereo"] == pytest.approx(1.1 / 4)
    assert out["fixation_px"]["stereo"] == pytest.approx(3.4 / 4, rel=1e-6)
    acc = out["accepted"]["stereo"]
    assert acc["fraction"] == 0.5
    assert acc["depth_mae_m"] == pytest.approx(0.05) and acc["fixation_px"] == pytest.approx(0.2, rel=1e-5)

    # a sweep cue: its fixation error is each look's mean over its pairs (the last step of each pair's trace)
    geom = SimpleNamespace(target=lambda d, t: 50.0 / d + t)
    trace = torch.zeros(4, 2, 3)
    trace[..., -1] = torch.tensor([[50.0 / z + t for t in range(2)] for z in truth])  # on target ...
    trace[1, :, -1] += torch.tensor([4.0, 6.0])  # ... but the rejected second look, 5 px off
    trace[2, 1, -1] += 1.0  # and the third look's second pair, 1 px
    readings.update({"parallax": (depth, conf), "parallax_reading": SimpleNamespace(trace=trace)})
    est.cues = ["stereo", "parallax"]
    est.body = SimpleNamespace(sweep=lambda g: g)
    est.sweeps = {"parallax": SimpleNamespace(geometry=geom)}
    out = recovery_metrics(est, looks)
    assert out["fixation_px"]["parallax"] == pytest.approx(11.0 / 8, rel=1e-6)  # over every look's pairs
    acc = out["accepted"]["parallax"]
    # the first and third looks are accepted: errors 0 and 0.5
    assert acc["fraction"] == 0.5 and acc["fixation_px"] == pytest.approx(0.25, rel=1e-6)

    # the stale heads' fusion: a sweep's reading outside the range its stale head calibrated is that head's rejection
    from motionparallax.depth.fusion import CueFusion
    from motionparallax.depth.head import InverseDepthHead
    from motionparallax.depth.integration import IntegratedEstimator

    est.table = lambda r: IntegratedEstimator.table(est, r)
    readings["parallax_reading"].shift = torch.tensor([50.0, 33.0, 34.0, 25.0])  # read after a shorter step
    readings["parallax"] = (depth, torch.tensor([0.9, 0.8, 0.7, 0.9]))
    readings["stereo"] = (torch.full((4,), 1.5), torch.full((4,), 0.9))

    def reads(z):  # a stale head that reads z metres whatever the eye
        head = InverseDepthHead()
        head.intercept.fill_(1.0 / z)
        return head

    stale = {"stereo": reads(1.5), "parallax": reads(1.25), "fusion": CueFusion(["stereo", "parallax"])}
    gated = recovery_metrics(est, looks, {**stale, "ranges": {"parallax": (40.0, 60.0)}})["depth_mae_m"]
    # look 0 in range: both, equally confident (1.375 m); looks 1–3 outside (±4 px): stereo's 1.5 m alone
    assert gated["fused_stale"] == pytest.approx((0.375 + 0.0 + 0.0 + 0.5) / 4, rel=1e-5)
    ungated = recovery_metrics(est, looks, stale)["depth_mae_m"]  # today's confidences: 1.25 m blended in
    assert ungated["fused_stale"] > gated["fused_stale"] + 0.05
    assert gated["parallax_stale"] == ungated["parallax_stale"] == pytest.approx(0.375, rel=1e-6)  # its own depths

    conf[:] = 0.0  # every reading rejected: no accepted looks
    readings["parallax"] = (depth, conf)
    none = recovery_metrics(est, looks)["accepted"]["parallax"]
    assert none["fraction"] == 0.0 and np.isnan(none["fixation_px"]) and np.isnan(none["depth_mae_m"])


@pytest.mark.slow
def test_selfcal_run_reads_no_ground_truth(integrated_run, tmp_path, monkeypatch):
    from motionparallax.apps.integrate import load_integrated
    from motionparallax.depth import recalibration

    # Cues this small (20–40 training steps) read depth too poorly for the motion test to decide anything; the
    # decision is tested above, so here it is fixed — stereo fails, parallax teaches — and the rest runs for real.
    real_gains = recalibration.motion_gains

    def fixed_gains(start, end, cues, travel):
        gains, looks = real_gains(start, end, cues, travel)
        return {c: 0.7 if c == "stereo" else 1.0 for c in gains}, looks

    monkeypatch.setattr(recalibration, "motion_gains", fixed_gains)
    # and the parallax teacher is confident on 3 of its 20 looks (a reference only there): enough to refit on here
    monkeypatch.setattr(recalibration, "MIN_LOOKS", 2)
    over = [f"train.resume={integrated_run}", "perturb=eye_baseline", "perturb.value=0.08", *SELFCAL]
    out = tmp_path / "sc"
    summary = run_training(_compose(over), out)
    assert summary["selfcal"] and summary["steps_after_change"] == 10
    assert summary["body_change"]["after"] == {"name": "eye_baseline", "value": 0.08}
    rec = json.loads((out / "recovery.json").read_text())
    assert [r["step"] for r in rec["rows"]] == [0, 10]
    refits = [c for r in rec["rows"][1:] for c in r["round"]["refit"]]
    assert refits == ["stereo"] and rec["rows"][1]["round"]["valid"] == ["parallax"]
    assert set(rec["rows"][-1]["round"]["gains"]) == {"stereo", "parallax"}
    assert (out / "recovery.png").stat().st_size > 1000
    for cue in ("stereo", "parallax"):  # each cue's own training went on, 10 steps past its end
        ck = load_checkpoint(out / "cues" / cue / "checkpoints" / "last.pt")
        assert ck["body_changes"][0]["after"]["name"] == "eye_baseline"
        assert ck["step"] == load_checkpoint(out / "cues" / cue / "before_change.pt")["step"] + 10
    # and no cue's head was fitted on known depths on the way: the parallax checkpoint keeps the one it had
    old = load_checkpoint(out / "cues" / "parallax" / "before_change.pt")["depth_head"]
    new = load_checkpoint(out / "cues" / "parallax" / "checkpoints" / "last.pt")["depth_head"]
    assert all(torch.equal(old[k], new[k]) for k in old)
    cfg, est = load_integrated(out)
    assert est.body == Perturbation("eye_baseline", 0.08) and est.world.eye_baseline == 0.08
    assert est.head.eye_baseline == 0.065  # what the agent was built for; the world is what changed

    # Every depth the run could read replaced by NaN: the same heads, fusion and eyes; only the report is lost.
    _blind_looks(monkeypatch)
    out2 = tmp_path / "sc_blind"
    summary2 = run_training(_compose(over), out2)
    assert np.isnan(summary2["final"]["depth_mae_m"]["fused"])
    for cue in ("stereo", "parallax"):
        acc = summary["final"]["accepted"][cue]
        assert 0.0 <= acc["fraction"] <= 1.0 and (acc["fraction"] > 0) == np.isfinite(acc["depth_mae_m"])
    a = torch.load(out / "integrated.pt", weights_only=True)
    b = torch.load(out2 / "integrated.pt", weights_only=True)
    orig = torch.load(integrated_run / "integrated.pt", weights_only=True)
    heads = {"stereo": (a["stereo_head"], orig["stereo_head"])}
    heads["parallax"] = (a["sweep_heads"]["parallax"], orig["sweep_heads"]["parallax"])
    for c in set(refits):  # a refitted head is another head than the run started with
        new, old = heads[c]
        assert not all(torch.allclose(new[k].double(), old[k].double()) for k in new), c
    assert a["starts"] == b["starts"]
    for key in ("stereo_head", "fusion"):
        assert all(torch.allclose(a[key][k], b[key][k], rtol=0, atol=0, equal_nan=True) for k in a[key]), key
    for k, v in a["sweep_heads"]["parallax"].items():
        assert torch.equal(v, b["sweep_heads"]["parallax"][k])


def test_selfcal_refuses_no_change(integrated_run, tmp_path):
    from motionparallax.runtime.schema import ConfigError

    # A cue trained on a changed body is composed on that body, or refused in one line.
    blurred = tmp_path / "blurred"
    run_training(_compose([*SMALL, "train.steps=10", "train.log_every=10", "perturb=blur"]), blurred)
    ck = torch.load(integrated_run / "integrated.pt", weights_only=True)
    parallax = tmp_path / "parallax.pt"
    torch.save(ck["cues"]["parallax"], parallax)
    compose = ["task=integrated", f"task.cues.stereo={blurred}", f"task.cues.parallax={parallax}", *SMALL]
    with pytest.raises(ConfigError, match="trained with perturb=blur=2 .* compose on the cue's body, perturb=blur"):
        run_training(_compose(compose), tmp_path / "i")

    with pytest.raises(ConfigError, match="name the change"):
        run_training(_compose([f"train.resume={integrated_run}", *SELFCAL]), tmp_path / "x")
    with pytest.raises(ConfigError, match="selfcal.every=0"):
        over = [f"train.resume={integrated_run}", "perturb=blur", *SELFCAL, "selfcal.every=0"]
        run_training(_compose(over), tmp_path / "y")


def test_a_student_read_through_the_inverse_head_is_refitted_by_least_squares():
    """The parallax cue read through ``1/Z = a·q + b`` (the integrated task's default) after the step shrank
    10 → 7 cm: its motion gain leaves 1, it becomes a student, and its head is refitted in its own form on the
    stereo teacher's depths — the new line, the readings then read the depths."""
    from types import SimpleNamespace

    from motionparallax.depth.fusion import CueFusion
    from motionparallax.depth.head import InverseDepthHead, fit_inverse_head
    from motionparallax.depth.integration import IntegratedEstimator
    from motionparallax.depth.recalibration import Recalibrator

    fb_old, fb_new, f_b = 554.0 * 0.10, 554.0 * 0.07, 554.0 * 0.065  # f·b of the old and new step, of the eyes
    head = InverseDepthHead()
    z0 = torch.arange(1.0, 2.01, 0.1, dtype=torch.float64)
    fit_inverse_head(head, fb_old / z0, z0)  # fitted for the 10 cm step
    est = SimpleNamespace(cues=("stereo", "parallax"), fusion=CueFusion(["stereo", "parallax"]))
    est.table = lambda readings: IntegratedEstimator.table(est, readings)
    est.stereo = SimpleNamespace(start=f_b / 1.25)
    task = SimpleNamespace(depth_min=1.0, depth_max=2.0, frames=5)

    class Sweep:  # what the round uses of a DepthEstimator: its head, settings, geometry and frames
        def __init__(self, pairs="all"):
            self.head, self.cfg, self.refit_q_range = head, SimpleNamespace(task=task), None
            self.settings = {"start_shift": fb_new / 1.25, "max_shift": 80.0, "pairs": pairs}
            self.geometry = SweepGeometry(Camera(640, 480, 554.0), frames=5, baseline=0.10)

        frames = property(lambda self: self.geometry.frames)
        set_frames = DepthEstimator.set_frames

    est.sweeps = {"parallax": Sweep()}
    g = torch.Generator().manual_seed(0)
    z = 1.2 + 0.8 * torch.rand(40, generator=g, dtype=torch.float64)  # the scenes, seen from both ends of the travel
    travel = 0.3

    def look(depth):
        q = fb_new / depth + 0.02 * torch.randn(depth.numel(), generator=g, dtype=torch.float64)
        ones = torch.ones_like(depth)
        return {
            "stereo": (depth + 0.002 * torch.randn(depth.numel(), generator=g, dtype=torch.float64), 0.9 * ones),
            "stereo_vergence": (f_b / depth, 0.9 * ones),
            "parallax": (head(q.unsqueeze(-1)).squeeze(-1), 0.8 * ones),
            "parallax_reading": SimpleNamespace(shift=q),
        }

    recal = Recalibrator(est, travel)
    report = recal.round(lambda: (look(z), look(z - travel)))
    assert report.refit == ["parallax"] and report.valid == ["stereo"]
    assert isinstance(est.sweeps["parallax"].head, InverseDepthHead)
    assert float(head.slope) == pytest.approx(1 / fb_new, rel=0.01)  # refitted in place, for the 7 cm step
    zs = torch.linspace(1.0, 2.0, 11, dtype=torch.float64)
    assert float((head((fb_new / zs).unsqueeze(-1)).squeeze(-1) - zs).abs().max()) < 0.01
    # and its confidence now trusts the shifts the 7 cm step makes at the training depths, 19.4–38.8 px, not the
    # 27.7–55.4 px of the 10 cm step the agent was built for
    lo, hi = est.sweeps["parallax"].refit_q_range
    assert report.q_ranges["parallax"] == (lo, hi)
    assert lo == pytest.approx(fb_new / 2.0, abs=0.2) and hi == pytest.approx(fb_new / 1.0, abs=0.2)
    # and the sweep is lengthened to see as much parallax as before: 4 pairs × 27.7/19.4 px = 5.7 → 6 pairs
    assert report.frames == {"parallax": 7} and est.sweeps["parallax"].frames == 7
    assert est.sweeps["parallax"].settings["geometry"].frames == 7

    fit_inverse_head(head, fb_old / z0, z0)  # the same round without lengthening leaves the sweep as it was
    est.sweeps = {"parallax": Sweep()}
    report = Recalibrator(est, travel, lengthen=False).round(lambda: (look(z), look(z - travel)))
    assert report.refit == ["parallax"] and report.frames == {} and est.sweeps["parallax"].frames == 5
    fit_inverse_head(head, fb_old / z0, z0)  # nor where the sweep reads its first pair only (pairs=one)
    est.sweeps = {"parallax": Sweep(pairs="one")}
    report = Recalibrator(est, travel).round(lambda: (look(z), look(z - travel)))
    assert report.refit == ["parallax"] and report.frames == {} and est.sweeps["parallax"].frames == 5


def test_sweep_pairs_keep_the_image_motion():
    from motionparallax.depth.recalibration import MAX_LENGTHEN, sweep_pairs

    old = (27.7, 55.4)  # a 10 cm step at 1–2 m
    assert sweep_pairs(4, old, (19.4, 38.8)) == 6  # 7 cm: 4 × 1/0.7 = 5.7
    assert sweep_pairs(4, old, (22.2, 44.3)) == 5  # a lens 0.8 times as long: 4 × 1.25
    assert sweep_pairs(4, old, (27.0, 54.0)) == 4  # about the same step
    assert sweep_pairs(4, old, (36.0, 72.0)) == 4  # a longer step: never fewer pairs than trained
    assert sweep_pairs(4, old, (5.0, 10.0)) == int(MAX_LENGTHEN * 4)  # a step 5× shorter: at most twice as long
    assert sweep_pairs(4, old, (10.0, 10.0)) == 4  # a head that reads no span: left alone


def test_a_refitted_sweeps_confidence_gates_on_the_readings_its_head_calibrates(integrated_run, tmp_path):
    """The range gate of a sweep's confidence follows :attr:`DepthEstimator.refit_q_range` where it is set (the
    readings a self-calibration's refitted head maps into the training depths), and the integrated run keeps it."""
    from motionparallax.apps.integrate import integrated_checkpoint, load_integrated, reload_cue
    from motionparallax.depth.sweep_confidence import q_range

    cfg, est = load_integrated(integrated_run)
    sweep = est.sweeps["parallax"]
    assert sweep.refit_q_range is None and sweep.calibrated_range == q_range(sweep.cfg.task, sweep.geometry)
    cam = sweep.geometry.camera
    q_true, k = 30, sweep.frames
    texture = np.random.default_rng(0).integers(0, 256, (cam.height, cam.width + k * q_true)).astype(np.uint8)
    frames = [texture[:, (k - 1 - t) * q_true : (k - 1 - t) * q_true + cam.width] for t in range(k)]
    free = sweep.estimate_detail(frames)
    around = (free.shift_px - 1.0, free.shift_px + 1.0)
    top = sweep.settings["max_shift"]  # a head calibrated for other readings (10 px off, the gate's margin 4):
    other = (0.0, free.shift_px - 10.0) if free.shift_px > top / 2 else (free.shift_px + 10.0, top)
    sweep.refit_q_range = other
    gated = sweep.estimate_detail(frames)
    assert gated.shift_px == free.shift_px and gated.evidence["in_range"] == 0.0 and gated.confidence == 0.0
    sweep.refit_q_range = around
    kept = sweep.estimate_detail(frames)
    assert kept.shift_px == free.shift_px and kept.evidence["in_range"] == 1.0

    # a depth map gates the same way: no point's reading lies within 0–1 px (+4), so every one is 0, not a bound
    sweep.refit_q_range = (0.0, 1.0)
    dmap = sweep.depth_map(frames, step=32, threshold=1e-6)
    read = np.isfinite(dmap.point_confidence)
    assert read.any() and (dmap.point_confidence[read] == 0.0).all() and not dmap.point_bounded.any()
    assert np.isnan(dmap.depth_m).all()
    sweep.refit_q_range = around

    ck = torch.load(integrated_run / "integrated.pt", weights_only=True)
    payload = integrated_checkpoint(est, ck["cues"], cfg)
    torch.save(payload, tmp_path / "integrated.pt")
    _, again = load_integrated(tmp_path)
    assert again.sweeps["parallax"].refit_q_range == around
    reload_cue(again, "parallax", ck["cues"]["parallax"])  # a continued cue keeps the range its head calibrates
    assert again.sweeps["parallax"].refit_q_range == around


def test_a_lengthened_sweep_is_rendered_read_and_kept(integrated_run, tmp_path):
    """A sideways sweep lengthened by a self-calibration: the head renders that many frames sideways (the forward
    sweep keeps its own), the cue reads them as one sweep of more pairs, and ``integrated.pt`` keeps the length
    through a reload and a continued cue."""
    from motionparallax.apps.integrate import integrated_checkpoint, load_integrated, reload_cue
    from motionparallax.depth.integration import read_cases

    cfg, est = load_integrated(integrated_run)
    sweep = est.sweeps["parallax"]
    k = sweep.frames
    assert est.world.sweep_frames == k and est.world.lateral_frames is None
    backgrounds = [np.random.default_rng(1).integers(0, 256, (240, 320)).astype(np.uint8)]
    cases = cue_conflict_set(
        backgrounds, per_class=3, depth_range=(1.2, 1.8), object_size=est.head.object_size, seed=0, classes=["photo"]
    )
    before = read_cases(est, cases, backgrounds, [0, 0, 0])["parallax_reading"]
    sweep.set_frames(k + 2)
    assert est.world.sweep_frames == k + 2 and est.world.frames == k
    views = est.render(est.world.scene(backgrounds[0], backgrounds[0], 1.5))
    assert views.lateral.shape[0] == k + 2 and views.forward.shape[0] == k
    after = read_cases(est, cases, backgrounds, [0, 0, 0])["parallax_reading"]
    assert before.pair_shift.shape[1] == k - 1 and after.pair_shift.shape[1] == k + 1
    assert torch.isfinite(after.shift).all()
    step = est.world.lateral_step  # the board stands before the middle of the longer sweep
    assert est.world.object_x == pytest.approx((k + 1) * step / 2)
    assert est.head.object_x == pytest.approx((k - 1) * step / 2)
    with pytest.raises(ImageError, match=f"give exactly {k + 2}"):
        sweep.estimate_detail([views.lateral[0]] * k)

    ck = torch.load(integrated_run / "integrated.pt", weights_only=True)
    torch.save(integrated_checkpoint(est, ck["cues"], cfg), tmp_path / "integrated.pt")
    _, again = load_integrated(tmp_path)
    assert again.sweeps["parallax"].frames == k + 2 and again.world.sweep_frames == k + 2
    reload_cue(again, "parallax", ck["cues"]["parallax"])
    assert again.sweeps["parallax"].frames == k + 2
    _, plain = load_integrated(integrated_run)  # a run saved without a length reads the task's
    assert plain.sweeps["parallax"].frames == k


def test_the_reference_is_the_teachers_alone():
    """Where the only teacher rejects its reading, a look has no reference: the students' readings (stale after the
    change) never stand in for it, whatever the fusion's variances say; where it reads, the reference is its depth."""
    from types import SimpleNamespace

    from motionparallax.depth.fusion import CueFusion
    from motionparallax.depth.integration import IntegratedEstimator
    from motionparallax.depth.recalibration import reference_depth

    est = SimpleNamespace(cues=("stereo", "parallax", "looming"), fusion=CueFusion(["stereo", "parallax", "looming"]))
    est.table = lambda readings: IntegratedEstimator.table(est, readings)
    readings = {
        "stereo": (torch.tensor([1.9, 1.9, 1.9]), torch.tensor([0.5, 0.0, 0.0])),
        "parallax": (torch.tensor([1.8, 1.8, float("nan")]), torch.tensor([0.9, 0.0, 0.0])),
        "looming": (torch.tensor([1.2, 1.3, 1.4]), torch.tensor([0.4, 0.0, 0.0])),
    }
    # a fusion that would trust the students' rejected readings most (σ′ 5 cm against the teacher's 1.6 m)
    est.fusion.rejected_log_var.copy_(torch.tensor([[-6.0, 0, 0, 0], [-6.0, 0, 0, 0], [1.0, 0, 0, 0]]))
    ref = reference_depth(est, readings, ["looming"])
    assert ref[0] == pytest.approx(1.2) and torch.isnan(ref[1:]).all()  # the teacher rejects on looks 1 and 2
    both = reference_depth(est, readings, ["looming", "parallax"])
    assert 1.2 < float(both[0]) < 1.8 and torch.isnan(both[1:]).all()


def test_a_refitted_student_gets_a_model_of_its_rejected_readings_anew():
    from motionparallax.depth.fusion import CueFusion
    from motionparallax.depth.recalibration import refit_variance

    fusion = CueFusion(["stereo", "looming"])
    fusion.rejected_log_var.fill_(-3.0)  # the old body's models
    g = torch.Generator().manual_seed(0)
    d = 1 + torch.rand(400, generator=g, dtype=torch.float64)
    k = torch.where(torch.arange(400) < 100, 0.0, 0.5).double()  # 100 rejected looks
    residual = torch.where(k > 0, 0.01, 0.2) * torch.randn(400, generator=g, dtype=torch.float64)
    refit_variance(fusion, "stereo", residual, d, k)
    sig = float(torch.exp(0.5 * fusion.log_variance(torch.tensor([[1.5, 1.5]]), torch.zeros(1, 2))[0, 0]))
    assert sig == pytest.approx(0.2, rel=0.25) and (fusion.rejected_log_var[1] == -3.0).all()  # looming untouched
    refit_variance(fusion, "stereo", residual[80:], d[80:], k[80:])  # 20 rejected looks: too few for a model
    assert torch.isnan(fusion.rejected_log_var[0]).all()


def test_match_eyes_finds_the_blur_of_one_eye():
    """The eyes' detail compared on the same scenes a few px apart: one eye blurred by σ is found, with its σ, and
    the sharper eye named; eyes that differ by a shift alone (sideways or down) match."""
    from motionparallax.depth.recalibration import MATCH_BELOW, detail, match_eyes
    from motionparallax.sources.perturb import gaussian_blur

    rng = np.random.default_rng(0)
    scenes = gaussian_blur(rng.random((6, 120, 200)).astype(np.float32), 1.0)  # textures with fine structure
    lefts, rights = scenes[:, :, 4:164], scenes[:, :, :160]  # 4 px of disparity
    same = match_eyes(lefts, rights)
    assert same.eye is None and same.ratio > 0.95 and same.sigma == 0.0
    down = match_eyes(lefts, Perturbation("misalign", 1.0).right_eye(rights))
    assert down.eye is None and down.ratio > MATCH_BELOW
    for sigma in (1.0, 2.0):
        m = match_eyes(lefts, gaussian_blur(rights, sigma))
        assert m.eye == "left" and m.ratio < MATCH_BELOW
        assert m.sigma == pytest.approx(sigma, abs=0.15)  # the blur that leaves it as much detail
        assert detail(gaussian_blur(lefts, m.sigma)) == pytest.approx(detail(gaussian_blur(rights, sigma)), rel=1e-4)
    other = match_eyes(gaussian_blur(lefts, 2.0), rights)
    assert other.eye == "right" and other.sigma == pytest.approx(2.0, abs=0.15)


def test_selfcal_matches_a_blurred_eye(integrated_run, tmp_path, monkeypatch):
    """After ``perturb=blur``, the rounds find the right eye blurred by ~2 px and blur the left to match it for the
    stereo cue, the same with every depth replaced by NaN; ``integrated.pt`` keeps the match, and the stereo cue
    reads a pair as it reads the matched pair.  ``selfcal.match_eyes=false`` leaves the eyes alone."""
    from motionparallax.apps import selfcal
    from motionparallax.apps.integrate import load_integrated
    from motionparallax.sources.perturb import gaussian_blur

    over = [f"train.resume={integrated_run}", "perturb=blur", "perturb.value=2", *SELFCAL]
    out = tmp_path / "blur"
    run_training(_compose(over), out)
    match = json.loads((out / "recovery.json").read_text())["rows"][1]["round"]["eye_match"]
    assert match["eye"] == "left" and match["sigma"] == pytest.approx(2.0, abs=0.2) and match["ratio"] < 0.5
    real = _blind_looks(monkeypatch)
    run_training(_compose(over), tmp_path / "blind")
    blind = torch.load(tmp_path / "blind" / "integrated.pt", weights_only=True)["eye_match"]
    assert blind == torch.load(out / "integrated.pt", weights_only=True)["eye_match"] == ["left", match["sigma"]]
    monkeypatch.setattr(selfcal, "make_looks", real)
    _, est = load_integrated(out)
    assert est.stereo.match == ("left", pytest.approx(match["sigma"]))
    rng = np.random.default_rng(1)
    cam = est.head.camera
    lefts, rights = rng.random((2, 2, cam.height, cam.width)).astype(np.float32)
    v, c = est.stereo.read(lefts, rights)
    est.stereo.match = None
    v0, c0 = est.stereo.read(gaussian_blur(lefts, match["sigma"]), rights)
    assert torch.equal(v, v0) and torch.equal(c, c0)

    run_training(_compose([*over, "selfcal.match_eyes=false"]), tmp_path / "plain")
    plain = json.loads((tmp_path / "plain" / "recovery.json").read_text())["rows"][1]["round"]
    assert plain["eye_match"] is None
    _, est = load_integrated(tmp_path / "plain")
    assert est.stereo.match is None
