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
