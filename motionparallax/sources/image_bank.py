"""A bank of grey images on one device, from which batched, sub-pixel views are cropped.

Images of different sizes are padded into one ``(n, H_max, W_max)`` tensor; each image's own size is
kept so that window centres are only drawn where the whole window, plus the largest horizontal shift,
lies inside that image.
"""

from __future__ import annotations

import numpy as np
import torch

from motionparallax.sources.images import ImageError, check_size


def min_width(view: int, margin: float) -> int:
    """Narrowest image that fits a ``view`` px window shifted by up to ``margin`` px either way (plus the
    extra column of sub-pixel interpolation)."""
    return int(view) + 2 * int(np.ceil(margin)) + 2


class ImageBank:
    """Args:
    images: grey float32 ``(H, W)`` arrays in [0, 1].
    view: side of the square views that will be cropped.
    margin: the largest horizontal shift (px) a view may be displaced by, on either side.
    device: where the bank lives.
    """

    def __init__(self, images: list[np.ndarray], view: int, margin: float, device: torch.device | str = "cpu") -> None:
        if not images:
            raise ImageError("no images given")
        self.view, self.margin = int(view), float(margin)
        need_w = min_width(self.view, self.margin)
        for i, img in enumerate(images):
            check_size(img, self.view, need_w, f"image {i}")
        h = max(im.shape[0] for im in images)
        w = max(im.shape[1] for im in images)
        bank = np.zeros((len(images), h, w), np.float32)
        for i, im in enumerate(images):
            bank[i, : im.shape[0], : im.shape[1]] = im
        self.images = torch.from_numpy(bank).to(device)
        self.heights = torch.tensor([im.shape[0] for im in images], device=device)
        self.widths = torch.tensor([im.shape[1] for im in images], device=device)

    def __len__(self) -> int:
        return self.images.shape[0]

    def sample_origins(
        self, index: torch.Tensor, random: bool, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Top-left corner ``(x0, y0)`` of the unshifted view for each image index: centred, or uniform
        over the positions that leave room for ``margin`` on both sides."""
        lo = int(np.ceil(self.margin)) + 1
        x_hi = self.widths[index] - self.view - lo  # inclusive range [lo, x_hi]
        y_hi = self.heights[index] - self.view
        if not random:
            return (self.widths[index] - self.view) // 2, (self.heights[index] - self.view) // 2
        u = torch.rand(index.shape[0], 2, generator=generator, device=self.images.device)
        x0 = lo + (u[:, 0] * (x_hi - lo + 1).to(u.dtype)).long().clamp_max(x_hi - lo)
        y0 = (u[:, 1] * (y_hi + 1).to(u.dtype)).long().clamp_max(y_hi)
        return x0, y0

    def crop(
        self,
        index: torch.Tensor,
        x0: torch.Tensor,
        y0: torch.Tensor,
        shift: torch.Tensor | None = None,
        out: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``(B, view, view)`` views at ``x0 + shift`` (shift may be fractional), ``y0`` (``out``: see
        :func:`crop_views`)."""
        x = x0.to(self.images.dtype) if shift is None else x0.to(self.images.dtype) + shift.to(self.images.dtype)
        return crop_views(self.images, index, x, y0, self.view, out)


def crop_views(
    images: torch.Tensor,
    index: torch.Tensor,
    x0: torch.Tensor,
    y0: torch.Tensor,
    size: int,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """Crop ``(B, size, size)`` views from a bank of grey images, sub-pixel in x.

    Args:
        images: ``(n, H, W)`` float image bank.
        index: ``(B,)`` long, which image each view comes from.
        x0: ``(B,)`` float left edge of each view; fractional parts are linearly interpolated.
        y0: ``(B,)`` long top edge.
        size: side of the view.
        out: a buffer a faster implementation may write into (the native crop of
            :mod:`motionparallax.accel.modules`, reused across steps by the envs); this one ignores it.
    """
    xf = torch.floor(x0)
    frac = (x0 - xf).to(images.dtype).view(-1, 1, 1)
    # Every (size+1)-wide row segment of the bank is a strided view (no copy); indexing it with one
    # (image, row, column) triple per output row copies whole contiguous segments.
    segments = images.unfold(2, size + 1, 1)  # (n, H, W − size, size + 1)
    rows = y0.long().view(-1, 1) + torch.arange(size, device=images.device)  # (B, size)
    block = segments[index.view(-1, 1), rows, xf.long().view(-1, 1)]  # (B, size, size + 1)
    return torch.lerp(block[..., :size], block[..., 1:], frac)


def crop_scaled_views(
    images: torch.Tensor,
    index: torch.Tensor,
    cx: torch.Tensor,
    cy: torch.Tensor,
    scale: torch.Tensor,
    about: tuple[float, float],
    size: int,
) -> torch.Tensor:
    """``(B, size, size)`` views resampled bilinearly from a bank of grey images, scaled about a point.

    View pixel ``j`` (``0 … size−1``, along each axis) is read at ``a + s·(c − size/2 + j − a)``: the window at
    ``c`` (as :func:`crop_views` places one: its pixels ``c − size/2 … c + size/2 − 1``) scaled by ``s`` about ``a``
    (the looming task's focus of expansion).  With ``s = 1`` and integer ``c`` it is the plain crop.  Samples
    outside the image read its border.  ``cx``, ``cy``, ``scale``: ``(B,)`` float; ``about``: ``(x, y)`` px.  No
    antialiasing: the scales this is used for stay within 0.8–1.25, where bilinear resampling loses little.
    """
    n, h, w = images.shape
    dev, dt = images.device, images.dtype
    d = torch.arange(size, device=dev, dtype=torch.float32) - size / 2.0
    s = scale.to(dev, torch.float32).view(-1, 1)
    ax, ay = float(about[0]), float(about[1])
    xs = ax + s * (cx.to(dev, torch.float32).view(-1, 1) + d - ax)  # (B, size)
    ys = ay + s * (cy.to(dev, torch.float32).view(-1, 1) + d - ay)
    xs, ys = xs.clamp(0, w - 1), ys.clamp(0, h - 1)
    x0, y0 = xs.floor().clamp(max=w - 2).long(), ys.floor().clamp(max=h - 2).long()
    fx, fy = (xs - x0).to(dt), (ys - y0).to(dt)
    i = index.to(dev).long().view(-1, 1, 1)
    r, c = y0.unsqueeze(2), x0.unsqueeze(1)  # (B, size, 1), (B, 1, size)
    top = torch.lerp(images[i, r, c], images[i, r, c + 1], fx.unsqueeze(1))
    bottom = torch.lerp(images[i, r + 1, c], images[i, r + 1, c + 1], fx.unsqueeze(1))
    return torch.lerp(top, bottom, fy.unsqueeze(2))
