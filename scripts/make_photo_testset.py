#!/usr/bin/env python
"""Write a folder of natural photographs that training never sees, for `evaluate data.images=DIR`.

The photographs are the ones scikit-image ships inside its wheel (no download): people, animals,
objects, a street scene, textures.  Usage: `python scripts/make_photo_testset.py outputs/photos`.
`--validation` writes the 11 other photographs it ships instead, on which the sweep confidence's keep threshold
is chosen (docs/sweep_maps.md): neither training nor the test set uses them.
"""

import argparse
import os
from pathlib import Path

import cv2

PHOTOS = [
    "astronaut",
    "camera",
    "chelsea",
    "coffee",
    "rocket",
    "motorcycle_left",
    "coins",
    "moon",
    "grass",
    "gravel",
    "brick",
]
VALIDATION = [
    "cell",
    "chessboard_GRAY",
    "clock_motion",
    "color",
    "horse",
    "hubble_deep_field",
    "ihc",
    "page",
    "phantom",
    "retina",
    "text",
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--validation", action="store_true", help="the validation photographs, not the test set")
    args = ap.parse_args()
    import skimage

    root = Path(skimage.__file__).parent / "data"
    args.out.mkdir(parents=True, exist_ok=True)
    n = 0
    for name in VALIDATION if args.validation else PHOTOS:
        src = next((p for p in root.glob(name + ".*")), None)
        if src is None:
            print(f"skip {name}: not in this scikit-image")
            continue
        img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
        dst = args.out / f"{name}.png"
        tmp = args.out / f".{name}.tmp.png"
        cv2.imwrite(str(tmp), img)
        os.replace(tmp, dst)
        n += 1
    print(f"wrote {n} photographs to {args.out}")


if __name__ == "__main__":
    main()
