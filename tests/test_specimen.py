"""Measured images as samples: grids and instrument files read, levelled, interpolated; bad files refused."""

import json
import struct

import numpy as np
import pytest

import afmjax as aj
from afmjax.specimen import FORMATS, image_sample, level_image, read_image


def _features(n=24):
    """A flat at 0 with one 3 nm square bump: every row's median is 0 (the bump covers < half a row)."""
    z = np.zeros((n, n))
    z[8:14, 5:10] = 3.0
    return z


def test_levelling_removes_the_tilt_and_the_rows_offsets():
    z = _features()
    rows, cols = np.indices(z.shape)
    tilt = 0.05 * cols - 0.02 * rows + 7.0
    offsets = np.random.default_rng(1).normal(0.0, 0.5, (z.shape[0], 1))  # each scan line its own offset
    flat = np.zeros_like(z)
    # exact where there is nothing but what each step removes: a plane; constant rows; both
    np.testing.assert_allclose(level_image(tilt, "plane"), flat, atol=1e-9)
    np.testing.assert_allclose(level_image(z + offsets, "rows"), z, atol=1e-12)  # no row is mostly bump
    np.testing.assert_allclose(level_image(tilt + offsets, "plane+rows"), flat, atol=1e-9)
    # a feature: the second pass fits the background alone, so the feature is not levelled into it
    both = level_image(z + tilt + offsets, "plane+rows")
    np.testing.assert_allclose(both, z, atol=1e-9)
    one_pass = z + tilt + offsets
    one_pass = one_pass - np.polyval(np.polyfit(cols.ravel(), one_pass.ravel(), 1), cols)  # what one pass tilts
    assert abs(np.mean(one_pass[z == 3.0]) - np.mean(one_pass[z == 0.0]) - 3.0) > 0.05
    np.testing.assert_array_equal(level_image(z + tilt, "none"), z + tilt - np.median(z + tilt))
    with pytest.raises(aj.ParameterError, match="level"):
        level_image(z, "polynomial")


def test_the_sample_is_bilinear_between_pixel_centres_and_square():
    z = np.arange(12.0).reshape(3, 4)  # 3 rows (y) x 4 columns (x), nm
    s = image_sample(z, 10.0, name="t")
    assert s.size == pytest.approx(30e-9)  # cut to the shorter side: 3 x 3 pixels of 10 nm
    centres = (np.arange(3) + 0.5) * 10e-9
    x, y = np.meshgrid(centres, centres)
    np.testing.assert_allclose(s.height(x, y), z[:, :3] * 1e-9, rtol=1e-12)
    assert s.height(10e-9, 5e-9) == pytest.approx(0.5e-9)  # halfway between columns 0 and 1 of row 0
    assert s.height(10e-9, 10e-9) == pytest.approx(0.5 * (0.5 + 4.5) * 1e-9)  # the four around
    assert s.height(-1e-6, 0.0) == pytest.approx(0.0) and s.height(1e-6, 1e-6) == pytest.approx(10e-9)  # edges held


@pytest.mark.parametrize("suffix", [".npy", ".npz", ".csv"])
def test_grids_of_heights_in_nm_are_read(tmp_path, suffix):
    z = _features()
    path = tmp_path / f"image{suffix}"
    if suffix == ".npy":
        np.save(path, z)
    elif suffix == ".npz":
        np.savez(path, Height=z, pixel_nm=5.0)
    else:
        np.savetxt(path, z, delimiter=",")
    heights, pixel = read_image(str(path), pixel_nm=None if suffix == ".npz" else 5.0)
    np.testing.assert_allclose(heights, z, rtol=1e-12)
    assert pixel == 5.0  # the .npz's own pixel_nm, or the one given
    s = aj.read_sample(str(path), pixel_nm=5.0)
    assert s.size == pytest.approx(24 * 5e-9) and "24 x 24 pixels of 5 nm" in s.description
    assert aj.read_sample(str(path), pixel_nm=5.0, size_um=0.24).size == pytest.approx(0.24e-6)  # rescaled


def test_bad_images_are_refused_naming_what_is_wrong(tmp_path):
    z = _features()
    np.save(tmp_path / "a.npy", z)
    with pytest.raises(aj.ParameterError, match="pixel_nm"):
        read_image(str(tmp_path / "a.npy"))  # a grid has no pixel size of its own
    with pytest.raises(aj.ParameterError, match="existing file"):
        read_image(str(tmp_path / "missing.npy"), pixel_nm=1.0)
    (tmp_path / "a.png").write_bytes(b"\x89PNG")
    with pytest.raises(aj.ParameterError, match=r"\.spm"):
        read_image(str(tmp_path / "a.png"), pixel_nm=1.0)
    bad = z.copy()
    bad[3, 3] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    with pytest.raises(aj.ParameterError, match="1 pixels are NaN"):
        read_image(str(tmp_path / "nan.npy"), pixel_nm=1.0)
    np.save(tmp_path / "line.npy", z[0])
    with pytest.raises(aj.ParameterError, match="2-D image"):
        read_image(str(tmp_path / "line.npy"), pixel_nm=1.0)
    np.savez(tmp_path / "two.npz", a=z, b=z)
    with pytest.raises(aj.ParameterError, match="one of the file's arrays: a, b"):
        read_image(str(tmp_path / "two.npz"), pixel_nm=1.0)
    # an empty file of every format is refused before any reader sees it (AFMReader's .gwy and
    # .spm readers loop forever on one), and a .gwy without its magic number too
    for suffix in (*FORMATS, ".npy"):
        (tmp_path / f"empty{suffix}").write_bytes(b"")
        with pytest.raises(aj.ParameterError, match="0 bytes"):
            read_image(str(tmp_path / f"empty{suffix}"), pixel_nm=1.0)
    (tmp_path / "not.gwy").write_bytes(b"GWY")
    with pytest.raises(aj.ParameterError, match="GWYP"):
        read_image(str(tmp_path / "not.gwy"))


