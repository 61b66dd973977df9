"""3DGS PLY files written by other tools (the reference layout, through plyfile) and bad ones."""

import json
import warnings

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from rtguide_jax import cli
from rtguide_jax import io as rio
from rtguide_jax import types as rg

SH_C0 = 0.28209479177387814
N = 120


def _counts(n):
    """(isotropic, identity-rotation, non-zero f_rest) Gaussians of _reference_attributes(n): the
    last n // 4 have three equal scales, the last n // 6 an identity rotation, the first 5n // 6
    non-zero f_rest coefficients."""
    return n // 4, n // 6, 5 * n // 6


N_ISO, N_IDENT, N_REST = _counts(N)


def _reference_attributes(n=N, seed=0):
    """The arrays graphdeco-inria gaussian-splatting's GaussianModel.save_ply writes, in its order."""
    rng = np.random.default_rng(seed)
    n_iso, n_ident, n_rest = _counts(n)
    xyz = rng.normal(size=(n, 3))
    normals = np.zeros((n, 3))
    f_dc = rng.normal(0, 0.8, (n, 3))
    f_rest = np.zeros((n, 45))
    f_rest[:n_rest] = rng.normal(0, 0.1, (n_rest, 45))
    opacity = rng.normal(0, 2, (n, 1))
    scale = np.log(rng.uniform(0.005, 0.3, (n, 3)))
    scale[:, 1] = np.where(np.arange(n) < n - n_iso, scale[:, 0] + np.log(rng.uniform(1.3, 3.0, n)), scale[:, 0])
    scale[n - n_iso:, 2] = scale[n - n_iso:, 0]
    rot = rng.normal(size=(n, 4)) * 3.0  # 3DGS stores them unnormalised
    rot[n - n_ident:] = [2.5, 0, 0, 0]
    return xyz, normals, f_dc, f_rest, opacity, scale, rot


def _reference_names(rest=45):
    return (["x", "y", "z", "nx", "ny", "nz"] + [f"f_dc_{i}" for i in range(3)] + [f"f_rest_{i}" for i in range(rest)]
            + ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)])


def _save_reference_ply(path, attrs, *, text=False, byte_order="=", dtype="f4"):
    """save_ply of the reference 3DGS code: structured array of f4 through PlyElement.describe."""
    names = _reference_names()
    elements = np.empty(len(attrs[0]), dtype=[(a, dtype) for a in names])
    elements[:] = list(map(tuple, np.concatenate(attrs, axis=1).astype(np.float32)))
    PlyData([PlyElement.describe(elements, "vertex")], text=text, byte_order=byte_order).write(str(path))


