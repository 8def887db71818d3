"""The native kernel (matching pursuit, patches, crops) against the torch implementation, what a batch shares,
and how :mod:`motionparallax.accel` plugs the native classes in."""

import os
import subprocess
import sys

import pytest
import torch

from motionparallax import accel
from motionparallax.accel import kernel as native
from motionparallax.accel.modules import NativeRetina, NativeSparseCode, NativeSparseCoder, crop_views, matching_pursuit
from motionparallax.coding.coder import MultiScaleCoder, SparseCoder
from motionparallax.coding.retina import Retina, normalize_patches
from motionparallax.sources.image_bank import crop_scaled_views

pytestmark = pytest.mark.skipif(
    native.load() is None, reason=f"native kernel unavailable: {native.unavailable_reason()}"
)


def patches(*shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*shape, generator=g)
    return torch.cat([normalize_patches(x[..., :64]), normalize_patches(x[..., 64:])], -1)


def coder_pair(seed=1, **kw):
    """The reference coder and the native one (``coder.backend=native``), from the same initial atoms."""
    return (
        SparseCoder(generator=torch.Generator().manual_seed(seed), **kw),
        accel.accelerate(SparseCoder(generator=torch.Generator().manual_seed(seed), **kw), "native"),
    )


@pytest.mark.parametrize("k", [1, 10, 40])
def test_native_matching_pursuit_makes_the_same_picks(k):
    x = patches(3, 81, 128)
    ref, nat = coder_pair(k=k)
    a, b = ref(x), nat(x)
    assert torch.equal(a.coefficients != 0, b.coefficients != 0)  # the same atoms picked
    torch.testing.assert_close(b.coefficients, a.coefficients, atol=1e-5, rtol=0)
    torch.testing.assert_close(b.residual, a.residual, atol=1e-5, rtol=0)
    torch.testing.assert_close(b.error, a.error, atol=1e-6, rtol=0)
    torch.testing.assert_close(b.pooled, a.coefficients.pow(2).sum(-2), atol=1e-5, rtol=0)
    assert ((b.coefficients != 0).sum(-1) <= k).all()
    if k == 40:  # with many picks some atoms are picked again: their coefficients accumulate
        assert (b.kernel.support >= 0).sum(-1).lt(k).any()


def test_given_correlations_code_as_the_coder_computes_them():
    """A caller that has ``x Φᵀ`` (the disparity map's cost volume sums its halves') gets the same code."""
    x = patches(2, 50, 128, seed=4)
    for coder in coder_pair():
        atoms = coder.dictionary
        halves = x[..., :64] @ atoms[:, :64].T + x[..., 64:] @ atoms[:, 64:].T
        a, b = coder(x), coder(x, corr=halves.clone())
        assert torch.equal(a.pooled != 0, b.pooled != 0)
        torch.testing.assert_close(b.error, a.error, atol=1e-6, rtol=0)
        wrong = coder(x, corr=halves.flip(-1).contiguous())  # the picks follow the correlations given
        assert not torch.equal(wrong.pooled != 0, a.pooled != 0)
    with pytest.raises(ValueError, match="corr must be float32 CPU"):
        native.encode(x.reshape(-1, 128), atoms, 10, coder.gram, 1, corr=halves.reshape(-1, 288)[:5])


def test_nan_propagates_to_the_error_as_in_torch():
    x = patches(2, 9, 128, seed=8)
    ref, nat = coder_pair()
    for c in (ref, nat):
        c.dictionary[5] = float("nan")
        c.gram = c.dictionary @ c.dictionary.T
    assert torch.isnan(ref(x).error).all() and torch.isnan(nat(x).error).all()