def _write_top(path, image, z_amplitude: str, x_nm: float):
    """A WSxM .top file as AFMReader reads one: a text header whose first line states its size,
    then rows x columns int16 heights scaled to the header's Z amplitude."""
    rows, cols = image.shape
    body = (
        f"Number of rows: {rows}\r\nNumber of columns: {cols}\r\nX Amplitude: {x_nm:g} nm\r\n"
        f"Y Amplitude: {x_nm:g} nm\r\nZ Amplitude: {z_amplitude}\r\n[Header end]\r\n"
    )
    size = len(body) + 40
    header = f"WSxM file copyright UAM\r\nImage header size: {size:04d}\r\n" + body
    header = header.ljust(size)
    data = np.round((image - image.min()) / np.ptp(image) * 32000 - 16000).astype("<i2")
    path.write_bytes(header.encode("latin-1") + struct.pack(f"<{data.size}h", *data.ravel()))


def test_top_heights_are_scaled_by_the_whole_z_amplitude(tmp_path):
    # AFMReader 0.0.7 reads 'Z Amplitude: 4.53125 nm' as 4 nm: its image spans 4 nm, 12 % short
    pytest.importorskip("AFMReader")
    z = _features(16)
    path = tmp_path / "bump.top"
    _write_top(path, z, "4.53125 nm", 160.0)
    heights, pixel = read_image(str(path))
    assert pixel == pytest.approx(10.0)
    assert np.ptp(heights) == pytest.approx(4.53125, rel=1e-9)  # the header's range, decimals included


def test_a_topostats_file_is_read_with_its_image_and_scale(tmp_path):
    # TopoStats' HDF5 layout as AFMReader reads it: the image, its pixel scale, the file's version
    pytest.importorskip("AFMReader")
    h5py = pytest.importorskip("h5py")
    z = _features(16)
    path = tmp_path / "bump.topostats"
    with h5py.File(path, "w") as f:
        f["image"] = z + 0.5  # an offset that the levelling removes
        f["image_original"] = 2.0 * z
        f["pixel_to_nm_scaling"] = 1.25
        f["topostats_file_version"] = 0.2
    heights, pixel = read_image(str(path))
    assert pixel == pytest.approx(1.25) and np.array_equal(heights, z + 0.5)
    assert np.array_equal(read_image(str(path), channel="image_original")[0], 2.0 * z)
    smp = aj.read_sample(str(path))
    assert "channel image:" in smp.description and smp.size == pytest.approx(16 * 1.25e-9)
    assert smp.height(np.array([1.25e-9 * 7.5]), np.array([1.25e-9 * 10.5]))[0] == pytest.approx(3e-9)


def test_the_cli_images_a_measured_grid(tmp_path, capsys):
    from tuning.cli import main

    z = _features(16)
    np.savez(tmp_path / "bump.npz", Height=z, pixel_nm=15.0)
    # the same scan settings as the shipped samples' CLI test: 2 lines of 4 pixels, short runs
    args = ["image", "--sample", str(tmp_path / "bump.npz"), "--lines", "2", "--pixels", "4", "--size-um", "0.05"]
    args += ["--warm-periods", "50", "--lead-periods", "10", "--scan-speed-um-s", "50"]
    assert main([*args, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["sample"] == "bump.npz" and out["size_um"] == pytest.approx(0.05)  # the file's 0.24 um rescaled
    assert len(out["topography_nm"]) == 2 and len(out["topography_nm"][0]) == 4
    assert main([*args[:2], str(tmp_path / "nothing.npz"), *args[3:]]) == 2
    err = capsys.readouterr().err
    assert err.startswith("afmjax: error:") and "--sample" in err and err.count("\n") == 1
    assert main([*args, "--level", "sphere"]) == 2 and "--level" in capsys.readouterr().err


def test_a_measured_sample_images_with_the_instruments_noise(tmp_path, capsys):
    # the tuner judges with thermal and detector noise: images take the same flags; a fixed seed
    # gives the same image, another seed another
    from tuning.cli import main

    np.savez(tmp_path / "bump.npz", Height=_features(16), pixel_nm=15.0)
    args = ["image", "--sample", str(tmp_path / "bump.npz"), "--lines", "2", "--pixels", "4", "--size-um", "0.05"]
    args += ["--warm-periods", "50", "--lead-periods", "10", "--scan-speed-um-s", "50", "--json"]
    args += ["--temperature", "300", "--detector-noise-fm", "100"]
    runs = []
    for seed in (0, 0, 1):
        assert main([*args, "--seed", str(seed)]) == 0
        runs.append(json.loads(capsys.readouterr().out))
    assert runs[0]["noise"] == {"temperature_k": 300.0, "detector_fm": pytest.approx(100.0), "seed": 0}
    assert runs[0]["topography_nm"] == runs[1]["topography_nm"] != runs[2]["topography_nm"]
