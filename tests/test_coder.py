import numpy as np
import pytest
import torch

from motionparallax.coding.coder import (
    MultiScaleCoder,
    SparseCoder,
    matching_pursuit,
    pooled_activity,
    reconstruction_error,
)


def plain_mp(x: np.ndarray, d: np.ndarray, k: int):
    """Textbook matching pursuit on the residual, float64, one signal at a time."""
    coefs = np.zeros((x.shape[0], d.shape[0]))
    res = x.astype(np.float64).copy()
    for i in range(x.shape[0]):
        for _ in range(k):
            c = d @ res[i]
            j = int(np.argmax(np.abs(c)))
            coefs[i, j] += c[j]
            res[i] -= c[j] * d[j]
    return coefs, res


def test_mp_matches_plain_reference():
    g = torch.Generator().manual_seed(0)
    coder = SparseCoder(n_atoms=288, atom_dim=128, k=10, generator=g)
    x = torch.randn(2, 3, 40, 128, generator=g)
    code = coder(x)
    assert code.coefficients.shape == (2, 3, 40, 288)
    assert code.residual.shape == (2, 3, 40, 128)
    assert code.error.shape == (2, 3)
    ref_c, ref_r = plain_mp(x.reshape(-1, 128).double().numpy(), coder.dictionary.double().numpy(), 10)
    np.testing.assert_allclose(code.coefficients.reshape(-1, 288).numpy(), ref_c, atol=1e-5)
    np.testing.assert_allclose(code.residual.reshape(-1, 128).numpy(), ref_r, atol=1e-5)
    assert ((code.coefficients != 0).sum(-1) <= 10).all()


def test_repicked_atom_accumulates():
    # Two nearly parallel atoms: plain MP picks the first one twice; the coefficient must be the sum.
    d = torch.tensor([[1.0, 0.0], [0.6, 0.8]])
    x = torch.tensor([[1.0, 0.3]])
    coef, res = matching_pursuit(x, d, k=3)
    ref_c, ref_r = plain_mp(x.numpy(), d.numpy(), 3)
    np.testing.assert_allclose(coef.numpy(), ref_c, atol=1e-6)
    np.testing.assert_allclose(res.numpy(), ref_r, atol=1e-6)
    assert (ref_c != 0).sum() < 3  # an atom was picked twice


def test_error_is_eq_2_3():
    x = torch.randn(5, 7, 128)
    r = torch.randn(5, 7, 128)
    e = reconstruction_error(x, r)
    expect = ((r**2).sum(-1) / (x**2).sum(-1)).mean(-1)
    torch.testing.assert_close(e, expect)


def test_learning_step_is_the_gradient_of_the_error_and_atoms_stay_unit_norm():
    g = torch.Generator().manual_seed(1)
    coder = SparseCoder(n_atoms=32, atom_dim=16, k=3, lr=0.1, generator=g)
    x = torch.randn(4, 20, 16, generator=g)
    code = coder(x)
    phi = coder.dictionary.clone().requires_grad_(True)
    err = reconstruction_error(x, x - code.coefficients @ phi).mean()
    (grad,) = torch.autograd.grad(err, phi)
    expect = phi.detach() - 0.1 * grad
    expect = expect / expect.norm(dim=1, keepdim=True)
    coder.learn(x, code)
    torch.testing.assert_close(coder.dictionary, expect, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(coder.dictionary.norm(dim=1), torch.ones(32))
    torch.testing.assert_close(coder.gram, coder.dictionary @ coder.dictionary.T)


def test_dictionary_learns_structured_patches():
    # Patches drawn from a low-dimensional family: the error on a fixed set must fall as the coder learns.
    g = torch.Generator().manual_seed(2)
    basis = torch.randn(6, 64, generator=g)
    data = torch.randn(400, 6, generator=g) @ basis
    data = data / data.norm(dim=-1, keepdim=True)
    coder = SparseCoder(n_atoms=48, atom_dim=64, k=2, lr=0.5, generator=g)
    before = coder(data).error.item()
    for _ in range(200):
        batch = data[torch.randint(400, (64,), generator=g)]
        coder.learn(batch, coder(batch))
    after = coder(data).error.item()
    assert after < 0.5 * before, (before, after)
    torch.testing.assert_close(coder.dictionary.norm(dim=1), torch.ones(48))


def test_state_dict_roundtrip_restores_gram_and_rejects_bad_k():
    a = SparseCoder(n_atoms=20, atom_dim=8, k=2)
    b = SparseCoder(n_atoms=20, atom_dim=8, k=2)
    b.load_state_dict(a.state_dict())
    torch.testing.assert_close(b.gram, a.dictionary @ a.dictionary.T)
    assert "dictionary" in a.state_dict() and "gram" not in a.state_dict()
    with pytest.raises(ValueError, match="coder.k=30"):
        SparseCoder(n_atoms=20, atom_dim=8, k=30)


def test_multiscale_and_pooled_activity():
    m = MultiScaleCoder(["coarse", "fine"], n_atoms=16, atom_dim=8, k=2)
    x = {"coarse": torch.randn(3, 5, 8), "fine": torch.randn(3, 9, 8)}
    codes = m(x)
    assert codes["coarse"].coefficients.shape == (3, 5, 16) and codes["fine"].coefficients.shape == (3, 9, 16)
    f = pooled_activity(codes["fine"].coefficients)
    torch.testing.assert_close(f, (codes["fine"].coefficients ** 2).sum(1))
    assert not torch.equal(m.coders["coarse"].dictionary, m.coders["fine"].dictionary)
