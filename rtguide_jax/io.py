"""File I/O: images and (later) maps.  Library code elsewhere never touches files."""

from __future__ import annotations

import numpy as np


def depth_to_rgb(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """(H, W) metric depth -> (H, W, 3) uint8 turbo colour map; 0 (no return) stays black."""
    import cv2

    valid = depth > 0
    top = max_depth if max_depth is not None else (float(depth[valid].max()) if valid.any() else 1.0)
    scaled = np.clip(depth / max(top, 1e-6), 0, 1)
    rgb = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    rgb[~valid] = 0
    return rgb


def to_uint8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def save_png(path: str, rgb: np.ndarray) -> None:
    """Writes an (H, W, 3) float [0, 1] or uint8 RGB image."""
    import cv2

    img = rgb if rgb.dtype == np.uint8 else to_uint8(rgb)
    if not cv2.imwrite(path, np.ascontiguousarray(img[..., ::-1])):
        raise OSError(f"could not write {path}")


def save_render_png(path: str, color: np.ndarray, depth: np.ndarray, silhouette: np.ndarray) -> None:
    """Colour | depth | silhouette side by side."""
    sil = np.repeat(silhouette[..., None], 3, -1)
    save_png(path, np.concatenate([to_uint8(color), depth_to_rgb(depth), to_uint8(sil)], axis=1))
