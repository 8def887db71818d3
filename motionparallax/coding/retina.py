"""Retina: windows → Gaussian pyramid → 8×8 patches → normalised left|right vectors (thesis 2.2, 2.4.1).

For each scale a centred sub-window of the eye's view is reduced by a Gaussian pyramid (the 5-tap
``[1 4 6 4 1]/16`` kernel with reflect-101 borders, the same arithmetic as OpenCV's ``pyrDown``,
applied as two small matmuls per scale so that it is batched and runs on any device), cut into patches with
``torch.nn.functional.unfold``, and each monocular patch is shifted to zero mean and scaled to unit
norm.  The two eyes' patches are concatenated into ``2·patch²``-dimensional vectors (left first).

This module is the reference (torch ops, any device); the native patch pass and crops are
:class:`~motionparallax.accel.modules.NativeRetina`, which :mod:`motionparallax.accel` registers behind the
same interface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from motionparallax.sources.image_bank import crop_scaled_views, crop_views

_EPS = 1e-8


@dataclass(frozen=True)
class ScaleSpec:
    """One scale of the retina.

    window: side of the square window in px (coarse 128, fine 80).
    downsample: pyramid reduction factor, a power of two (coarse 8, fine 2).
    stride: patch stride on the reduced image (coarse 1, fine 4).
    patch: patch side (8).
    """

    window: int
    downsample: int
    stride: int
    patch: int = 8

    def __post_init__(self) -> None:
        if self.downsample < 1 or self.downsample & (self.downsample - 1):
            raise ValueError(f"retina downsample={self.downsample} must be a power of two (1, 2, 4, 8, ...)")
        if self.window % self.downsample:
            raise ValueError(f"retina window={self.window} must be divisible by downsample={self.downsample}")
        if self.reduced < self.patch:
            raise ValueError(
                f"retina window={self.window} reduced ×{self.downsample} is {self.reduced} px, "
                f"smaller than the {self.patch} px patch: enlarge the window or lower downsample"
            )
        if self.stride < 1:
            raise ValueError(f"retina stride={self.stride} must be ≥ 1")

    @property
    def levels(self) -> int:
        return int(math.log2(self.downsample))

    @property
    def reduced(self) -> int:
        return self.window // self.downsample

    @property
    def per_side(self) -> int:
        return (self.reduced - self.patch) // self.stride + 1

    @property
    def n_patches(self) -> int:
        return self.per_side**2


COARSE = ScaleSpec(window=128, downsample=8, stride=1)
FINE = ScaleSpec(window=80, downsample=2, stride=4)


def pyr_down(x: torch.Tensor) -> torch.Tensor:
    """One Gaussian-pyramid reduction, equal to ``cv2.pyrDown``: ``(B, H, W)`` → ``(B, ⌈H/2⌉, ⌈W/2⌉)``."""
    k = torch.tensor([1.0, 4.0, 6.0, 4.0, 1.0], dtype=x.dtype, device=x.device) / 16.0
    y = F.pad(x.unsqueeze(1), (2, 2, 2, 2), mode="reflect")
    y = F.conv2d(y, k.view(1, 1, 1, 5), stride=(1, 2))
    y = F.conv2d(y, k.view(1, 1, 5, 1), stride=(2, 1))
    return y.squeeze(1)


def pyramid_matrix(n: int, levels: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """The linear map of ``levels`` successive :func:`pyr_down` steps along one axis of length ``n``.

    Each reduction is separable and linear, so a whole pyramid of a square window ``X`` is
    ``A X Aᵀ`` with this ``(n / 2^levels, n)`` matrix ``A`` — two small matmuls instead of
    ``2·levels`` convolutions, and exactly the same arithmetic up to rounding.
    """
    a = torch.eye(n, dtype=torch.float64)
    for _ in range(levels):
        a = _reduce_rows(a)
    return a.to(dtype=dtype, device=device)


def _reduce_rows(a: torch.Tensor) -> torch.Tensor:
    """Apply one 1-D pyrDown (5-tap kernel, reflect-101 border, stride 2) to the rows' index space."""
    n = a.shape[0]
    k = torch.tensor([1.0, 4.0, 6.0, 4.0, 1.0], dtype=a.dtype) / 16.0
    m = (n + 1) // 2
    r = torch.zeros(m, n, dtype=a.dtype)
    for i in range(m):
        for t in range(-2, 3):
            j = 2 * i + t
            if j < 0:
                j = -j
            elif j >= n:
                j = 2 * (n - 1) - j
            r[i, j] += k[t + 2]
    return r @ a