def _read(path):
    """read_ply, and the PlyDroppedWarnings it gave."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        g = rio.read_ply(str(path))
    msgs = [str(w.message) for w in caught if issubclass(w.category, rio.PlyDroppedWarning)]
    assert len(msgs) <= 1, msgs
    return g, (msgs[0] if msgs else None)


def _arrays(g):
    return {f: np.asarray(getattr(g, f)) for f in ("means", "colors", "log_radii", "logit_opacities", "active")}


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def test_reads_the_reference_3dgs_layout(tmp_path):
    xyz, _, f_dc, _, opacity, scale, _ = attrs = _reference_attributes()
    path = tmp_path / "point_cloud.ply"
    _save_reference_ply(path, attrs)
    g, msg = _read(path)
    f32 = lambda a: np.asarray(a, np.float32).astype(np.float64)  # what the file holds
    assert g.means.shape == (N, 3) and np.asarray(g.active).sum() == N
    np.testing.assert_array_equal(np.asarray(g.means), f32(xyz).astype(np.float32))
    np.testing.assert_allclose(np.asarray(g.colors), f32(f_dc) * SH_C0 + 0.5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(g.opacities), _sigmoid(f32(opacity)[:, 0]), atol=1e-6)
    geo = np.cbrt(np.prod(np.exp(f32(scale)), axis=1))  # the geometric mean of the three scales
    np.testing.assert_allclose(np.asarray(g.radii), geo, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(g.log_radii), np.log(geo), atol=1e-6)
    # An isotropic Gaussian keeps its scale exactly.
    np.testing.assert_array_equal(np.asarray(g.log_radii)[-N_ISO:], np.float32(scale[-N_ISO:, 0]))
    # One warning says what was dropped, with the counts.
    assert msg is not None and "\n" not in msg
    assert f"anisotropy ({N - N_ISO} of {N} Gaussians" in msg and "geometric mean" in msg
    assert f"rotations ({N - N_IDENT} of {N} not identity" in msg
    assert f"higher SH bands (45 f_rest properties, non-zero in {N_REST} of {N}" in msg
    assert "only f_dc kept" in msg
    assert "unknown properties" not in msg


def test_subset_of_sh_bands_reordered_and_extra_properties(tmp_path):
    """Degree-1 SH (f_rest_0..8), one scale, no rotations, properties in another order, extras."""
    rng = np.random.default_rng(1)
    n = 40
    cols = {"opacity": rng.normal(size=n), "scale_0": np.log(rng.uniform(0.01, 0.1, n)),
            "z": rng.normal(size=n), "y": rng.normal(size=n), "x": rng.normal(size=n),
            **{f"f_dc_{i}": rng.normal(size=n) for i in range(3)},
            **{f"f_rest_{i}": np.zeros(n) for i in range(9)}, "filter_3D": rng.uniform(size=n)}
    data = np.empty(n, dtype=[(k, "f4") for k in cols] + [("red", "u1")])
    for k, v in cols.items():
        data[k] = v
    data["red"] = rng.integers(0, 255, n)
    path = tmp_path / "sub.ply"
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))
    g, msg = _read(path)
    np.testing.assert_array_equal(np.asarray(g.means), np.stack([data["x"], data["y"], data["z"]], 1))
    np.testing.assert_array_equal(np.asarray(g.log_radii), data["scale_0"])
    np.testing.assert_array_equal(np.asarray(g.logit_opacities), data["opacity"])
    assert "anisotropy" not in msg and "rotations" not in msg
    assert f"higher SH bands (9 f_rest properties, non-zero in 0 of {n}" in msg
    assert "unknown properties (2: filter_3D, red)" in msg


def test_ascii_big_endian_and_double_files_read_as_the_binary_one(tmp_path):
    attrs = _reference_attributes(n=25, seed=2)
    _save_reference_ply(tmp_path / "le.ply", attrs, byte_order="<")
    ref, ref_msg = _read(tmp_path / "le.ply")
    for name, kw in [("ascii", dict(text=True)), ("be", dict(byte_order=">")),
                     ("double", dict(dtype="f8")), ("double_be", dict(dtype="f8", byte_order=">")),
                     ("double_ascii", dict(dtype="f8", text=True))]:
        path = tmp_path / f"{name}.ply"
        _save_reference_ply(path, attrs, **kw)
        g, msg = _read(path)
        for f, a in _arrays(g).items():
            assert a.dtype == np.float32, (name, f)
            np.testing.assert_array_equal(a, _arrays(ref)[f], err_msg=f"{name}: {f}")
        assert msg.replace(str(path), "") == ref_msg.replace(str(tmp_path / "le.ply"), ""), name


def test_double_values_beyond_float32_are_refused(tmp_path):
    attrs = list(_reference_attributes(n=5, seed=3))
    attrs[0] = attrs[0].copy()
    names = _reference_names()
    data = np.empty(5, dtype=[(a, "f8") for a in names])
    data[:] = list(map(tuple, np.concatenate(attrs, axis=1)))
    data["y"][2] = 1e300  # finite as a double, inf as a float32
    PlyData([PlyElement.describe(data, "vertex")]).write(str(tmp_path / "big.ply"))
    with pytest.raises(ValueError, match=r"1 rows with NaN or inf in x, y, z \(first at row 2\)"):
        rio.read_ply(str(tmp_path / "big.ply"))


def _one_line_error(path):
    with pytest.raises(ValueError) as e:
        rio.read_ply(str(path))
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg
    return msg


def test_missing_fields_are_named(tmp_path):
    rng = np.random.default_rng(4)
    keep = [p for p in rio.PLY_PROPERTIES if p not in ("opacity", "f_dc_1", "scale_0", "scale_1", "scale_2")]
    data = np.zeros(3, dtype=[(p, "f4") for p in keep])
    data["x"] = rng.normal(size=3)
    PlyData([PlyElement.describe(data, "vertex")]).write(str(tmp_path / "m.ply"))
    msg = _one_line_error(tmp_path / "m.ply")
    assert "missing properties f_dc_1, opacity, scale_0 " in msg
    # No vertex element at all.
    PlyData([PlyElement.describe(np.zeros(2, dtype=[("x", "f4")]), "point")]).write(str(tmp_path / "p.ply"))
    assert "no vertex element (elements: point)" in _one_line_error(tmp_path / "p.ply")


def test_truncated_and_lying_files_fail_before_allocating(tmp_path):
    attrs = _reference_attributes(n=50, seed=5)
    _save_reference_ply(tmp_path / "ok.ply", attrs)
    data = (tmp_path / "ok.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:-7])
    assert "truncated: header says 50 vertices" in _one_line_error(tmp_path / "cut.ply")
    # A count that would need petabytes: refused from the header and the file size alone.
    (tmp_path / "lie.ply").write_bytes(data.replace(b"element vertex 50\n", b"element vertex 999999999999999\n"))
    assert "truncated: header says 999999999999999 vertices" in _one_line_error(tmp_path / "lie.ply")
    # ASCII: a lying count is refused the same way; a count one too many fails in plyfile's reader.
    _save_reference_ply(tmp_path / "a.ply", attrs, text=True)
    text = (tmp_path / "a.ply").read_bytes()
    (tmp_path / "alie.ply").write_bytes(text.replace(b"element vertex 50\n", b"element vertex 99999999999\n"))
    assert "truncated" in _one_line_error(tmp_path / "alie.ply")
    (tmp_path / "a51.ply").write_bytes(text.replace(b"element vertex 50\n", b"element vertex 51\n"))
    assert "early end-of-file" in _one_line_error(tmp_path / "a51.ply")


def test_other_bad_files_give_one_line(tmp_path):
    (tmp_path / "txt.ply").write_bytes(b"hello world\n" * 10)
    assert "not a PLY file" in _one_line_error(tmp_path / "txt.ply")
    (tmp_path / "empty.ply").write_bytes(b"")
    assert "not a PLY file" in _one_line_error(tmp_path / "empty.ply")
    (tmp_path / "noend.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n")
    assert "no end_header" in _one_line_error(tmp_path / "noend.ply")
    bad_type = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty quad x\nend_header\n"
    (tmp_path / "type.ply").write_bytes(bad_type)
    assert "bad PLY header" in _one_line_error(tmp_path / "type.ply")
    bad_fmt = b"ply\nformat binary_middle_endian 1.0\nelement vertex 0\nend_header\n"
    (tmp_path / "fmt.ply").write_bytes(bad_fmt)
    assert "bad PLY header" in _one_line_error(tmp_path / "fmt.ply")
    header = "ply\nformat ascii 1.0\nelement vertex 1\n" + "".join(
        f"property float {p}\n" for p in rio.PLY_PROPERTIES) + "end_header\n"
    (tmp_path / "word.ply").write_text(header + " ".join(["1"] * 5 + ["abc"] + ["1"] * 11) + "\n")
    assert "malformed" in _one_line_error(tmp_path / "word.ply")
    lists = ("ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar float x\n" + "".join(
        f"property float {p}\n" for p in rio.PLY_PROPERTIES[1:]) + "end_header\n")
    (tmp_path / "list.ply").write_text(lists + "1 0 " + " ".join(["1"] * 16) + "\n")
    assert "properties x are lists" in _one_line_error(tmp_path / "list.ply")


def test_nan_rows_are_refused(tmp_path):
    attrs = [a.copy() for a in _reference_attributes(n=10, seed=6)]
    attrs[4][7, 0] = np.nan  # opacity
    attrs[5][3, 1] = np.inf  # scale_1
    _save_reference_ply(tmp_path / "nan.ply", attrs)
    assert "2 rows with NaN or inf in opacity, scale (first at row 3)" in _one_line_error(tmp_path / "nan.ply")


def test_round_trip_is_exact_and_silent(tmp_path):
    rng = np.random.default_rng(7)
    g = rg.Gaussians.create(rng.normal(size=(200, 3)), rng.uniform(0.001, 0.5, 200), rng.uniform(-0.2, 1.2, (200, 3)),
                            rng.uniform(0.01, 0.99, 200))
    path = tmp_path / "map.ply"
    assert rio.write_ply(str(path), g) == 200
    back, msg = _read(path)
    assert msg is None  # our own files lose nothing
    for f in ("means", "log_radii", "logit_opacities", "active"):
        np.testing.assert_array_equal(np.asarray(getattr(back, f)), np.asarray(getattr(g, f)))
    np.testing.assert_allclose(np.asarray(back.colors), np.asarray(g.colors), atol=1e-6)
    # Byte for byte what the hand-written writer before plyfile gave: old files read the same.
    old = np.zeros((200, 17), np.float32)
    old[:, 0:3] = np.asarray(g.means)
    old[:, 6:9] = (np.asarray(g.colors) - 0.5) / SH_C0
    old[:, 9] = np.asarray(g.logit_opacities)
    old[:, 10:13] = np.asarray(g.log_radii)[:, None]
    old[:, 13] = 1.0
    head = "ply\nformat binary_little_endian 1.0\nelement vertex 200\n" + "".join(
        f"property float {p}\n" for p in rio.PLY_PROPERTIES) + "end_header\n"
    assert path.read_bytes() == head.encode() + old.astype("<f4").tobytes()
    # The standard layout, binary little-endian float32, as plyfile reads it.
    ply = PlyData.read(str(path))
    assert not ply.text and ply.byte_order == "<" and [e.name for e in ply.elements] == ["vertex"]
    v = ply["vertex"]
    assert [p.name for p in v.properties] == rio.PLY_PROPERTIES
    assert all(v.data.dtype[p] == np.dtype("<f4") for p in rio.PLY_PROPERTIES)
    np.testing.assert_array_equal(v["scale_1"], v["scale_0"])
    np.testing.assert_array_equal(np.stack([v[f"rot_{i}"] for i in range(4)], 1), np.tile([1, 0, 0, 0], (200, 1)))
    np.testing.assert_allclose(v["f_dc_0"], (np.asarray(g.colors)[:, 0] - 0.5) / SH_C0, rtol=1e-6)
    np.testing.assert_allclose(_sigmoid(v["opacity"].astype(np.float64)), np.asarray(g.opacities), atol=1e-6)
    # An empty map too.
    empty = rg.Gaussians.create(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros(0))
    assert rio.write_ply(str(tmp_path / "e.ply"), empty) == 0
    e, msg = _read(tmp_path / "e.ply")
    assert e.means.shape == (0, 3) and msg is None


def test_cli_plan_and_evaluate_refuse_a_bad_map_in_one_line(tmp_path, capsys):
    _save_reference_ply(tmp_path / "ok.ply", _reference_attributes(n=20, seed=8))
    (tmp_path / "cut.ply").write_bytes((tmp_path / "ok.ply").read_bytes()[:-1])
    code = cli.main(["plan", "--map", str(tmp_path / "cut.ply"), "--start", "0,0,0", "--goal", "1,0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "truncated" in err[0], err
    run = tmp_path / "run"
    run.mkdir()
    (run / "map.ply").write_bytes((tmp_path / "cut.ply").read_bytes())
    (run / "metrics.json").write_text(json.dumps({"scene": "box_room", "seed": 0}))
    code = cli.main(["evaluate", str(run)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "truncated" in err[0], err
    assert not (run / "evaluation.json").exists()
