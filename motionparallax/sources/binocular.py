"""A binocular head on a moving base: the views of every depth cue of one scene (the integrated task).

The head carries two eyes ``eye_baseline`` metres apart; its base steps sideways ``lateral_step`` metres
between frames (motion parallax) and forward ``forward_step`` metres between frames (looming), ``frames`` of
each.  One scene — planes from :mod:`motionparallax.sources.projection`, rendered exactly — gives three sets
of views:

* ``stereo``: the left and right eye at the start, at ``x = x₀ ∓ eye_baseline/2`` about the object's middle
  ``x₀``: an object at depth ``Z`` has the disparity ``x_left − x_right = f·B/Z``;
* ``lateral``: the left eye's sweep sideways, from ``x = 0`` in steps of ``lateral_step`` (the object's middle
  ``x₀`` is the sweep's middle, as :class:`~motionparallax.sources.projection.SweepGeometry`);
* ``forward``: the left eye moving forward along its optical axis from ``x = x₀`` (the object is centred on the
  focus of expansion): frame ``k`` sees every plane ``k·forward_step`` nearer.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from motionparallax.sources.projection import Camera, Plane, SweepGeometry, render, render_depth


@dataclass(frozen=True)
class HeadGeometry:
    """The head and its base's motion; ``sweep`` is the lateral sweep's :class:`SweepGeometry`."""

    camera: Camera
    eye_baseline: float = 0.065
    lateral_step: float = 0.10
    forward_step: float = 0.10
    frames: int = 5
    object_size: tuple[float, float] = (1.0, 0.75)
    background_depth: float = 4.0

    def __post_init__(self) -> None:
        for name in ("eye_baseline", "lateral_step", "forward_step"):
            if not getattr(self, name) > 0:
                raise ValueError(f"task.{name}={getattr(self, name)} must be > 0 (metres)")
        if self.frames < 2:
            raise ValueError(f"task.frames={self.frames}: a sweep needs at least 2 frames")

    @property
    def sweep(self) -> SweepGeometry:
        return SweepGeometry(
            self.camera, self.frames, self.lateral_step, tuple(self.object_size), float(self.background_depth)
        )

    @property
    def object_x(self) -> float:
        return self.sweep.object_x

    def disparity_px(self, depth: float) -> float:
        """The stereo disparity ``f·B/Z`` of a point at ``depth``."""
        return self.camera.focal_px * self.eye_baseline / depth

    def scene(self, texture: np.ndarray, bg_texture: np.ndarray, depth: float, object_size=None) -> list[Plane]:
        """The background and one board (``object_size``, default the head's) at ``depth`` before it; the
        background covers every view of every cue."""
        geom = self.sweep if object_size is None else replace(self.sweep, object_size=tuple(object_size))
        bg, board = geom.scene(texture, bg_texture, depth)
        margin = self.eye_baseline + self.lateral_step  # the stereo eyes stand beyond the lateral sweep's ends
        w, h = bg.size
        return [Plane(bg.texture, (w + 2 * margin, h), bg.center, bg.depth), board]

    def stereo(self, planes: list[Plane]) -> tuple[np.ndarray, np.ndarray]:
        """The left and right eye's frames, ``(H, W)`` float32 each."""
        half = self.eye_baseline / 2.0
        return render(self.camera, planes, self.object_x - half), render(self.camera, planes, self.object_x + half)

    def lateral(self, planes: list[Plane]) -> np.ndarray:
        """``(frames, H, W)``: the left eye's sideways sweep."""
        return np.stack([render(self.camera, planes, k * self.lateral_step) for k in range(self.frames)])

    def forward(self, planes: list[Plane]) -> np.ndarray:
        """``(frames, H, W)``: the left eye moving forward, centred on the object."""
        return np.stack([render(self.camera, self.nearer(planes, k), self.object_x) for k in range(self.frames)])

    def nearer(self, planes: list[Plane], k: int) -> list[Plane]:
        """The planes as frame ``k`` of the forward motion sees them: ``k·forward_step`` nearer."""
        dz = k * self.forward_step
        if any(not p.depth - dz > 0 for p in planes):
            raise ValueError(
                f"frame {k} of the forward motion ({dz:g} m) reaches a plane: keep frames·forward_step below the depth"
            )
        return [replace(p, depth=p.depth - dz) for p in planes]

    def forward_depth(self, planes: list[Plane], k: int) -> np.ndarray:
        """Ground truth of :meth:`forward`'s frame ``k`` (depth from that frame's camera)."""
        return render_depth(self.camera, self.nearer(planes, k), self.object_x)
