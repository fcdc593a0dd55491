#!/usr/bin/env python3
"""Golden resamplings for crates/data/tests/resize_parity.rs: Pillow's BILINEAR resize, the
filter torchvision and LeRobot's image transforms apply to PIL images, of seeded random RGB8
images, down and up, by whole and fractional ratios.

Pillow computes in fixed point and rounds once per pass, so the Rust resampler (in f32,
rounding once) may differ from it by one level; the test allows that and no more.

Writes crates/data/tests/goldens/resize.json: a list of {width, height, rgb (the input,
row-major RGB8), out_width, out_height, expected (Pillow's output)}.

Regenerate: bash scripts/setup-python.sh && .venv/bin/python scripts/make_resize_goldens.py
"""

import json
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "crates" / "data" / "tests" / "goldens" / "resize.json"
# (input width, height) -> (output width, height): 4:1, fractional down, non-uniform, up.
CASES = [((32, 24), (8, 6)), ((13, 9), (5, 4)), ((40, 30), (16, 16)), ((9, 7), (20, 15)), ((6, 6), (6, 3))]


def main():
    rng = np.random.default_rng(7)
    cases = []
    for (w, h), (ow, oh) in CASES:
        image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        expected = np.asarray(Image.fromarray(image).resize((ow, oh), Image.BILINEAR))
        cases.append(
            {
                "width": w,
                "height": h,
                "rgb": image.flatten().tolist(),
                "out_width": ow,
                "out_height": oh,
                "expected": expected.flatten().tolist(),
            }
        )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(cases, separators=(",", ":")) + "\n")
    print(f"wrote {len(cases)} cases to {OUT.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
