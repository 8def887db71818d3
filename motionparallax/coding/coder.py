"""Sparse coder: matching pursuit over a learnable unit-norm dictionary (thesis section 2.2).

The dictionary ``Φ`` holds ``N`` atoms of dimension ``D`` (default 288 atoms of 128 = two 8×8 patches,
left|right).  Encoding is plain matching pursuit with ``k`` picks, written in the Gram-matrix form:
the correlations ``c = XΦᵀ`` are computed once, then each pick takes the atom of largest ``|c|`` per
patch, adds ``c_k`` to that atom's coefficient (an atom picked twice accumulates) and removes the
pick from the correlations with one row of ``G = ΦΦᵀ``.  The residual ``X − AΦ`` is formed once at the
end.  Learning is one gradient step on the reconstruction error of eq. 2.3, then the atoms are
renormalised to unit length.

This module is the reference: plain torch ops on any device.  Faster implementations of the same
interface (the C kernel's :class:`~motionparallax.accel.modules.NativeSparseCoder`) are registered in
:mod:`motionparallax.accel`, which the config factory applies; a coder built here by hand runs these ops.
"""

from __future__ import annotations

import torch
from torch import nn

_EPS = 1e-8


class SparseCode:
    """Result of :meth:`SparseCoder.forward`.

    Shapes (``*B`` any leading batch dims, ``P`` patches, ``N`` atoms, ``D`` patch dimension):
        coefficients: ``(*B, P, N)``, at most ``k`` non-zeros per patch.
        residual: ``(*B, P, D)``, ``x − coefficients @ Φ``.
        error: ``(*B,)``, eq. 2.3: mean over patches of ``‖residual‖² / ‖x‖²``.
        pooled: ``(*B, N)``, eq. 2.2: the pooled activity ``Σ_p a_pn²`` (built from the coefficients on
        first access when not given).

    An implementation that keeps the picks in a sparse form (a subclass) builds the dense tensors on
    first access instead (training reads only ``error`` and ``pooled``).
    """

    __slots__ = ("_coefficients", "_residual", "error", "_pooled")

    def __init__(
        self,
        coefficients: torch.Tensor | None,
        residual: torch.Tensor | None,
        error: torch.Tensor,
        pooled: torch.Tensor | None = None,
    ) -> None:
        self._coefficients, self._residual, self.error, self._pooled = coefficients, residual, error, pooled

    @property
    def coefficients(self) -> torch.Tensor:
        return self._coefficients

    @property
    def residual(self) -> torch.Tensor:
        return self._residual

    @property
    def pooled(self) -> torch.Tensor:
        if self._pooled is None:
            self._pooled = pooled_activity(self.coefficients)
        return self._pooled


