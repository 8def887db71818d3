#!/usr/bin/env python
"""Write a folder of natural photographs that training never sees, for `evaluate data.images=DIR`.

The photographs are the ones scikit-image ships inside its wheel (no download): people, animals,
objects, a street scene, textures.  Usage: `python scripts/make_photo_testset.py outputs/photos`.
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    args = ap.parse_args()
    import skimage

    root = Path(skimage.__file__).parent / "data"
    args.out.mkdir(parents=True, exist_ok=True)
    n = 0
    for name in PHOTOS:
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
