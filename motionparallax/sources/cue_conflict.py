"""The cue-conflict set: scenes where single depth cues are blind or weak (thesis, open question 4.3.2).

Each case is an object texture, the object's size and its depth, made reproducibly from a seed and a set of
photographs (the evaluation's, never the training set).  The classes:

``photo``
    the photograph itself: every cue sees it.
``horizontal``
    horizontal structure only — every row is constant, the texture varies along y alone — so a horizontal
    disparity or a lateral step changes nothing on the object (stereo and motion parallax are blind);
    moving forward still expands it vertically (looming sees it).
``bars``
    periodic vertical bars (a square wave across x, period ``bar_period_m`` on the object): a match one period
    off looks as good as the true one for the lateral cues.
``low_contrast``
    the photograph at ``low_contrast`` of its contrast about its mean.
``small``
    the photograph on a small board (``small_size``): the retina's windows see mostly background.
``near``, ``far``
    the photograph at the near or far end of the depth range (the last ``end_band`` metres of it).

Every class but ``near``/``far`` draws its depth uniformly from the whole range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from motionparallax.sources.projection import crop_to_aspect

CLASSES = ("photo", "horizontal", "bars", "low_contrast", "small", "near", "far")


@dataclass(frozen=True)
class ConflictCase:
    """One scene of the set: ``texture`` (grey float32 in [0, 1]) on a board of ``object_size`` (w, h) metres at
    ``depth`` metres; ``klass`` is its class name, ``photo`` the index of the photograph it was made from."""

    klass: str
    texture: np.ndarray
    object_size: tuple[float, float]
    depth: float
    photo: int


def horizontal_structure(img: np.ndarray) -> np.ndarray:
    """``img``'s most varied column, repeated across x: the texture varies along y only."""
    col = img[:, int(np.argmax(img.std(axis=0)))]
    return np.repeat(col[:, None], img.shape[1], axis=1).astype(np.float32)


def vertical_bars(width: int, height: int, periods: float, phase: float) -> np.ndarray:
    """A ``height × width`` square wave across x with ``periods`` periods, values 0.2 / 0.8."""
    x = (np.arange(width) + 0.5) / width * periods + phase
    row = np.where((x % 1.0) < 0.5, 0.8, 0.2).astype(np.float32)
    return np.repeat(row[None, :], height, axis=0)


def reduce_contrast(img: np.ndarray, factor: float) -> np.ndarray:
    m = float(img.mean())
    return (m + factor * (img - m)).astype(np.float32)


def cue_conflict_set(
    images: list[np.ndarray],
    *,
    per_class: int,
    depth_range: tuple[float, float],
    object_size: tuple[float, float],
    seed: int,
    classes=CLASSES,
    bar_period_m: float = 0.03,
    low_contrast: float = 0.1,
    small_size: tuple[float, float] = (0.25, 0.1875),
    end_band: float = 0.1,
) -> list[ConflictCase]:
    """``per_class`` cases of each of ``classes`` (in that order), the same for the same arguments."""
    unknown = [c for c in classes if c not in CLASSES]
    if unknown:
        raise ValueError(f"cue-conflict classes {unknown} unknown: choose from {list(CLASSES)}")
    if not images:
        raise ValueError("the cue-conflict set needs photographs: give data.images (a folder)")
    lo, hi = (float(v) for v in depth_range)
    if not 0 < lo < hi:
        raise ValueError(f"depth range {depth_range}: need 0 < near < far (metres)")
    if per_class < 1:
        raise ValueError(f"per_class={per_class}: need at least one case per class")
    rng = np.random.default_rng(seed)
    w, h = (float(v) for v in object_size)
    cases = []
    for klass in classes:
        for _ in range(per_class):
            i = int(rng.integers(len(images)))
            size = small_size if klass == "small" else (w, h)
            tex = crop_to_aspect(images[i], size[0] / size[1], rng)
            if klass == "horizontal":
                tex = horizontal_structure(tex)
            elif klass == "bars":
                tex = vertical_bars(tex.shape[1], tex.shape[0], size[0] / bar_period_m, float(rng.uniform()))
            elif klass == "low_contrast":
                tex = reduce_contrast(tex, low_contrast)
            if klass == "near":
                depth = float(rng.uniform(lo, min(lo + end_band, hi)))
            elif klass == "far":
                depth = float(rng.uniform(max(hi - end_band, lo), hi))
            else:
                depth = float(rng.uniform(lo, hi))
            cases.append(ConflictCase(klass, np.ascontiguousarray(tex, np.float32), tuple(size), depth, i))
    return cases
