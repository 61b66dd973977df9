"""File I/O: images, 3DGS PLY maps, checkpoints.  Library code elsewhere never touches files.

PLY layout (docs/conventions.md, the standard 3DGS one): x y z nx ny nz f_dc_0..2 opacity scale_0..2
rot_0..3, float32 little-endian binary; opacity as a logit, scale as a log radius (the same on
all three axes: our Gaussians are isotropic), f_dc = (rgb - 0.5) / SH_C0, rot = (1, 0, 0, 0).
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from io import BytesIO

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

PLY_REQUIRED = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0"]
ANISOTROPY_TOLERANCE = 0.10  # scales differing by more than this (max / min - 1) count as anisotropic
_PLY_HEAD_LIMIT = 1 << 16  # the header must end within this many bytes


class PlyDroppedWarning(UserWarning):
    """``read_ply`` kept less than the file holds (anisotropy, rotations, SH bands, properties)."""


def write_ply(path: str, g) -> int:
    """Writes the active Gaussians of ``g`` as a 3DGS PLY; returns how many were written.

    The standard layout (``PLY_PROPERTIES``), binary little-endian float32, through ``plyfile``:
    opacity as a logit, scale_0..2 the log radius on all three axes, f_dc = (rgb - 0.5) / SH_C0,
    rot = (1, 0, 0, 0), normals 0.  Written atomically (a temporary file, then a rename).
    """
    from plyfile import PlyData, PlyElement

    active = np.asarray(g.active) > 0.5
    means = np.asarray(g.means, np.float32)[active]
    n = len(means)
    data = np.zeros(n, dtype=[(p, "<f4") for p in PLY_PROPERTIES])
    for i, p in enumerate(("x", "y", "z")):
        data[p] = means[:, i]
    f_dc = (np.asarray(g.colors, np.float32)[active] - 0.5) / SH_C0
    for i in range(3):
        data[f"f_dc_{i}"] = f_dc[:, i]
    data["opacity"] = np.asarray(g.logit_opacities, np.float32)[active]
    log_r = np.asarray(g.log_radii, np.float32)[active]
    for i in range(3):
        data[f"scale_{i}"] = log_r
    data["rot_0"] = 1.0
    buf = BytesIO()
    PlyData([PlyElement.describe(data, "vertex")], text=False, byte_order="<").write(buf)
    _atomic_write(path, buf.getvalue())
    return n


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _ply_header(path: str):
    """(PlyData with counts and properties but no data, data offset, data bytes); ValueError for a
    file that is not a PLY, a header plyfile cannot parse, or one claiming more data than follows
    (so that nothing is allocated for a truncated or lying file)."""
    from plyfile import PlyData, PlyListProperty, PlyParseError

    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(min(size, _PLY_HEAD_LIMIT))
    if not head.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic)")
    if b"end_header" not in head:
        raise ValueError(f"{path}: not a PLY file (no end_header in its first {_PLY_HEAD_LIMIT} bytes)")
    stream = BytesIO(head)
    try:
        header = PlyData._parse_header(stream)  # plyfile's own header parser; reads no data
    except (PlyParseError, ValueError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: bad PLY header ({_one_line(e)})") from None
    offset = stream.tell()
    body = size - offset
    need = 0  # the fewest bytes the header's elements can take
    for el in header.elements:
        if header.text:  # each value at least one character and a separator
            row = 2 * len(el.properties)
        else:
            row = sum(np.dtype(p.len_dtype if isinstance(p, PlyListProperty) else p.val_dtype).itemsize
                      for p in el.properties)
        need += el.count * row
    if header.text:
        need = max(need - 1, 0)
    if body < need:
        counts = ", ".join(f"{el.count} " + ("vertices" if el.name == "vertex" else f"'{el.name}' rows")
                           for el in header.elements)
        raise ValueError(f"{path}: truncated: header says {counts} (at least {need} bytes) "
                         f"but only {body} bytes follow")
    return header, offset, body


def _vertex_properties(path: str) -> list[str]:
    """The vertex element's property names; ValueError if it is missing, lacks a required
    property or holds one as a list."""
    from plyfile import PlyListProperty

    header, _, _ = _ply_header(path)
    names = [el.name for el in header.elements]
    if "vertex" not in names:
        raise ValueError(f"{path}: no vertex element (elements: {', '.join(names) or 'none'})")
    vprops = header["vertex"].properties
    props = [p.name for p in vprops]
    missing = [p for p in PLY_REQUIRED if p not in props]
    if missing:
        raise ValueError(f"{path}: missing properties {', '.join(missing)} (has: {', '.join(props) or 'none'})")
    lists = [p.name for p in vprops if isinstance(p, PlyListProperty)]
    if bad := [p for p in lists if p in PLY_REQUIRED or p in PLY_PROPERTIES]:
        raise ValueError(f"{path}: properties {', '.join(bad)} are lists, not numbers")
    return props


def _read_ply_data(path: str):
    from plyfile import PlyData, PlyParseError

    try:
        with open(path, "rb") as f:
            return PlyData.read(f, mmap="c")  # binary: a mapped view, nothing copied yet
    except PlyParseError as e:
        raise ValueError(f"{path}: malformed PLY data ({_one_line(e)})") from None
    except (ValueError, TypeError, OSError) as e:  # e.g. plyfile's mmap of an unreadable stream
        raise ValueError(f"{path}: cannot read the PLY data ({_one_line(e)})") from None


def _dropped(log_s, rot, rest, rest_used, props, others, n) -> list[str]:
    """What reading as isotropic balls leaves out, one phrase each (for the warning)."""
    dropped = []
    if log_s.shape[1] > 1 and n:
        spread = log_s.max(1) - log_s.min(1)
        aniso = int((spread > np.log1p(ANISOTROPY_TOLERANCE)).sum())
        if aniso:
            dropped.append(f"anisotropy ({aniso} of {n} Gaussians have scales differing by more than "
                           f"{ANISOTROPY_TOLERANCE:.0%}; radius = geometric mean of scale_0..2)")
    if rot is not None and n:
        with np.errstate(all="ignore"):
            q = rot / np.linalg.norm(rot, axis=1, keepdims=True)
            turned = int((~(np.abs(q[:, 0]) > 1 - 1e-6)).sum())
        if turned:
            dropped.append(f"rotations ({turned} of {n} not identity; ignored: isotropic)")
    if rest:
        dropped.append(f"higher SH bands ({len(rest)} f_rest properties, non-zero in {rest_used} of {n} "
                       f"Gaussians: view-dependent colour dropped, only f_dc kept)")
    known = set(PLY_PROPERTIES) | set(rest)
    unknown = [p for p in props if p not in known]
    if unknown:
        dropped.append(f"unknown properties ({len(unknown)}: {', '.join(unknown)})")
    if others:
        dropped.append(f"other elements ({', '.join(others)})")
    return dropped


def read_ply(path: str):
    """Reads a 3DGS PLY (ours or another tool's) into isotropic Gaussians, through ``plyfile``.

    Takes the reference 3DGS layout (x y z nx ny nz f_dc_0..2 f_rest_0..44 opacity scale_0..2
    rot_0..3) and any file that has at least x, y, z, f_dc_0..2, opacity and scale_0, in any
    order, binary little- or big-endian or ASCII, of any numeric property type (converted to
    float32; doubles are rounded).  Colour = f_dc * SH_C0 + 0.5, the opacity logit as is, and the
    radius of an anisotropic Gaussian the geometric mean of its scales: log radius = the mean of
    scale_0..2 (those present), i.e. radius = exp(mean(log s)) = (s_0 s_1 s_2)^(1/3), the ball of
    the same volume.  What this drops is said in one ``PlyDroppedWarning`` with counts: the
    anisotropy (Gaussians whose scales differ by more than ``ANISOTROPY_TOLERANCE``), rotations
    (ignored: the balls are isotropic), higher SH bands (f_rest_*: view-dependent colour; only
    f_dc is kept), and unknown properties or other elements.  Our own files give no warning.

    Raises ValueError, one line saying what is wrong and before allocating anything large, for a
    file that is not a PLY or has a bad header, has no vertex element, lacks a required property
    (named), claims more data than it holds (truncated), has malformed data, or has NaN or inf in
    a kept value.
    """
    import warnings

    import jax.numpy as jnp

    from rtguide_jax.types import Gaussians

    props = _vertex_properties(path)
    ply = _read_ply_data(path)
    v = ply["vertex"].data
    others = [f"{el.name} ({el.count})" for el in ply.elements if el.name != "vertex"]
    n = len(v)
    cols = lambda names: np.stack([np.asarray(v[p], np.float64) for p in names], 1)  # noqa: E731
    log_s = cols([p for p in ("scale_0", "scale_1", "scale_2") if p in props])
    means, f_dc, logit = cols(["x", "y", "z"]), cols(["f_dc_0", "f_dc_1", "f_dc_2"]), cols(["opacity"])[:, 0]
    quat = [f"rot_{i}" for i in range(4)]
    rot = cols(quat) if all(p in props for p in quat) else None
    rest = [p for p in props if p.startswith("f_rest_")]
    nonzero = np.zeros(n, bool)
    for p in rest:  # one column at a time: 45 of them in a reference file
        nonzero |= np.asarray(v[p]) != 0
    rest_used = int(nonzero.sum())

    with np.errstate(all="ignore"):
        radius_log = log_s.mean(1)  # float64: three equal float32 scales give that scale exactly
        colors = f_dc.astype(np.float32) * np.float32(SH_C0) + np.float32(0.5)  # float32, as before
        kept = {"x, y, z": means, "f_dc": f_dc, "opacity": logit[:, None], "scale": log_s}
        bad = np.zeros(n, bool)
        where = []
        for name, a in kept.items():
            b = ~np.isfinite(a.astype(np.float32)).all(1)
            if b.any():
                where.append(name)
                bad |= b
        bad |= ~np.isfinite(radius_log.astype(np.float32))
    if bad.any():
        raise ValueError(f"{path}: {int(bad.sum())} rows with NaN or inf in {', '.join(where) or 'scale'} "
                         f"(first at row {int(np.argmax(bad))})")

    dropped = _dropped(log_s, rot, rest, rest_used, props, others, n)
    if dropped:
        warnings.warn(f"{path}: read {n} Gaussians as isotropic balls; dropped: " + "; ".join(dropped),
                      PlyDroppedWarning, stacklevel=2)
    return Gaussians(means=jnp.asarray(means.astype(np.float32)), colors=jnp.asarray(colors.astype(np.float32)),
                     log_radii=jnp.asarray(radius_log.astype(np.float32)),
                     logit_opacities=jnp.asarray(logit.astype(np.float32)),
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
