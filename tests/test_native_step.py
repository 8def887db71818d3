"""The native training step (csrc/step.cpp, motionparallax/accel/operators.py, accel/step.py) against the Python
modules it stands in for: retina → coder → learning step, the policy's draw, the NAC recurrences, the feature
statistics, and one whole vergence step."""

import numpy as np
import pytest
import torch

from motionparallax import accel
from motionparallax.accel import operators as ops
from motionparallax.accel.fused import FusedStep
from motionparallax.accel.modules import NativeFeatureScaler, NativeNaturalActorCriticLoss, crop_views
from motionparallax.accel.step import NativeStep
from motionparallax.agent import features
from motionparallax.agent.nac import NaturalActorCriticLoss
from motionparallax.agent.policy import make_agent
from motionparallax.coding.coder import MultiScaleCoder
from motionparallax.coding.retina import Retina
from motionparallax.sources.image_bank import ImageBank

pytestmark = pytest.mark.skipif(not ops.load(), reason=f"native step unavailable: {ops.unavailable_reason()}")


def _models(seed=0):
    """The reference retina and two coders from the same atoms: the reference, and one the operators step."""
    retina = Retina()
    gen = torch.Generator().manual_seed(seed)
    torch_coder = MultiScaleCoder(list(retina.scales), generator=gen)
    native_coder = MultiScaleCoder(list(retina.scales))
    native_coder.load_state_dict(torch_coder.state_dict())
    return retina, torch_coder, native_coder