def matching_pursuit(
    x: torch.Tensor,
    dictionary: torch.Tensor,
    k: int,
    gram: torch.Tensor | None = None,
    corr: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Matching pursuit with ``k`` picks, batched over every leading dim of ``x`` (whole-tensor ops; any device).

    Args:
        x: ``(..., D)`` signals.
        dictionary: ``(N, D)`` unit-norm atoms.
        k: number of picks.
        gram: ``(N, N)`` ``ΦΦᵀ``; computed when not given.
        corr: ``(..., N)`` ``x Φᵀ`` where the caller has it already (a cost volume whose patches share one half
            across shifts computes it from the halves); used as the pursuit's working buffer, so overwritten.

    Returns:
        ``(coefficients (..., N), residual (..., D))``.
    """
    if gram is None:
        gram = dictionary @ dictionary.T
    lead = x.shape[:-1]
    flat = x.reshape(-1, x.shape[-1])
    corr = flat @ dictionary.T if corr is None else corr.reshape(flat.shape[0], -1)  # (M, N)
    coef = torch.zeros_like(corr)
    mag = torch.empty_like(corr)
    rows = torch.empty_like(corr)
    for _ in range(k):
        torch.abs(corr, out=mag)
        idx = mag.max(dim=-1, keepdim=True).indices  # (M, 1) the best atom of each patch
        c = corr.gather(-1, idx)  # (M, 1) its correlation = the coefficient to add
        coef.scatter_add_(-1, idx, c)
        torch.index_select(gram, 0, idx.view(-1), out=rows)
        corr.addcmul_(c, rows, value=-1.0)  # correlations of the new residual
    residual = flat - coef @ dictionary
    return coef.reshape(*lead, -1), residual.reshape(*lead, -1)


class SparseCoder(nn.Module):
    """Matching-pursuit sparse coder with a learnable unit-norm dictionary.

    Args:
        n_atoms: number of atoms ``N`` (thesis: 288).
        atom_dim: dimension ``D`` of an atom (thesis: 128, two 8×8 patches).
        k: non-zero picks per patch (thesis: 10).
        lr: learning rate ``η`` of the dictionary's gradient step.
        generator: optional RNG for the random initial dictionary.

    Shape:
        input ``x``: ``(*B, P, D)``; output: :class:`SparseCode`.
    """

    def __init__(
        self,
        n_atoms: int = 288,
        atom_dim: int = 128,
        k: int = 10,
        lr: float = 0.5,
        *,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if not 1 <= k <= n_atoms:
            raise ValueError(f"coder.k={k} must lie in [1, n_atoms={n_atoms}]: lower k or raise n_atoms")
        self.n_atoms, self.atom_dim, self.k, self.lr = n_atoms, atom_dim, k, float(lr)
        phi = torch.randn(n_atoms, atom_dim, generator=generator)
        self.register_buffer("dictionary", phi / phi.norm(dim=1, keepdim=True))
        self.register_buffer("gram", self.dictionary @ self.dictionary.T, persistent=False)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self.gram = self.dictionary @ self.dictionary.T

    def _apply(self, fn, recurse=True):  # keep the Gram matrix on the dictionary's device/dtype
        out = super()._apply(fn, recurse)
        self.gram = self.dictionary @ self.dictionary.T
        return out

    def forward(self, x: torch.Tensor, corr: torch.Tensor | None = None) -> SparseCode:
        """The code of ``x``; ``corr``: ``x Φᵀ`` if the caller has it (overwritten, see :func:`matching_pursuit`)."""
        if x.shape[-1] != self.atom_dim:
            raise ValueError(f"patch vectors have dimension {x.shape[-1]}, the coder expects {self.atom_dim}")
        coef, residual = matching_pursuit(x, self.dictionary, self.k, self.gram, corr)
        return SparseCode(coef, residual, reconstruction_error(x, residual))

    @torch.no_grad()
    def learn(self, x: torch.Tensor, code: SparseCode) -> None:
        """One gradient-descent step on the mean reconstruction error (eq. 2.3), then renormalise.

        The gradient of ``e = 1/P Σ_i ‖x_i − a_iΦ‖² / ‖x_i‖²`` with respect to ``Φ`` is
        ``−2/P Σ_i a_iᵀ r_i / ‖x_i‖²``; it is averaged over every leading batch dim.
        """
        scale = 1.0 / (x.pow(2).sum(-1, keepdim=True) + _EPS)  # (*B, P, 1)
        a = code.coefficients.reshape(-1, self.n_atoms)
        r = (code.residual * scale).reshape(-1, self.atom_dim)
        grad = -2.0 * (a.T @ r) / a.shape[0]
        self.dictionary.sub_(self.lr * grad)
        self.normalize_atoms()

    @torch.no_grad()
    def normalize_atoms(self) -> None:
        self.dictionary.div_(self.dictionary.norm(dim=1, keepdim=True).clamp_min(_EPS))
        self._refresh_gram()

    def _gram_fits(self) -> bool:
        return (
            self.gram.shape == (self.n_atoms, self.n_atoms)
            and self.gram.dtype == self.dictionary.dtype
            and self.gram.device == self.dictionary.device
            and self.gram.is_contiguous()
        )

    def _refresh_gram(self) -> None:
        """``G = ΦΦᵀ`` of the current atoms, into the existing buffer where it fits."""
        if self._gram_fits():
            torch.mm(self.dictionary, self.dictionary.T, out=self.gram)
        else:
            self.gram = self.dictionary @ self.dictionary.T


def reconstruction_error(x: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
    """Eq. 2.3: ``(*B, P, D)`` signals and residuals → ``(*B,)`` mean relative squared error."""
    return (residual.pow(2).sum(-1) / (x.pow(2).sum(-1) + _EPS)).mean(-1)


def pooled_activity(coefficients: torch.Tensor) -> torch.Tensor:
    """Eq. 2.2: ``(*B, P, N)`` coefficients → ``(*B, N)`` summed squared activity per atom."""
    return coefficients.pow(2).sum(-2)


class MultiScaleCoder(nn.Module):
    """One :class:`SparseCoder` per scale (thesis section 2.4.1), keyed by scale name.

    ``forward`` takes a mapping ``scale -> (*B, P_s, D)`` and returns ``scale -> SparseCode``.
    """

    def __init__(self, scales: list[str], **coder_kwargs) -> None:
        super().__init__()
        if not scales:
            raise ValueError("at least one scale is needed: set retina.scales")
        self.coders = nn.ModuleDict({s: SparseCoder(**coder_kwargs) for s in scales})

    @property
    def scales(self) -> list[str]:
        return list(self.coders.keys())

    def forward(self, patches: dict[str, torch.Tensor]) -> dict[str, SparseCode]:
        return {s: self.coders[s](patches[s]) for s in self.coders}

    @torch.no_grad()
    def learn(self, patches: dict[str, torch.Tensor], codes: dict[str, SparseCode]) -> None:
        for s, coder in self.coders.items():
            coder.learn(patches[s], codes[s])

    def code_views(
        self, retina, left: torch.Tensor, right: torch.Tensor | None, learn: bool, combine: str
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """What :func:`motionparallax.envs.vergence.encode_views` computes (retina → coder → learning step →
        pooled activity and errors), where an implementation does it in one call; None here: the modules'
        path runs (an accelerated coder of :mod:`motionparallax.accel` overrides it)."""
        return None

    def code_shared(
        self, retina, first: torch.Tensor, second: torch.Tensor, which: torch.Tensor, combine: str, prepared=None
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """What :func:`motionparallax.envs.vergence.encode_shared` computes (the pairs ``first[which[m]]`` with
        ``second[m]``, no learning), where an implementation shares each first view's work among its pairs
        (``prepared``: what :meth:`prepare_shared` returned for these first views); None here: the pairs are
        stacked and coded as any other (an accelerated coder overrides it)."""
        return None

    def prepare_shared(self, retina, first: torch.Tensor, combine: str):
        """The first views' part of :meth:`code_shared`, computed once for several calls with the same ``first``
        views and dictionaries; None here (nothing to share)."""
        return None
