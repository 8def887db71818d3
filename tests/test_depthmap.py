"""Disparity maps, fixation confidence and the mp-depthmap app (motionparallax/depth/{disparity,confidence}.py,
motionparallax/apps/depthmap.py)."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from motionparallax.apps.depthmap import read_disparity, read_pfm, stereo_metrics
from motionparallax.depth import confidence as conf
from motionparallax.depth.disparity import _dense


def test_sparsification_falls_when_confidence_orders_the_errors():
    rng = np.random.default_rng(0)
    err = rng.exponential(1.0, 1000)
    c = 1.0 / (err + rng.uniform(0, 0.3, 1000))  # confident where the error is small, with noise
    rows = conf.sparsification(err, c)
    curve = [r["mean_abs_error_px"] for r in rows]
    assert [r["fraction"] for r in rows] == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
    assert all(a <= b for a, b in zip(curve, curve[1:])) and curve[0] < 0.3 * curve[-1]
    assert curve[-1] == pytest.approx(err.mean())
    assert conf.default_threshold(rows) == pytest.approx(np.sort(c)[::-1][499])
    shuffled = conf.sparsification(err, rng.permutation(c))  # an uninformative confidence: a flat curve
    assert abs(shuffled[0]["mean_abs_error_px"] - shuffled[-1]["mean_abs_error_px"]) < 0.3


def test_uniqueness_curvature_and_settling():
    v = torch.arange(0, 40).float()[:, None]
    sharp = (v - 20).abs() * 0.05 + 0.1  # one clear minimum at 20
    twin = torch.minimum((v - 10).abs(), (v - 30).abs()) * 0.05 + 0.1  # two equal minima: ambiguous
    u = conf.scan_uniqueness(torch.cat([sharp, twin], 1))
    assert u[0] > 1.0 and u[1] == pytest.approx(0.0, abs=1e-6)
    assert conf.curvature(torch.tensor(0.3), torch.tensor(0.1), torch.tensor(0.3)).item() == pytest.approx(0.4)
    trace = torch.tensor([[0.0, 0.0], [2.0, 2.0], [3.0, 2.0], [3.0, 3.0], [3.0, 2.0], [3.0, 3.0]])
    s = conf.settle_spread(trace)
    assert s.tolist() == [0.0, 1.0]
    c = conf.map_confidence(torch.tensor([1.0, 1.0, 1.0]), torch.tensor([0.0, 1.0, 0.0]), torch.tensor([0.0, 0.0, 3.0]))
    assert c[0] > c[1] > c[2]


def test_dense_map_fills_each_cell_and_rejects_below_the_threshold():
    xs, ys = np.array([64, 72]), np.array([64])
    gd = np.array([[5.0, 7.0]], np.float32)
    gc = np.array([[1.0, 0.1]], np.float32)
    d, c = _dense(gd, gc, xs, ys, (140, 140), 8, threshold=0.5)
    assert d.shape == c.shape == (140, 140) and d.dtype == np.float32
    assert d[64, 60] == 5.0 and d[64, 67] == 5.0 and np.isnan(d[64, 72])  # the second cell: rejected
    assert c[64, 72] == pytest.approx(0.1)  # its confidence stays
    assert np.isnan(d[50, 64]) and np.isnan(d[64, 100])  # beyond the outer cells


def test_stereo_metrics_numbers():
    gt = np.array([[1.0, 2.0, np.nan, 4.0]])
    d = np.array([[1.5, 4.5, 3.0, np.nan]])
    m = stereo_metrics(d, gt)
    assert m["gt_pixels"] == 3 and m["coverage"] == pytest.approx(2 / 3)
    assert m["bad_1"] == pytest.approx(0.5) and m["bad_2"] == pytest.approx(0.5)
    assert m["avg_error_px"] == pytest.approx(1.5)


def test_ground_truth_readers(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    a[0, 0] = np.inf
    with open(tmp_path / "d.pfm", "wb") as f:  # Middlebury's layout: little-endian, rows bottom to top
        f.write(b"Pf\n4 3\n-1.0\n" + a[::-1].astype("<f4").tobytes())
    got = read_pfm(tmp_path / "d.pfm")
    assert np.array_equal(got[1:], a[1:]) and np.isinf(got[0, 0])
    d = read_disparity(tmp_path / "d.pfm")
    assert np.isnan(d[0, 0]) and d[2, 3] == 11.0
    import cv2

    cv2.imwrite(str(tmp_path / "d.png"), (np.array([[0, 256, 512]], np.uint16)))
    p = read_disparity(tmp_path / "d.png")
    assert np.isnan(p[0, 0]) and p[0, 1:].tolist() == [1.0, 2.0]
    from motionparallax.sources.images import ImageError

    with pytest.raises(ImageError, match="no such file"):
        read_disparity(tmp_path / "missing.npy")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A short vergence run (sub-pixel task) to map with."""
    run = tmp_path_factory.mktemp("verg")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "motionparallax.apps.train",
            "train.steps=6000",
            "train.progress=false",
            "train.threads=2",
            f"hydra.run.dir={run}",
        ],
        check=True,
        capture_output=True,
    )
    return run


