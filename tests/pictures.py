"""What a written figure must be for a person to open it: a PNG of a readable size, not a blank page."""

from __future__ import annotations

import numpy as np
from PIL import Image


def assert_picture(path, *, min_width: int = 300, min_height: int = 200) -> np.ndarray:
    """Assert ``path`` decodes as a PNG of at least this size with more than one flat colour.

    Returns the RGB pixels for further checks.
    """
    with Image.open(path) as image:
        assert image.format == "PNG", f"{path}: {image.format}, not PNG"
        width, height = image.size
        pixels = np.asarray(image.convert("RGB"), dtype=np.float32)
    assert width >= min_width and height >= min_height, f"{path}: {width} x {height} px"
    assert pixels.std() > 5.0, f"{path}: a blank page"  # marks drawn on the background
    return pixels
