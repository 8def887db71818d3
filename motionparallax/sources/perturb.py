"""Changes of the body (``perturb=<name> perturb.value=V``): what the world does to the agent's sensors, which the
agent is not told.

A perturbation changes how the scene reaches the eyes — the renderer's camera, the base's step, the eyes' distance,
the right eye's optics — and nothing the agent believes: its coders, policies, depth heads and the starting points
and ranges it derives from its task config stay as they were, so a stale depth head reads a changed body wrongly
until it is recalibrated (:mod:`motionparallax.apps.selfcal`).

======================  ===========================================  =========================================
``perturb=``            the change (``perturb.value``)               cues it invalidates
======================  ===========================================  =========================================
``lateral_step``        the base's sideways step, metres             motion parallax
``focal``               the lens' focal length × value               stereo, motion parallax (not looming)
``eye_baseline``        the distance between the eyes, metres        stereo
``blur``                the right eye blurred, Gaussian σ in px      the stereo fixation (coder and policy)
``misalign``            the right eye's image moved down, px         the stereo fixation (coder and policy)
======================  ===========================================  =========================================
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from motionparallax.sources.projection import Camera, SweepGeometry

# name → (check of the value, what it needs)
KINDS = {
    "none": (lambda v: v is None, "null"),
    "lateral_step": (lambda v: 0 < v <= 1.0, "the sideways step in metres, in (0, 1]"),
    "focal": (lambda v: 0.25 <= v <= 4.0, "the factor on the focal length, in [0.25, 4]"),
    "eye_baseline": (lambda v: 0 < v <= 0.5, "the distance between the eyes in metres, in (0, 0.5]"),
    "blur": (lambda v: 0 < v <= 10.0, "the blur's σ in px, in (0, 10]"),
    "misalign": (lambda v: 0 < abs(v) <= 8.0, "the vertical offset in px, 0 < |value| ≤ 8"),
}
EYE_DEFECTS = ("blur", "misalign")


def gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """``image`` (``(H, W)`` or ``(N, H, W)``) blurred by a Gaussian of ``sigma`` px (edges reflected), float32."""
    img = np.ascontiguousarray(image, dtype=np.float32)
    if img.ndim == 3:
        return np.stack([gaussian_blur(im, sigma) for im in img])
    return cv2.GaussianBlur(img, (0, 0), float(sigma), borderType=cv2.BORDER_REFLECT)


class PerturbationError(ValueError):
    """A ``perturb`` setting that names no change or gives it an impossible size."""


@dataclass(frozen=True)
class Perturbation:
    """One change of the body: ``name`` (a key of :data:`KINDS`) and its size ``value``."""

    name: str = "none"
    value: float | None = None

    def __post_init__(self) -> None:
        if self.name not in KINDS:
            raise PerturbationError(f"perturb={self.name!r}: choose one of {', '.join(KINDS)}")
        check, need = KINDS[self.name]
        v = self.value
        if self.name != "none" and (v is None or isinstance(v, bool) or not isinstance(v, int | float)):
            raise PerturbationError(f"perturb.value={v!r}: perturb={self.name} needs a number, {need}")
        if not check(None if v is None else float(v)):
            raise PerturbationError(f"perturb.value={v!r}: perturb={self.name} needs {need}")

    @classmethod
    def of(cls, cfg) -> Perturbation:
        """The perturbation of a run's config (``cfg.perturb``; a config written before perturbations: none)."""
        node = cfg.get("perturb") if cfg is not None else None
        if node is None:
            return cls()
        value = node.get("value")
        if value is not None:
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise PerturbationError(f"perturb.value={value!r}: a number, e.g. perturb.value=0.8") from None
        return cls(str(node.get("name", "none")), value)

    @property
    def active(self) -> bool:
        return self.name != "none"

    @property
    def eye_defect(self) -> bool:
        """The right eye sees another image than the left one would (blur, misalignment)."""
        return self.name in EYE_DEFECTS

    def __str__(self) -> str:
        return "none" if not self.active else f"{self.name}={self.value:g}"

    def as_dict(self) -> dict:
        return {"name": self.name, "value": self.value}

    # --- the world as it now is -------------------------------------------------------------------------
    def camera(self, cam: Camera) -> Camera:
        return Camera(cam.width, cam.height, cam.focal_px * float(self.value)) if self.name == "focal" else cam

    def sweep(self, geom: SweepGeometry) -> SweepGeometry:
        """The sweep a camera of ``geom`` now makes: another sideways step (lateral sweeps), another lens."""
        if self.name == "lateral_step" and geom.motion == "lateral":
            geom = replace(geom, baseline=float(self.value))
        return replace(geom, camera=self.camera(geom.camera))

    def head(self, head):
        """The :class:`~motionparallax.sources.binocular.HeadGeometry` as it now is."""
        if self.name == "lateral_step":
            head = replace(head, lateral_step=float(self.value))
        if self.name == "eye_baseline":
            head = replace(head, eye_baseline=float(self.value))
        return replace(head, camera=self.camera(head.camera))

    def right_eye(self, image: np.ndarray) -> np.ndarray:
        """What the right eye sees of ``image`` (``(H, W)`` or ``(N, H, W)`` float32): blurred or moved down
        (sub-pixel, by interpolation; the edge row repeated), else the image itself."""
        if not self.eye_defect:
            return image
        if image.ndim == 3:
            return np.stack([self.right_eye(im) for im in image])
        img = np.ascontiguousarray(image, dtype=np.float32)
        if self.name == "blur":
            return gaussian_blur(img, float(self.value))
        shift = np.float32([[1, 0, 0], [0, 1, float(self.value)]])  # content moves down by value px
        return cv2.warpAffine(
            img, shift, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
