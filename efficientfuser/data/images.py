"""Image file reading and the crop/resize primitives of the view construction.

Arrays are (H, W, 3) uint8 RGB here; :mod:`.features` turns them into (3, H, W) float32.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
from PIL import Image, ImageFile

from .errors import IMAGE_FORMAT, IMAGE_SIZE, MISSING_FILE, UNREADABLE_IMAGE, DataError

ImageFile.LOAD_TRUNCATED_IMAGES = False  # a truncated PNG must fail, not come back grey

# 8-bit modes that convert to RGB exactly (CARLA's and TCP's cameras write 8-bit RGB PNGs)
EIGHT_BIT_MODES = ("RGB", "RGBA", "RGBX", "L", "LA", "P", "PA")


def _is_16_bit(img: Image.Image) -> bool:
    """A 16-bit file: Pillow opens 16-bit RGB as "RGB", keeping the high byte of each sample."""
    return any(";16" in str(tile[3]) for tile in img.tile)


def read_rgb(path: str | Path, expected_hw: Optional[tuple[int, int]] = None, field: str = "image") -> np.ndarray:
    """Decode an image file to (H, W, 3) uint8 RGB; check its size against ``expected_hw``
    (from the header, before decoding: a header may claim any size) and that it is 8-bit."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, field, "file is missing", kind=MISSING_FILE)
    try:
        with Image.open(path) as img:
            width, height = img.size
            if expected_hw is not None and (height, width) != tuple(expected_hw):
                raise DataError(
                    path,
                    field,
                    f"image is {height}x{width} (HxW), expected {expected_hw[0]}x{expected_hw[1]} "
                    "(data.recorded_size, else data.camera_size)",
                    kind=IMAGE_SIZE,
                )
            if img.mode not in EIGHT_BIT_MODES or _is_16_bit(img):
                depth = "16-bit " if _is_16_bit(img) else ""
                raise DataError(path, field, f"{depth}{img.mode} image: expected 8-bit RGB", kind=IMAGE_FORMAT)
            img.load()
            rgb = np.asarray(img.convert("RGB"))
    except DataError:
        raise
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise DataError(path, field, f"unreadable or truncated image ({exc})", kind=UNREADABLE_IMAGE) from exc
    return rgb


def write_png(path: str | Path, rgb: np.ndarray, compress_level: int = 1) -> None:
    Image.fromarray(rgb, mode="RGB").save(path, format="PNG", compress_level=compress_level)


def resize(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of (H, W, 3) uint8 to (hw[0], hw[1], 3) uint8 (no-op when equal)."""
    if tuple(rgb.shape[:2]) == tuple(hw):
        return rgb
    img = Image.fromarray(np.ascontiguousarray(rgb), mode="RGB")
    return np.asarray(img.resize((hw[1], hw[0]), resample=Image.BILINEAR))


def centre_crop(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """The centre (hw[0], hw[1]) window of (H, W, 3); the image must be at least that large."""
    h, w = rgb.shape[:2]
    ch, cw = hw
    if ch > h or cw > w:
        raise ValueError(f"centre_crop: crop {ch}x{cw} larger than image {h}x{w}")
    top = (h - ch) // 2
    left = (w - cw) // 2
    return rgb[top : top + ch, left : left + cw]


def cover(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Upscale (aspect kept) just enough that a centre crop of ``hw`` fits; never downscales."""
    h, w = rgb.shape[:2]
    scale = max(hw[0] / h, hw[1] / w)
    if scale <= 1.0:
        return rgb
    new_hw = (max(hw[0], int(np.ceil(h * scale - 1e-6))), max(hw[1], int(np.ceil(w * scale - 1e-6))))
    return resize(rgb, new_hw)