def _textured_pair(d: float, size=(300, 360)):
    from motionparallax.sources.images import builtin_images

    img = builtin_images(1, 512, seed=7)[0][: size[0], : size[1] + 64].astype(np.float32)
    x = np.arange(size[1], dtype=np.float32)
    left = img[:, 32 : 32 + size[1]]
    right = np.stack([np.interp(x + 32 + d, np.arange(img.shape[1]), row) for row in img]).astype(np.float32)
    return left, right  # right(x) = left(x + d), so left(x) = right(x − d): d = x_left − x_right


@pytest.mark.slow
def test_map_of_a_shifted_pair_is_right_on_textured_cells(trained):
    from motionparallax.depth.disparity import VergenceAgent

    left, right = _textured_pair(23.4)  # beyond the ±2 px actions and the ±10 px of training
    agent = VergenceAgent.from_checkpoint(trained)
    m = agent.disparity_map(left, right, step=16, disparity_range=(0, 40), threshold=0.0)
    assert m.disparity.shape == left.shape and m.disparity.dtype == np.float32
    g = m.grid_disparity[np.isfinite(m.grid_disparity)]
    assert g.size >= 9
    kept = m.grid_confidence >= np.nanmedian(m.grid_confidence)
    assert np.nanmedian(np.abs(m.grid_disparity[kept] - 23.4)) < 0.5


