"""File I/O: images, 3DGS PLY maps, checkpoints.  Library code elsewhere never touches files.

PLY layout (DESIGN.md, the standard 3DGS one): x y z nx ny nz f_dc_0..2 opacity scale_0..2
rot_0..3, float32 little-endian binary; opacity as a logit, scale as a log radius (the same on
all three axes: our Gaussians are isotropic), f_dc = (rgb - 0.5) / SH_C0, rot = (1, 0, 0, 0).
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile

import numpy as np

SH_C0 = 0.28209479177387814
PLY_PROPERTIES = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                  "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


# ------------------------------------------------------------------ images

def depth_to_rgb(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """(H, W) metric depth -> (H, W, 3) uint8 turbo colour map; 0 (no return) stays black."""
    import cv2

    valid = depth > 0
    top = max_depth if max_depth is not None else (float(depth[valid].max()) if valid.any() else 1.0)
    scaled = np.clip(depth / max(top, 1e-6), 0, 1)
    rgb = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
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


# --------------------------------------------------------------------- PLY

def write_ply(path: str, g) -> int:
    """Writes the active Gaussians of ``g`` as a 3DGS PLY; returns how many were written."""
    active = np.asarray(g.active) > 0.5
    means = np.asarray(g.means, np.float32)[active]
    n = len(means)
    data = np.zeros((n, len(PLY_PROPERTIES)), np.float32)
    data[:, 0:3] = means
    data[:, 6:9] = (np.asarray(g.colors, np.float32)[active] - 0.5) / SH_C0
    data[:, 9] = np.asarray(g.logit_opacities, np.float32)[active]
    data[:, 10:13] = np.asarray(g.log_radii, np.float32)[active][:, None]
    data[:, 13] = 1.0
    header = "ply\nformat binary_little_endian 1.0\n" f"element vertex {n}\n"
    header += "".join(f"property float {p}\n" for p in PLY_PROPERTIES) + "end_header\n"
    _atomic_write(path, header.encode("ascii") + data.astype("<f4").tobytes())
    return n


def read_ply(path: str):
    """Reads a 3DGS PLY (ours or another tool's) into Gaussians.

    Anisotropic scales become the radius of their largest axis (the paper: the principal axis
    is the radius).  Raises ValueError, before allocating anything large, for a file that is not
    a binary little-endian PLY, lacks a needed property, holds fewer bytes than its vertex count
    says, or has non-finite rows.
    """
    import jax.numpy as jnp

    from rtguide_jax.types import Gaussians

    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(min(size, 1 << 16))
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    lines = head[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"{path}: only binary_little_endian PLY is supported")
    n, props, in_vertex = None, [], False
    for line in lines:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n, in_vertex = int(parts[2]), True
        elif parts[:1] == ["element"]:
            in_vertex = False
        elif parts[:1] == ["property"] and in_vertex:
            if parts[1] not in ("float", "float32"):
                raise ValueError(f"{path}: property {parts[-1]} is {parts[1]}, only float is supported")
            props.append(parts[-1])
    if n is None or n < 0:
        raise ValueError(f"{path}: no vertex element")
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0"]
    missing = [p for p in need if p not in props]
    if missing:
        raise ValueError(f"{path}: missing properties {', '.join(missing)}")
    body = size - (end + len(b"end_header\n"))
    if body < n * 4 * len(props):
        raise ValueError(f"{path}: header says {n} vertices ({n * 4 * len(props)} bytes) but only {body} bytes follow")
    data = np.fromfile(path, dtype="<f4", count=n * len(props), offset=end + len(b"end_header\n")).reshape(n, len(props))
    col = {p: data[:, i] for i, p in enumerate(props)}
    scales = np.stack([col[p] for p in ("scale_0", "scale_1", "scale_2") if p in col], 1).max(1)
    means = np.stack([col["x"], col["y"], col["z"]], 1)
    colors = np.stack([col["f_dc_0"], col["f_dc_1"], col["f_dc_2"]], 1) * SH_C0 + 0.5
    logit = col["opacity"]
    bad = ~(np.isfinite(means).all(1) & np.isfinite(colors).all(1) & np.isfinite(scales) & np.isfinite(logit))
    if bad.any():
        raise ValueError(f"{path}: {int(bad.sum())} rows with NaN or inf (first at row {int(np.argmax(bad))})")
    return Gaussians(means=jnp.asarray(means), colors=jnp.asarray(colors.astype(np.float32)),
                     log_radii=jnp.asarray(scales), logit_opacities=jnp.asarray(logit),
                     active=jnp.ones((n,), jnp.float32))


# ------------------------------------------------------------- checkpoints

def _atomic_write(path: str, payload: bytes) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    _fsync_folder(folder)


def _fsync_folder(folder: str) -> None:
    """Makes a rename inside ``folder`` durable (POSIX: the directory entry is data of the folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # e.g. a platform that cannot open folders
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def save_checkpoint(folder: str, arrays: dict, meta: dict) -> None:
    """Arrays (npz, no pickle) and JSON metadata, each written atomically; the JSON last.

    A checkpoint is valid when ``state.json`` names the arrays file it goes with, so a kill at
    any moment leaves the previous checkpoint intact.
    """
    from io import BytesIO  # the standard library's (imports are absolute)

    os.makedirs(folder, exist_ok=True)
    step = int(meta["step"])
    name = f"arrays-{step:06d}.npz"
    buf = BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    _atomic_write(os.path.join(folder, name), buf.getvalue())
    meta = {**meta, "arrays": name}
    _atomic_write(os.path.join(folder, "state.json"), json.dumps(meta).encode())
    for old in os.listdir(folder):
        if old.startswith("arrays-") and old != name:
            os.remove(os.path.join(folder, old))


def load_checkpoint(folder: str):
    """(arrays, meta) of the checkpoint in ``folder``.  Raises ValueError, with what is wrong, for
    a state.json that is not JSON or names no arrays file, a missing, truncated or corrupt arrays
    file, or one holding pickled objects (never loaded)."""
    state = os.path.join(folder, "state.json")
    try:
        with open(state) as f:
            meta = json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{state} is not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("arrays"), str):
        raise ValueError(f"{state} names no arrays file: not a checkpoint of rtguide_jax")
    path = os.path.join(folder, os.path.basename(meta["arrays"]))
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ValueError(f"{path} is missing") from None
    except ValueError as e:  # object arrays: np.load refuses to unpickle them
        raise ValueError(f"{path} holds objects that need pickle ({e}); refused") from None
    except (OSError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path} is truncated or corrupt ({e})") from None
    return arrays, meta