def test_sizes_the_kernel_cannot_take_fall_back_or_fail_clearly():
    x = patches(1, 4, 128)
    big = NativeSparseCoder(
        n_atoms=5000, k=3, generator=torch.Generator().manual_seed(0)
    )  # N above any old stack limit
    ref = SparseCoder(n_atoms=5000, k=3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(big(x).coefficients, ref(x).coefficients, atol=1e-5, rtol=0)
    wide = torch.randn(2, 3, native.MAX_DIM + 2)
    auto = NativeSparseCoder(n_atoms=8, atom_dim=native.MAX_DIM + 2, k=2, generator=torch.Generator().manual_seed(0))
    assert not isinstance(auto(wide), NativeSparseCode)  # auto: the torch loop
    with pytest.raises(RuntimeError, match="at most 4096 dimensions"):
        accel.accelerate(SparseCoder(n_atoms=8, atom_dim=native.MAX_DIM + 2, k=2), "native")(wide)


def test_build_cache_is_private(tmp_path, monkeypatch):
    from motionparallax.accel.build_cache import BuildError, cached_build

    monkeypatch.setenv("MOTIONPARALLAX_CACHE", str(tmp_path / "cache"))
    src = tmp_path / "t.c"
    src.write_text("int f(void) { return 3; }\n")
    lib = cached_build("t.so", b"v1", ["cc", "-shared", "-fPIC", str(src)])
    assert lib.parent == tmp_path / "cache" and (lib.parent.stat().st_mode & 0o777) == 0o700
    assert cached_build("t.so", b"v1", ["false"]) == lib  # cached: not rebuilt
    lib.chmod(0o722)
    with pytest.raises(BuildError, match="writable by others"):
        cached_build("t.so", b"v1", ["false"])
    with pytest.raises(BuildError, match="compiling bad.so failed"):
        cached_build("bad.so", b"v1", ["cc", "-shared", str(tmp_path / "missing.c")])


def test_native_learning_step_equals_dense_gradient():
    x = patches(4, 81, 128, seed=3)
    ref, nat = coder_pair(seed=2)
    ref.learn(x, ref(x))
    nat.learn(x, nat(x))
    torch.testing.assert_close(nat.dictionary, ref.dictionary, atol=1e-6, rtol=0)
    torch.testing.assert_close(nat.dictionary.norm(dim=1), torch.ones(288))


def test_results_do_not_depend_on_the_thread_count():
    x = patches(8, 81, 128, seed=4)
    _, nat = coder_pair()
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = nat(x)
        torch.set_num_threads(2)
        two = nat(x)
    finally:
        torch.set_num_threads(old)
    assert torch.equal(one.coefficients, two.coefficients) and torch.equal(one.pooled, two.pooled)


def test_native_retina_and_crop_match_torch():
    g = torch.Generator().manual_seed(5)
    left, right = torch.rand(3, 128, 128, generator=g), torch.rand(3, 128, 128, generator=g)
    right[0, 40:88, 40:88] = 0.5  # a flat region: its patches stay all zeros on both paths
    a, b = Retina()(left, right), NativeRetina()(torch.cat([left, right]))
    for name in a:
        torch.testing.assert_close(b[name], a[name], atol=1e-5, rtol=0)
    bank = torch.rand(2, 60, 70, generator=g)
    idx, y0 = torch.tensor([1, 0, 1]), torch.tensor([3, 0, 10])
    x0 = torch.tensor([2.25, 0.0, 30.5])
    segs = bank.unfold(2, 33, 1)[idx.view(-1, 1), y0.view(-1, 1) + torch.arange(32), x0.floor().long().view(-1, 1)]
    want = torch.lerp(segs[..., :32], segs[..., 1:], (x0 - x0.floor()).view(-1, 1, 1))
    torch.testing.assert_close(crop_views(bank, idx, x0, y0, 32), want, atol=1e-6, rtol=0)
    big = torch.rand(2, 140, 170, generator=g)  # the retina's crop: its view size, the same numbers
    torch.testing.assert_close(
        NativeRetina().crop(big, idx, x0, y0), Retina().crop(big, idx, x0, y0), atol=1e-6, rtol=0
    )
    with pytest.raises(IndexError, match="leaves"):
        crop_views(bank, idx, torch.tensor([2.0, 0.0, 38.0]), y0, 32)  # 38 + 33 > 70


def test_native_scaled_crop_matches_torch_and_the_plain_crop():
    """The kernel's scaled crop (looming's second window) samples where torch's does, to the last bit of the
    coordinates: the values agree to float rounding, inside, across the border (clamped samples) and for windows
    scaled up and down about a focus; scale 1 at an integer centre is the plain crop exactly."""
    g = torch.Generator().manual_seed(6)
    retina = NativeRetina()
    s = retina.view_size
    bank = torch.rand(3, 2 * s + 30, 2 * s + 60, generator=g)
    idx = torch.tensor([0, 2, 1, 1, 0, 2])
    cx = torch.tensor([s + 5.0, 2 * s + 40.3, s + 30.0, s + 30.5, 3.0, s + 0.25])
    cy = torch.tensor([s / 2 + 1, s + 0.7, s + 10.0, s + 14.5, 0.0, 2 * s + 29.0])
    scale = torch.tensor([1.0, 1.2, 0.8, 1.05, 1.3, 0.97])
    about = (s + 29.5, s + 14.5)
    want = crop_scaled_views(bank, idx, cx, cy, scale, about, s)
    got = retina.crop_scaled(bank, idx, cx, cy, scale, about)
    torch.testing.assert_close(got, want, atol=2e-7, rtol=0)
    x0, y0 = int(cx[0]) - s // 2, int(cy[0]) - s // 2
    assert torch.equal(got[0], bank[0, y0 : y0 + s, x0 : x0 + s])
    with pytest.raises(IndexError, match="outside"):
        retina.crop_scaled(bank, torch.tensor([3]), cx[:1], cy[:1], scale[:1], about)


def test_backend_native_refuses_what_it_cannot_run_and_auto_falls_back():
    x = patches(2, 9, 128).double()
    _, nat = coder_pair()
    with pytest.raises(RuntimeError, match="coder.backend=native cannot run here"):
        nat.double()(x)
    auto = NativeSparseCoder(generator=torch.Generator().manual_seed(1)).double()
    ref = SparseCoder(generator=torch.Generator().manual_seed(1)).double()
    torch.testing.assert_close(auto(x).coefficients, ref(x).coefficients)
    with pytest.raises(ValueError, match="coder.backend='fast'"):
        matching_pursuit(x, ref.dictionary, 3, backend="fast")


@pytest.mark.slow
def test_native_can_be_turned_off_for_the_process():
    code = (
        "import warnings; warnings.simplefilter('error');"  # turned off on purpose: no warning
        "import motionparallax.accel.kernel as n, torch; from motionparallax.accel import NativeSparseCoder;"
        "from motionparallax.accel import operators; c = NativeSparseCoder(); x = torch.randn(2, 5, 128);"
        "print(n.load() is None, n.unavailable_reason()); print(hasattr(c(x), 'kernel'), operators.load())"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env=dict(os.environ, MOTIONPARALLAX_NATIVE="0"),
    ).stdout.split("\n")
    assert out[0].startswith("True") and "MOTIONPARALLAX_NATIVE=0" in out[0] and out[1] == "False False"


def test_a_part_that_cannot_be_built_warns_once_saying_which_why_and_the_cost(tmp_path):
    code = (
        "import warnings, torch; from motionparallax.accel import kernel, operators, NativeSparseCoder;"
        "warnings.simplefilter('always');\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always'); c = NativeSparseCoder(); c(torch.randn(2, 5, 128)); kernel.load();"
        " operators.load(); operators.load()\n"
        "print(len(w)); [print(str(x.message)) for x in w]"
    )
    env = dict(
        os.environ,
        CC=str(tmp_path / "no-cc"),
        CXX=str(tmp_path / "no-cxx"),
        MOTIONPARALLAX_CACHE=str(tmp_path / "cache"),
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout
    lines = out.strip().split("\n")
    assert lines[0] == "2", out
    assert lines[1].startswith("the native matching-pursuit kernel could not be built (") and "slower" in lines[1]
    assert lines[2].startswith("the native training step could not be built (") and "2-3x slower at B = 1" in lines[2]


def test_accelerate_keeps_the_state_dict_and_torch_gives_the_reference_classes_back():
    coder = MultiScaleCoder(["coarse", "fine"], generator=torch.Generator().manual_seed(0))
    before = coder.state_dict()
    assert accel.accelerate(coder) is coder and type(coder) is accel.NativeMultiScaleCoder
    assert all(type(c) is NativeSparseCoder and c.backend == "auto" for c in coder.coders.values())
    after = coder.state_dict()
    assert list(after) == list(before) and all(after[k] is before[k] or torch.equal(after[k], before[k]) for k in after)
    accel.accelerate(coder, "torch")
    assert type(coder) is MultiScaleCoder and all(type(c) is SparseCoder for c in coder.coders.values())
    assert not hasattr(coder.coders["fine"], "backend")
    assert accel.implementation(SparseCoder, "torch") is SparseCoder
    assert accel.implementation(SparseCoder) is NativeSparseCoder and accel.implementation(int) is int

    class Own(SparseCoder):  # a subclass of one's own keeps its methods
        pass

    assert type(accel.accelerate(Own())) is Own
    with pytest.raises(ValueError, match="coder.backend='fast'"):
        accel.accelerate(coder, "fast")


def test_the_factory_builds_native_classes_and_honours_coder_backend_torch(compose):
    from motionparallax.runtime.factory import build_agent, build_coder, build_env, build_retina

    for backend, native_classes in (("auto", True), ("torch", False)):
        cfg = compose([f"coder.backend={backend}", "data.builtin_count=2", "data.builtin_size=200"])
        retina = build_retina(cfg.coder)
        coder = build_coder(cfg.coder, retina)
        env = build_env(cfg, retina, coder, batch=1, seed=0)
        agent = build_agent(cfg.agent, 576, "cpu", backend=backend)
        parts = [retina, coder, *coder.coders.values(), env, agent.scaler, agent.loss]
        assert all(type(p).__name__.startswith("Native") == native_classes for p in parts), parts
        assert accel.select_step(cfg, env, agent).__class__.__name__ == (
            "NativeStep" if native_classes else "FusedStep"
        )


def test_a_batch_shares_one_dictionary_learning_from_the_averaged_update():
    """B eyes showing the same views move the shared dictionary exactly as one eye does (B = 1 is the thesis)."""
    x = patches(1, 81, 128, seed=6)
    one = accel.accelerate(MultiScaleCoder(["fine"], generator=torch.Generator().manual_seed(7)))
    many = accel.accelerate(MultiScaleCoder(["fine"], generator=torch.Generator().manual_seed(7)))
    one.learn({"fine": x}, one({"fine": x}))
    xb = x.expand(16, -1, -1).contiguous()
    many.learn({"fine": xb}, many({"fine": xb}))
    torch.testing.assert_close(many.coders["fine"].dictionary, one.coders["fine"].dictionary, atol=1e-6, rtol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.slow
def test_cuda_training_and_evaluation(tmp_path, compose):
    from motionparallax.apps.evaluate import run_evaluation
    from motionparallax.apps.train import run_training

    cfg = compose(["device=cuda", "train.steps=40", "train.num_envs=64", "train.progress=false", "train.log_every=20"])
    summary = run_training(cfg, tmp_path / "run")
    assert summary["steps"] == 40 and summary["train_ame_px"] == summary["train_ame_px"]
    ev = compose(["device=cuda", f"checkpoint={tmp_path / 'run'}", "trials=20"], name="evaluate")
    metrics = run_evaluation(ev, tmp_path / "eval")
    assert metrics["ame_px"] == metrics["ame_px"]