@pytest.mark.slow
def test_depthmap_app_writes_maps_and_refuses_bad_input(trained, tmp_path):
    import cv2

    left, right = _textured_pair(12.0)
    for name, a in (("l.png", left), ("r.png", right), ("small.png", left[:200, :200])):
        cv2.imwrite(str(tmp_path / name), (a * 255).astype(np.uint8))
    np.save(tmp_path / "gt.npy", np.full(left.shape, 12.0, np.float32))
    base = [
        sys.executable,
        "-m",
        "motionparallax.apps.depthmap",
        f"checkpoint={trained}",
        "progress=false",
        "step=32",
        "disparity_range=[0,24]",
    ]
    ok = subprocess.run(
        [
            *base,
            f"left={tmp_path / 'l.png'}",
            f"right={tmp_path / 'r.png'}",
            f"out={tmp_path / 'o'}",
            f"gt={tmp_path / 'gt.npy'}",
        ],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stderr
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["metrics"]["gt_pixels"] == left.size and s["seconds"] > 0
    for f in ("disparity.npy", "confidence.npy", "disparity.png", "confidence.png"):
        assert (tmp_path / "o" / f).is_file()
    assert np.load(tmp_path / "o" / "disparity.npy").shape == left.shape
    cases = {
        "of the same size": [f"left={tmp_path / 'l.png'}", f"right={tmp_path / 'small.png'}"],
        "does not fit": [f"left={tmp_path / 'l.png'}", f"right={tmp_path / 'r.png'}", "disparity_range=[0,5000]"],
        "no grid point fits": [f"left={tmp_path / 'small.png'}", f"right={tmp_path / 'small.png'}", "step=500"],
        "no such file": [f"left={tmp_path / 'nope.png'}", f"right={tmp_path / 'r.png'}"],
    }
    for msg, args in cases.items():
        r = subprocess.run([*base, *args, f"out={tmp_path / 'bad'}"], capture_output=True, text=True)
        assert r.returncode == 2 and msg in r.stderr, (msg, r.stderr)
        assert len([ln for ln in r.stderr.splitlines() if ln.startswith("error:")]) == 1


# --- the patch cost volume (method="patch") ---------------------------------------------------------------
def test_winner_parabola_and_uniqueness():
    from motionparallax.depth.disparity import winner

    v = np.arange(0, 20)
    t = torch.arange(0, 20).float()[:, None]
    cost = torch.cat([(t - 7.3) ** 2 + 1.0, torch.minimum((t - 4) ** 2, (t - 14) ** 2) + 1.0], 1)
    d, u = winner(cost, v)
    assert d[0].item() == pytest.approx(7.3, abs=1e-4)  # a parabola is refined exactly
    assert u[0] > 0.3 and u[1] == pytest.approx(0.0, abs=1e-6)  # twin minima: not unique


def test_semi_global_fills_a_flat_row_from_its_neighbours():
    from motionparallax.depth.disparity import semi_global, winner

    V, h, w = 12, 5, 9
    cost = torch.rand(V, h, w, generator=torch.Generator().manual_seed(0)) * 0.01 + 0.5
    cost[6] -= 0.3  # the true disparity 6 everywhere...
    cost[:, 2, 4] = 0.5  # ...but one cell has no evidence (flat)
    cost[2, 2, 3] = 0.17  # and one a spurious minimum, a little below the true one
    d, _ = winner(cost, np.arange(V))
    assert d[2, 4] != 6
    d2, _ = winner(semi_global(cost, 0.03, 0.1), np.arange(V))
    assert torch.allclose(d2.round(), torch.full_like(d2, 6.0))


def test_left_right_check_rejects_disagreeing_cells():
    from motionparallax.depth.disparity import box, left_right_agree

    centers = 8 * np.arange(6) + 7.5
    dl = np.full((1, 6), 16.0)
    dr = np.full((1, 6), 16.0)
    dr[0, 1] = 3.0  # the right map's cell that the left cell at x = 31.5 (→ 15.5) lands on
    ok = left_right_agree(dl, dr, centers, 8, 1.0)
    assert ok.tolist() == [[False, False, True, False, True, True]]  # x − 16 < 0: outside the right image
    b = box(torch.arange(6.0).view(1, 2, 3), 2)
    assert b.shape == (1, 2, 3) and b[0, 0, 0].item() == pytest.approx((0 + 1 + 3 + 4) / 4)


def _binocular_agent(n_atoms=288, seed=0):
    """A VergenceAgent whose fine coder holds random binocular atoms ``[u | u] / √2``: a pair in register codes best."""
    from omegaconf import OmegaConf

    from motionparallax.coding.coder import MultiScaleCoder
    from motionparallax.coding.retina import Retina
    from motionparallax.depth.disparity import VergenceAgent

    coder = MultiScaleCoder(["fine"], n_atoms=n_atoms, atom_dim=128, k=10)
    u = torch.randn(n_atoms, 64, generator=torch.Generator().manual_seed(seed))
    u = u - u.mean(1, keepdim=True)
    with torch.no_grad():
        coder.coders["fine"].dictionary.copy_(torch.cat([u, u], 1) / torch.cat([u, u], 1).norm(dim=1, keepdim=True))
    coder.coders["fine"].normalize_atoms()
    cfg = OmegaConf.create({"agent": {"actions": [0.0]}, "data": {"max_vergence": 10}})
    return VergenceAgent(cfg, Retina(), coder, None)


@pytest.mark.parametrize("reference", ["left", "right"])
def test_patch_volume_is_the_coders_error_of_each_shifted_pair(reference):
    """The volume sums its halves' correlations and takes strided views of them; it must equal coding every pair
    as it is built directly: the reference patch at x, the other image (edge-padded) shifted by v, left first."""
    import torch.nn.functional as F

    from motionparallax.coding.retina import normalize_patches

    agent = _binocular_agent()
    rng = np.random.default_rng(5)
    lg, rg = (rng.uniform(0, 1, (40, 72)).astype(np.float32) for _ in range(2))
    vs = np.arange(-3, 6)
    stride, p = 4, 8
    vol = agent.patch_volume(lg, rg, vs, reference, stride, chunk=40)  # bands of a few rows: the band loop runs
    ref, oth = (lg, rg) if reference == "left" else (rg, lg)
    sign = 1 if reference == "left" else -1
    coder = agent.coder.coders["fine"]
    for i, v in enumerate(vs):
        pad = int(np.abs(vs).max())
        shifted = F.pad(torch.from_numpy(oth)[None], (pad, pad), mode="replicate")[0][:, pad - sign * v :][
            :, : lg.shape[1]
        ]

        def cut(img):
            return normalize_patches(F.unfold(img[None, None], kernel_size=p, stride=stride)[0].T)

        rp, op = cut(torch.from_numpy(ref)), cut(shifted.contiguous())
        x = torch.cat([rp, op] if sign > 0 else [op, rp], -1)
        direct = coder(x.reshape(-1, 1, 128)).error.view(vol.shape[1:])
        torch.testing.assert_close(vol[i], direct, atol=1e-5, rtol=0)


def test_patch_map_recovers_two_depths_and_rejects_the_occluded_border():
    rng = np.random.default_rng(3)
    h, w = 96, 160
    tex = rng.uniform(0, 1, (h, w + 40)).astype(np.float32)
    import cv2

    tex = cv2.GaussianBlur(tex, (0, 0), 1.0)
    gt = np.where(np.arange(w)[None, :] < 80, 13.0, 6.0).repeat(h, 0).astype(np.float32)
    left = tex[:, 20 : 20 + w]
    xs = np.arange(w)
    right = np.zeros_like(left)
    for y in range(h):  # right(x − d) = left(x): sample the texture at x + d
        right[y] = np.where(xs + 13 < 80, tex[y, 20 + xs + 13], tex[y, 20 + xs + 6])
    m = _binocular_agent().disparity_map(left, right, step=8, disparity_range=(0, 16), threshold=0.0)
    assert m.disparity.shape == (h, w) and m.info["method"] == "patch"
    assert np.isfinite(m.disparity).all()  # threshold 0 and extended border cells: every pixel has a value
    inner = np.abs(np.arange(w) - 80) > 12
    ok = np.abs(m.disparity - gt)[:, inner & (np.arange(w) > 16)]
    assert np.median(ok) < 0.3 and (ok > 1).mean() < 0.05
    # the left border cells (x − d < 0: not seen by the right eye) fail the left-right check
    assert (m.grid_confidence[:, 0] == 0).mean() > 0.5
    # the cells whose 16 px support straddles the depth edge (a 7 px jump) are rejected, those far from it are not
    near_edge = np.abs(m.grid_x + 0.5 - 80) < 8
    assert (m.grid_confidence[:, near_edge] == 0).all()
    far = (np.abs(m.grid_x - 80) > 28) & (m.grid_x > 24)
    assert (m.grid_confidence[1:-1, far] > 0).mean() > 0.9
    m3 = _binocular_agent().patch_map(left, right, step=8, disparity_range=(0, 16), threshold=0.0, edge_jump=None)
    assert (m3.grid_confidence[:, near_edge] > 0).mean() > 0.5
    m2 = _binocular_agent().disparity_map(left, right, step=8, disparity_range=(0, 16))
    assert m2.threshold > 0 and np.isnan(m2.disparity[:, :4]).mean() > 0.5


def test_depth_edges_flag_the_cells_within_the_radius_of_a_jump():
    from motionparallax.depth.disparity import depth_edges

    d = np.full((5, 9), 10.0)
    d[:, 5:] = 20.0  # a depth edge between columns 4 and 5
    d[:, 7] += 2.0  # a slope of 2 px: under the jump
    e = depth_edges(d, 2, 3.0)
    assert e[:, 3:7].all() and not e[:, :3].any()  # two cells either side of the edge
    assert not e[:, 7:].any()  # the 2 px slope is no edge; the right border is edge-padded, not wrapped
    assert not depth_edges(d, 2, 15.0).any() and not depth_edges(np.full((3, 3), 4.0), 1, 0.5).any()


def test_box_of_n_patches():
    from motionparallax.depth.disparity import box

    c = torch.arange(16.0).view(1, 4, 4)
    b = box(c, 3)
    assert b.shape == c.shape and b[0, 0, 0].item() == pytest.approx(c[0, :3, :3].mean().item())
    assert b[0, 3, 3].item() == pytest.approx(15.0)  # edge-padded
    assert torch.equal(box(c, 1), c)


def test_interpolation_is_bilinear_between_kept_cells_and_never_across_an_edge():
    from motionparallax.depth.disparity import _interpolate

    xs, ys = np.array([4.0, 8.0, 12.0, 16.0]), np.array([4.0, 8.0, 12.0])
    gd = np.tile(np.array([1.0, 1.5, 2.0, 9.0], np.float32), (3, 1))  # a slope, then a jump
    kept = np.ones_like(gd, bool)
    kept[2, 0] = False
    gc = kept.astype(np.float32)
    near, _ = _dense(gd, gc, xs, ys, (16, 20), 4, 0.5, extend=True)
    d = _interpolate(gd, kept, xs, ys, near, 1.0)
    assert d[5, 6] == pytest.approx(1.25) and d[4, 10] == pytest.approx(1.75)  # between agreeing cells
    assert d[5, 14] == near[5, 14] and d[5, 14] in (2.0, 9.0)  # 2 | 9: no blend across the jump
    assert d[9, 5] == near[9, 5] == 1.0  # next to the rejected cell: its nearest cell's estimate, not 1.06
    assert np.isnan(d[12, 3])  # the rejected cell's own pixels stay empty


def test_patch_map_interpolation_follows_a_slanted_plane():
    import cv2

    rng = np.random.default_rng(5)
    h, w = 96, 192
    tex = cv2.GaussianBlur(rng.uniform(0, 1, (h, w + 60)).astype(np.float32), (0, 0), 1.5)
    xs = np.arange(w, dtype=np.float64)
    gt = np.broadcast_to((4.0 + 0.05 * xs)[None], (h, w))  # d = 4 … 13.6 px
    left = tex[:, 30 : 30 + w]
    src = (xs + 4.0) / (1 - 0.05)  # right(x − d(x)) = left(x)
    right = np.stack([np.interp(src + 30, np.arange(w + 60), tex[y]) for y in range(h)]).astype(np.float32)
    agent = _binocular_agent()
    err = {}
    for interp in (True, False):
        m = agent.patch_map(left, right, step=8, disparity_range=(0, 20), threshold=0.0, interpolate=interp)
        err[interp] = np.abs(m.disparity - gt)[:, 24:-8]
    assert m.info["lattice"] == 4 and m.info["support"] == 16 and m.grid_x[1] - m.grid_x[0] == 4
    assert np.nanmean(err[True]) < 0.15 and np.nanmean(err[True]) < 0.85 * np.nanmean(err[False])
    assert m.info["not_edge"] == 1.0  # a plane has no depth edge


@pytest.mark.parametrize(
    "overrides,error,match",
    [
        (["frames=/nonexistent/dir/*.png"], "ImageError", "no file matches"),
        (["frames=/tmp/*.png", "left=a.png", "right=b.png"], "ConfigError", "not both"),
        ([], "ConfigError", "give left=L right=R"),
    ],
)
def test_depthmap_app_modes_refuse_unclear_input(tmp_path, overrides, error, match):
    """``mp-depthmap`` takes a stereo pair or a sweep's frames: neither, both, or a glob that matches nothing
    is one clear error before any checkpoint is read."""
    from hydra import compose, initialize_config_dir

    from motionparallax.apps.depthmap import run_depthmap
    from motionparallax.runtime.cli import CONF_DIR

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("depthmap", overrides=[f"checkpoint={tmp_path / 'none.pt'}", f"out={tmp_path / 'o'}", *overrides])
    with pytest.raises(Exception, match=match) as e:
        run_depthmap(cfg)
    assert type(e.value).__name__ == error
    assert not (tmp_path / "o").exists()