def normalize_patches(p: torch.Tensor) -> torch.Tensor:
    """Zero mean and unit norm along the last dim (a flat patch stays all zeros)."""
    p = p - p.mean(-1, keepdim=True)
    return p / (p.norm(dim=-1, keepdim=True) + _EPS)


class Retina(nn.Module):
    """Turns the two eyes' views into patch vectors for every scale.

    Args:
        scales: ``name -> ScaleSpec``; the order is kept.

    Shape:
        ``forward(left, right)``: two ``(B, S, S)`` grey views, ``S = max window`` (each scale takes
        its centred sub-window) → ``{name: (B, P_name, 2·patch²)}``.
    """

    def __init__(self, scales: dict[str, ScaleSpec] | None = None) -> None:
        super().__init__()
        self.scales = dict(scales or {"coarse": COARSE, "fine": FINE})
        if not self.scales:
            raise ValueError("the retina needs at least one scale")
        patches = {s.patch for s in self.scales.values()}
        if len(patches) != 1:
            raise ValueError(f"all scales must use one patch size, got {sorted(patches)}")
        self.patch = patches.pop()
        self.view_size = max(s.window for s in self.scales.values())
        for name, spec in self.scales.items():
            self.register_buffer(f"pyramid_{name}", pyramid_matrix(spec.window, spec.levels), persistent=False)

    @property
    def vector_dim(self) -> int:
        return 2 * self.patch**2

    def reduce(self, view: torch.Tensor, name: str) -> torch.Tensor:
        """``(B, S, S)`` views → ``(B, R, R)``: each one's centred window of scale ``name`` through its pyramid."""
        spec = self.scales[name]
        off = (view.shape[-1] - spec.window) // 2
        a = getattr(self, f"pyramid_{name}")
        return a @ view[..., off : off + spec.window, off : off + spec.window] @ a.T  # the whole pyramid

    def monocular(self, view: torch.Tensor, name: str) -> torch.Tensor:
        """``(B, S, S)`` view → ``(B, P, patch²)`` normalised patches of one eye at one scale."""
        spec = self.scales[name]
        cols = F.unfold(
            self.reduce(view, name).unsqueeze(1), kernel_size=spec.patch, stride=spec.stride
        )  # (B, patch², P)
        return normalize_patches(cols.transpose(1, 2))

    def binocular(self, both: torch.Tensor, name: str) -> torch.Tensor:
        """``(2B, S, S)`` views (B left, then B right) → ``(B, P, 2·patch²)`` left|right patch vectors of scale
        ``name``."""
        lp, rp = self.monocular(both, name).chunk(2, 0)
        return torch.cat([lp, rp], -1)

    def crop(
        self,
        images: torch.Tensor,
        index: torch.Tensor,
        x0: torch.Tensor,
        y0: torch.Tensor,
        out: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The retina's ``(V, S, S)`` views of a bank of ``(n, H, W)`` grey images: :func:`crop_views` at
        ``(x0, y0)`` (``x0`` float, sub-pixel) of images ``index``; ``out``: a buffer an implementation may
        reuse (this one ignores it)."""
        return crop_views(images, index, x0, y0, self.view_size, out)

    def crop_scaled(
        self,
        images: torch.Tensor,
        index: torch.Tensor,
        cx: torch.Tensor,
        cy: torch.Tensor,
        scale: torch.Tensor,
        about: tuple[float, float],
        out: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The retina's ``(V, S, S)`` views centred at ``(cx, cy)`` (float ``(V,)``) of images ``index``, scaled by
        ``scale`` about ``about`` (forward motion's second window): :func:`crop_scaled_views`; ``out``: a buffer an
        implementation may reuse (this one ignores it)."""
        return crop_scaled_views(images, index, cx, cy, scale, about, self.view_size)

    def forward(self, left: torch.Tensor, right: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """``left``, ``right``: ``(B, S, S)`` views; or ``left`` alone, ``(2B, S, S)``: the B left views
        then the B right views stacked (as :func:`crop_views` makes them in one call, saving a copy)."""
        if right is None:
            both = left
            if both.dim() != 3 or both.shape[0] % 2 or both.shape[-2:] != (self.view_size, self.view_size):
                raise ValueError(
                    f"stacked views must be (2B, {self.view_size}, {self.view_size}); got {tuple(both.shape)}"
                )
        else:
            if left.shape != right.shape or left.shape[-1] != self.view_size or left.shape[-2] != self.view_size:
                raise ValueError(
                    f"views must both be (B, {self.view_size}, {self.view_size}); got {tuple(left.shape)} "
                    f"and {tuple(right.shape)}"
                )
            both = torch.cat([left, right], 0)  # both eyes go through the pyramid in one batch
        return {name: self.binocular(both, name) for name in self.scales}