def _views(b, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(2 * b, 128, 128, generator=g)


@pytest.mark.parametrize("combine", ["concat", "sum"])
@pytest.mark.parametrize("b", [1, 3, 30])  # 30 eyes: batched pyramids, correlations in two chunks
def test_code_views_equals_retina_coder_and_learning_step(b, combine):
    """Pooled activity, errors, the learnt atoms and their Gram matrix as the Python modules make them,
    over several learning steps; atoms no code picked stay exactly as they were."""
    from motionparallax.envs.vergence import combine_pooled

    retina, ref, nat = _models()
    for step in range(4 if b < 10 else 2):
        views = _views(b, seed=step)
        before = {s: nat.coders[s].dictionary.clone() for s in nat.scales}
        pooled, errors = ops.code_views(views, ops.CodingArgs.of(retina, nat, combine), True)
        patches = retina(views)
        codes = ref(patches)
        ref.learn(patches, codes)
        want_pooled = combine_pooled([codes[s].pooled for s in ref.scales], combine)
        want_errors = torch.stack([codes[s].error for s in ref.scales], -1)
        torch.testing.assert_close(pooled, want_pooled, atol=2e-4, rtol=1e-4)
        torch.testing.assert_close(errors, want_errors, atol=1e-5, rtol=1e-5)
        for s in nat.scales:
            phi = nat.coders[s].dictionary
            torch.testing.assert_close(phi, ref.coders[s].dictionary, atol=1e-5, rtol=0)
            torch.testing.assert_close(nat.coders[s].gram, phi @ phi.T, atol=1e-5, rtol=0)
            picked = (codes[s].coefficients.reshape(-1, phi.shape[0]) != 0).any(0)
            assert torch.equal(phi[~picked], before[s][~picked])  # unpicked atoms: not renormalised either
            assert (phi[picked] != before[s][picked]).any(1).all()


@pytest.mark.parametrize("combine", ["concat", "sum"])
def test_code_shared_codes_the_stacked_pairs(combine):
    """Pairs sharing first views (uneven counts, a first view with none, one split across two groups of ~2048
    patches) code as code_views codes the same pairs stacked — to float rounding, since the first half's
    correlations are added, not part of one GEMM — and the fallback of encode_shared gives the same."""
    from motionparallax.envs.vergence import encode_shared

    retina, ref, nat = _models()
    g = torch.Generator().manual_seed(5)
    first = torch.rand(7, 128, 128, generator=g)
    # 90 pairs in four groups of 25 pairs of 81 patches; first views with no pair, one in the middle of a group
    counts = torch.tensor([1, 27, 0, 3, 27, 2, 30])
    which = torch.repeat_interleave(torch.arange(7), counts)
    second = torch.rand(len(which), 128, 128, generator=g)
    coding = ops.CodingArgs.of(retina, nat, combine)
    pooled, errors = ops.code_shared(first, second, which, coding)
    want_pooled, want_errors = ops.code_views(torch.cat([first[which], second]).contiguous(), coding, False)
    assert pooled.shape == want_pooled.shape and errors.shape == want_errors.shape == (90, 2)
    torch.testing.assert_close(errors, want_errors, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(pooled, want_pooled, atol=2e-4, rtol=1e-4)
    ref_pooled, ref_errors = encode_shared(retina, ref, combine, first, second, which)  # the modules' path
    torch.testing.assert_close(errors, ref_errors, atol=1e-5, rtol=1e-4)
    # torch's GEMM rounds otherwise than the operator's sum of halves: a near-tie pick can go to the other atom
    # (here in one pair of 90), and the pooled activity of that pair differs
    off = ~torch.isclose(pooled, ref_pooled, atol=2e-4, rtol=1e-4)
    assert off.float().mean() < 1e-3 and off.any(1).float().mean() <= 0.02
    # prepared once (a fixation's actions): the same codes; for other first views it is refused
    prepared = ops.prepare_shared(first, coding)
    again = ops.code_shared(first, second, which, coding, prepared)
    torch.testing.assert_close(again[1], errors, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(again[0], pooled, atol=2e-4, rtol=1e-4)
    with pytest.raises(RuntimeError, match="prepare_shared"):
        ops.code_shared(first[:3].contiguous(), second[:3].contiguous(), which[:3].clamp(max=2), coding, prepared)
    # gaps: most first views have no pair (a group spans more first views than it has pairs)
    sparse = torch.tensor([0, 0, 3, 6, 6, 6])
    got = ops.code_shared(first, second[:6].contiguous(), sparse, coding)[1]
    want = ops.code_views(torch.cat([first[sparse], second[:6]]).contiguous(), coding, False)[1]
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)
    with pytest.raises(RuntimeError, match="non-decreasing"):
        ops.code_shared(first, second, which.flip(0).contiguous(), coding)


@pytest.mark.parametrize("scales", [2, 3])
def test_code_views_on_two_threads_equals_one(scales):
    """With two threads the scales run side by side (B ≤ 4; with three scales the last one is coded on the helper
    and learnt on the calling thread); the numbers are the same bits."""
    retina, _, a = _models()
    if scales == 3:  # the default tasks' coder: the thesis' two scales and a finest one
        from motionparallax.coding.retina import Retina, ScaleSpec

        retina = Retina({**retina.scales, "finest": ScaleSpec(window=40, downsample=1, stride=4)})
        a = MultiScaleCoder(list(retina.scales), generator=torch.Generator().manual_seed(0))
    b = MultiScaleCoder(list(retina.scales))
    b.load_state_dict(a.state_dict())
    before = torch.get_num_threads()
    try:
        for step in range(3):
            views = _views(2, seed=step)
            torch.set_num_threads(1)
            one = ops.code_views(views, ops.CodingArgs.of(retina, a, "concat"), True)
            torch.set_num_threads(2)
            two = ops.code_views(views, ops.CodingArgs.of(retina, b, "concat"), True)
            assert all(torch.equal(x, y) for x, y in zip(one, two))
            for s in a.scales:
                assert torch.equal(a.coders[s].dictionary, b.coders[s].dictionary)
                assert torch.equal(a.coders[s].gram, b.coders[s].gram)
    finally:
        torch.set_num_threads(before)


def test_the_kernels_on_two_threads_give_the_same_bits():
    """Above 4 eyes each scale runs with both threads: the banded pyramid (ATen's parallel_for), the patches, the
    picks (the C kernel's jobs, on torch's pool where the library was built with OpenMP) and code_shared's add of
    the first views' correlations.  The codes are the same bits as on one thread (learning's gradient is summed in
    per-thread parts, so only coding is compared)."""
    retina, _, coder = _models()
    coding = ops.CodingArgs.of(retina, coder, "concat")
    views = _views(40, seed=5)
    g = torch.Generator().manual_seed(6)
    first = torch.rand(24, 128, 128, generator=g)
    second = torch.rand(120, 128, 128, generator=g)
    which = torch.arange(24).repeat_interleave(5)
    before = torch.get_num_threads()
    out = {}
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            out[n] = (*ops.code_views(views, coding, False), *ops.code_shared(first, second, which, coding))
    finally:
        torch.set_num_threads(before)
    assert all(torch.equal(x, y) for x, y in zip(out[1], out[2]))


def test_profile_times_each_part_once_and_only_when_on():
    """``operators.profile``: off, coding adds nothing; on, every part of coding and learning gets time, and on one
    thread at B > 4 (the scales one after the other) the parts add up to no more than the operator's wall time."""
    retina, _, coder = _models()
    coding = ops.CodingArgs.of(retina, coder, "concat")
    views = _views(8)
    ops.profile(False)
    ops.code_views(views, coding, True)
    assert all(v == 0.0 for v in ops.profile(True).values())
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for _ in range(3):
            ops.code_views(views, coding, True)
    finally:
        torch.set_num_threads(before)
    parts = ops.profile(False)
    assert set(parts) == set(ops.PROFILE_PARTS)
    for k in ("pyramid", "patches", "correlations", "picks", "learning", "gram", "operators"):
        assert parts[k] > 0.0, k
    assert parts["crop"] == 0.0 and parts["agent"] == 0.0  # code_views neither crops nor acts
    assert sum(v for k, v in parts.items() if k != "operators") <= parts["operators"] * 1.001
    ops.code_views(views, coding, True)
    assert all(v == 0.0 for v in ops.profile(False).values())


def test_code_shifted_pairs_crops_as_the_image_bank_and_refuses_views_outside(small_images):
    retina, _, a = _models()
    b = MultiScaleCoder(list(retina.scales))
    b.load_state_dict(a.state_dict())
    bank = ImageBank(small_images, 128, margin=26.0)
    index, x0, y0 = torch.tensor([0, 2]), torch.tensor([40, 30]), torch.tensor([10, 50])
    shift = torch.tensor([3.25, -7.5])
    views = crop_views(
        bank.images,
        torch.cat([index, index]),
        torch.cat([x0, x0]) + torch.cat([torch.zeros(2), shift]),
        torch.cat([y0, y0]),
        128,
    )  # the kernel's crop
    torch.testing.assert_close(
        views,
        bank.crop(
            torch.cat([index, index]), torch.cat([x0, x0]), torch.cat([y0, y0]), torch.cat([torch.zeros(2), shift])
        ),
        atol=1e-6,
        rtol=0,
    )
    got = ops.code_shifted_pairs(bank, index, x0, y0, shift, ops.CodingArgs.of(retina, a, "concat"), True)
    want = ops.code_views(views.contiguous(), ops.CodingArgs.of(retina, b, "concat"), True)
    assert all(torch.equal(x, y) for x, y in zip(got, want))
    with pytest.raises(IndexError, match="leaves the"):
        ops.code_shifted_pairs(
            bank, index, torch.tensor([40, 190]), y0, shift, ops.CodingArgs.of(retina, a, "concat"), False
        )
    # a phase moves both views by it: the left one off whole pixels too
    phase = torch.tensor([0.375, 0.8])
    views = bank.crop(
        torch.cat([index, index]), torch.cat([x0, x0]), torch.cat([y0, y0]), torch.cat([phase, phase + shift])
    )
    got = ops.code_shifted_pairs(bank, index, x0, y0, shift, ops.CodingArgs.of(retina, a, "concat"), False, None, phase)
    want = ops.code_views(views.contiguous(), ops.CodingArgs.of(retina, b, "concat"), False)
    for x, y in zip(got, want):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=1e-5)
    with pytest.raises(RuntimeError, match="phase"):
        ops.code_shifted_pairs(
            bank, index, x0, y0, shift, ops.CodingArgs.of(retina, a, "concat"), False, None, phase[:1]
        )


def test_code_pairs_forward_crops_scales_and_turns_outward_as_the_python_views():
    """``code_pairs`` with ``forward = (focus x, focus y, R)`` codes what the looming env's Python views are: frame t's
    window and frame t + 1's scaled by ``1 + q/R`` about the focus (the kernel's crop, as ``NativeRetina.crop_scaled``
    makes it), both turned :func:`outward`, for windows in all four quadrants about the focus (both mirrorings, and
    neither); bit for bit."""
    from types import SimpleNamespace

    from motionparallax.accel.modules import NativeRetina
    from motionparallax.envs.parallax import outward

    retina, _, a = _models()
    b = MultiScaleCoder(list(retina.scales))
    b.load_state_dict(a.state_dict())
    g = torch.Generator().manual_seed(7)
    images = torch.rand(4, 320, 420, generator=g)
    focus, radius, half = (209.5, 159.5), 256.0, retina.view_size // 2
    cx, cy = torch.tensor([150.0, 270.0, 150.0, 270.0]), torch.tensor([100.0, 100.0, 220.0, 220.0])
    q = torch.tensor([12.0, 3.5, 20.25, 0.0])
    index = torch.tensor([0, 2, 1, 2])
    native = NativeRetina()
    geom = SimpleNamespace(focus=focus)
    plain = native.crop_scaled(images, index, cx, cy, torch.ones(4), focus)
    first = outward(geom, plain, cx, cy)
    second = outward(geom, native.crop_scaled(images, index + 1, cx, cy, 1.0 + q / radius, focus), cx, cy)
    flipped = [not torch.equal(o, v) for o, v in zip(first, plain)]
    assert flipped == [True, True, True, False]  # left and above, above, left; the lower right one as it is
    want = ops.code_views(torch.cat([first, second]).contiguous(), ops.CodingArgs.of(retina, b, "concat"), True)
    got = ops._ops().code_pairs(
        images,
        index,
        index + 1,
        (cx - half).long(),
        (cy - half).long(),
        -q,
        retina.view_size,
        [*focus, radius],
        torch.empty(0),  # no sub-pixel phase (sideways pairs only)
        *ops.CodingArgs.of(retina, a, "concat").flat(True),
    )
    assert all(torch.equal(x, y) for x, y in zip(got, want))
    for ca, cb in zip(a.coders.values(), b.coders.values()):
        assert torch.equal(ca.dictionary, cb.dictionary)


def test_scalings_have_one_source():
    assert ops.SCALINGS is features.SCALINGS


@pytest.mark.parametrize("scaling", features.SCALINGS)
@pytest.mark.parametrize("transform,bias", [("none", 0.0), ("sqrt", 0.5)])
def test_features_and_policy_draw_equal_the_torch_modules(scaling, transform, bias):
    """Features as FeatureScaler makes them, and the very actions torch.distributions.Categorical draws
    from the same generator state (its one-sample draw: argmax π/q, q ~ Exp(1))."""
    torch.manual_seed(0)
    scaler, gibbs, _, _ = make_agent(
        12, 5, feature_transform=transform, feature_scaling=scaling, feature_bias=bias, init_std=1.0
    )
    pooled = torch.rand(64, 12) * 3
    scaler.update(pooled[:32])
    scaler.update(pooled[32:])
    torch.testing.assert_close(ops.features(scaler, pooled), scaler(pooled), atol=1e-5, rtol=1e-5)
    for seed in range(10):
        torch.manual_seed(seed)
        want = torch.distributions.Categorical(logits=gibbs(scaler(pooled))).sample()
        torch.manual_seed(seed)
        action, f = ops.policy_sample(scaler, gibbs.weight, pooled)
        assert torch.equal(action, want)
        torch.testing.assert_close(f, scaler(pooled), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("b,lam", [(1, 0.0), (4, 0.01)])
def test_nac_update_equals_the_torch_recurrences(b, lam):
    torch.manual_seed(0)
    losses = []
    for cls in (NativeNaturalActorCriticLoss, NaturalActorCriticLoss):  # the same reference scaler for both
        scaler, gibbs, _, critic = make_agent(10, 5, init_std=0.3)
        losses.append(cls(scaler, gibbs, critic, alpha=0.1, beta=0.01, xi=0.01, weight_decay=lam))
    losses[1].load_state_dict(losses[0].state_dict())
    g = torch.Generator().manual_seed(1)
    for _ in range(20):
        pooled, nxt = torch.rand(b, 10, generator=g), torch.rand(b, 10, generator=g)
        action, reward = torch.randint(5, (b,), generator=g), -torch.rand(b, 1, generator=g)
        for loss in losses:
            loss.scaler.update(pooled)
        got = losses[0].update(pooled, action, nxt, reward)  # native
        want = losses[1].update(pooled, action, nxt, reward)  # torch ops
        for k in want:
            torch.testing.assert_close(got[k], want[k], atol=1e-5, rtol=1e-5)
        for (name, x), (_, y) in zip(losses[0].state_dict().items(), losses[1].state_dict().items()):
            torch.testing.assert_close(x, y, atol=1e-5, rtol=1e-5, msg=name)


@pytest.mark.parametrize("scaling,transform", [("standardize", "none"), ("rms_l2", "sqrt")])
@pytest.mark.parametrize("b", [1, 3])
def test_stats_update_equals_the_torch_update(scaling, transform, b):
    a = NativeFeatureScaler(7, scaling=scaling, transform=transform, rate=0.1)
    t = features.FeatureScaler(7, scaling=scaling, transform=transform, rate=0.1)
    g = torch.Generator().manual_seed(0)
    for _ in range(15):
        x = torch.rand(b, 7, generator=g)
        a.update(x)
        t.update(x)
        assert int(a.count) == int(t.count)
        torch.testing.assert_close(a.mean, t.mean, atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(a.var, t.var, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize(
    "envs,coder_cfg,steps,body",
    [
        (1, "mp_finest", 23, ()),
        (3, "mp", 23, ()),
        (3, "mp_finest", 14, ()),
        (3, "mp", 23, ("perturb=misalign", "perturb.value=1")),
        (1, "mp", 23, ("perturb=blur", "perturb.value=2")),
        (3, "mp", 23, ("task.subpixel_phase=true",)),
    ],
)
def test_one_native_vergence_step_equals_the_python_fused_step(build_parts, compose, envs, coder_cfg, steps, body):
    """From one state, the one-call native step and the fused step on the reference modules alone
    (``coder.backend=torch``: no native code at all) take the same actions, reach the same env state,
    observation and weights — over steps where stimuli end too; with a right eye of its own (misaligned,
    blurred: its views come from the bank's copies of the images) as well.  (With three eyes on three scales a
    near tie of two atoms' correlations at the finest scale flips one pick by float32 rounding at step 16 of this
    seed; from then on the runs differ by a few 1e-2 in some features, as any two summation orders would: 14
    steps there.)"""
    runs = []
    for native in (True, False):
        cfg = compose(
            [
                f"coder={coder_cfg}",
                f"train.num_envs={envs}",
                "data.builtin_count=3",
                "data.builtin_size=200",
                f"coder.backend={'auto' if native else 'torch'}",
                *body,
            ]
        )
        _, _, coder, env, agent, _ = build_parts(cfg, batch=envs, seed=1, agent=True)
        assert env.right_offset == (3 if any(b.startswith("perturb") for b in body) else 0)
        assert env.subpixel_phase == ("task.subpixel_phase=true" in body)
        torch.manual_seed(3)
        obs = env.reset_arrays(torch.ones(envs, dtype=torch.bool))
        agent.scaler.update(obs["pooled_activity"])
        step = accel.select_step(cfg, env, agent)
        assert type(step) is (NativeStep if native else FusedStep)  # which path each run takes
        if native:
            assert step.env_args(obs["pooled_activity"]) is not None
        actions, rewards = [], []
        for t in range(steps):  # stimulus ends at 10 (and 20)
            agent.loss.set_step_scale(1.0 / (1.0 + t / 10.0))
            out, obs, diag = step.step(obs, update_stats=True)
            actions.append(out["action"].clone())
            rewards.append(out["next"]["reward"].clone())
        runs.append(
            (
                torch.stack(actions),
                torch.stack(rewards),
                obs,
                env.get_state(),
                coder.state_dict(),
                agent.state_dict(),
                diag,
            )
        )
    (a0, r0, o0, e0, c0, g0, d0), (a1, r1, o1, e1, c1, g1, d1) = runs
    assert torch.equal(a0, a1)
    torch.testing.assert_close(r0, r1, atol=1e-5, rtol=1e-4)  # float32 sums over 3 scales in another order
    assert o0.keys() == o1.keys()
    for k in o0:
        torch.testing.assert_close(o0[k], o1[k], atol=5e-4, rtol=1e-4, msg=k)
    for k in ("_index", "_x0", "_y0", "_disparity", "_vergence", "_iteration"):
        assert torch.equal(e0[k], e1[k]), k
    assert e0.keys() == e1.keys() and ("_phase" in e0) == ("task.subpixel_phase=true" in body)
    if "_phase" in e0:
        assert torch.equal(e0["_phase"], e1["_phase"]) and (e0["_phase"] > 0).all() and (e0["_phase"] < 1).all()
    # The feature statistics average the observations, so they may differ as much (5e-4: on an AMD EPYC the
    # misaligned-eye case's scaler mean differs by 2.3e-4 in 2 of 576 features after 23 steps; 1e-4 on a Xeon).
    for sd0, sd1, atol in ((c0, c1, 1e-4), (g0, g1, 5e-4)):
        for k in sd0:
            torch.testing.assert_close(sd0[k], sd1[k], atol=atol, rtol=1e-4, msg=lambda m, k=k: f"{k}: {m}")
    for k in d0:
        torch.testing.assert_close(d0[k], d1[k], atol=1e-4, rtol=1e-4, msg=k)
    assert np.isfinite(r0.numpy()).all()


PARALLAX = [
    "task=parallax",
    "task.camera.width=320",
    "task.camera.height=240",
    "task.object_size=[1.6,1.2]",
    "task.pair_period=6",
    "task.pairs_per_depth=2",
    "data.builtin_count=3",
    "data.builtin_size=256",
]


LOOMING = [
    "task=looming",
    "task.pair_period=6",
    "task.pairs_per_depth=2",
    "data.builtin_count=3",
    "data.builtin_size=256",
]


def _sweep_run(build_parts, compose, envs: int, backend: str, one_call: bool, steps: int, extra=(), task=PARALLAX):
    """``steps`` training steps of sideways parallax (or of ``task``) from one seed: actions, rewards, the last
    observation, env state, coder and agent weights; ``one_call=False`` takes the native step's Python transition.
    Mid-pair (after step 8) the env's state is restored from a copy of itself, as a resume does: new tensors from
    then on."""
    cfg = compose([*task, f"train.num_envs={envs}", f"coder.backend={backend}", *extra])
    _, _, coder, env, agent, _ = build_parts(cfg, batch=envs, seed=1, agent=True)
    torch.manual_seed(3)
    obs = env.reset_arrays(torch.ones(envs, dtype=torch.bool))
    agent.scaler.update(obs["pooled_activity"])
    step = accel.select_step(cfg, env, agent)
    if backend == "torch":
        assert type(step) is FusedStep
    else:
        assert type(step) is NativeStep
        assert (step.env_args(obs["pooled_activity"]) is not None) is True  # pair_step can run for this env
        if not one_call:
            step.env_args = lambda pooled: None
    actions, rewards, shifts = [], [], []
    for t in range(steps):  # a pair ends every 6 steps, a scene every 12
        agent.loss.set_step_scale(1.0 / (1.0 + t / 10.0))
        out, obs, diag = step.step(obs, update_stats=True)
        actions.append(out["action"].clone())
        rewards.append(out["next"]["reward"].clone())
        shifts.append(out["next"]["shift"].clone())
        if t == 8:
            env.set_state(env.get_state())
    state = env.get_state()
    state["shifts"], state["max_shift"] = torch.stack(shifts), env.max_shift
    return torch.stack(actions), torch.stack(rewards), obs, state, coder.state_dict(), agent.state_dict()


def _flat(state, prefix=""):
    """A (nested) state dict's tensors by dotted name."""
    out = {}
    for k, v in state.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        elif isinstance(v, torch.Tensor):
            out[prefix + k] = v
    return out


# Where training pairs start: at random depths (the default), and at 1 px and 35 px with no jitter, where the eye
# state runs into its clip at 0 and at max_shift (f·b/depth_min + 8 = 35.7 px with this camera).
STARTS = {
    "random": (),
    "at 0": ("task.start_at_random_depth=false", "task.start_shift=1.0", "task.start_jitter=0"),
    "at max": ("task.start_at_random_depth=false", "task.start_shift=35.0", "task.start_jitter=0"),
}


def _same_sweep_runs(one, split, ref, coder_atol: float) -> None:
    """``one`` (through ``pair_step``) and ``split`` (the Python transition) equal bit for bit: actions, rewards,
    observations, env state, coder and agent; ``ref`` (the reference modules) the same actions and the rest to
    float rounding, the dictionaries to ``coder_atol``."""
    (a0, r0, o0, e0, c0, g0), (a1, r1, o1, e1, c1, g1) = one, split
    assert torch.equal(a0, a1) and torch.equal(r0, r1)
    assert o0.keys() == o1.keys()
    for k in o0:
        assert torch.equal(o0[k], o1[k]), k
    for k in e0:
        if isinstance(e0[k], torch.Tensor):
            assert torch.equal(e0[k], e1[k]), k
    for sd0, sd1 in ((c0, c1), (g0, g1)):
        flat0, flat1 = _flat(sd0), _flat(sd1)
        assert flat0.keys() == flat1.keys()
        for k in flat0:
            assert torch.equal(flat0[k], flat1[k]), k
    a2, r2, _, e2, c2, _ = ref
    assert torch.equal(a0, a2)
    torch.testing.assert_close(r0, r2, atol=1e-5, rtol=1e-4)
    for k in ("_shift", "_iteration", "_u", "_v", "_pair"):
        torch.testing.assert_close(e0[k], e2[k], msg=k)
    for k in c0:
        torch.testing.assert_close(c0[k], c2[k], atol=coder_atol, rtol=1e-4, msg=k)


@pytest.mark.parametrize("envs,start", [(1, "random"), (3, "random"), (1, "at 0"), (3, "at max")])
def test_one_native_parallax_step_is_the_python_step(build_parts, compose, envs, start):
    """Sideways parallax through ``pair_step`` (frame t and t + 1 as the pair) and through the native step's
    Python transition (the env's ``step_arrays``, the same operators called one by one) give the same actions,
    observations, env state and weights, bit for bit, over pair and scene changes, a restored state and the eye
    state's clip; and both match the reference modules alone (``coder.backend=torch``) to float rounding."""
    extra = STARTS[start]
    one = _sweep_run(build_parts, compose, envs, "auto", True, 20, extra)
    split = _sweep_run(build_parts, compose, envs, "auto", False, 20, extra)
    ref = _sweep_run(build_parts, compose, envs, "torch", False, 20, extra)
    shifts = one[3]["shifts"]
    if start == "at 0":
        assert shifts.min() == 0.0  # the clip was reached
    if start == "at max":
        assert shifts.max() == pytest.approx(one[3]["max_shift"])
    _same_sweep_runs(one, split, ref, coder_atol=1e-4)


@pytest.mark.parametrize("envs", [1, 3])
def test_one_native_looming_step_is_the_python_step(build_parts, compose, envs):
    """Looming through ``pair_step`` (frame t + 1's window scaled about the focus of expansion, both turned outward,
    in the operator) and through the native step's Python transition (the retina's scaled crop by the kernel, then
    ``outward``) give the same actions, observations, env state and weights bit for bit, over pair and scene changes
    and a restored state; both match the reference modules alone (torch's bilinear crop) to float rounding."""
    one = _sweep_run(build_parts, compose, envs, "auto", True, 20, task=LOOMING)
    split = _sweep_run(build_parts, compose, envs, "auto", False, 20, task=LOOMING)
    ref = _sweep_run(build_parts, compose, envs, "torch", False, 20, task=LOOMING)
    # torch's bilinear crop and the kernel's round the last bit of a sample differently (their samples lie at the
    # same coordinates), and where two atoms' correlations tie within that, a patch's pick can go the other way:
    # with 3 eyes 28 atoms of one scale differ by up to 1.6e-4 after 20 steps (1e-7 elsewhere, and with one eye).
    _same_sweep_runs(one, split, ref, coder_atol=5e-4)


def test_looming_step_runs_in_one_call_and_sees_both_sides(build_parts, compose):
    """The looming env offers ``pair_step`` its arguments, and its training pairs lie left and right of the focus
    (so a training run takes both of the operator's turns)."""
    cfg = compose([*LOOMING, "train.num_envs=8"])
    _, _, _, env, agent, _ = build_parts(cfg, batch=8, seed=1, agent=True)
    obs = env.reset_arrays(torch.ones(8, dtype=torch.bool))
    step = accel.select_step(cfg, env, agent)
    args = step.env_args(obs["pooled_activity"])
    assert type(step) is NativeStep and args is not None
    geom = env.geometry
    left = env._u.float() - 0.5 < geom.focus[0]
    assert left.any() and (~left).any()
