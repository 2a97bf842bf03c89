"""Measured AFM images as samples: read a height image, level it, and image it like a shipped one.

`read_sample` reads an instrument's file through AFMReader (the TopoStats team's reader, the
``[files]`` extra: Bruker ``.spm``, JPK ``.jpk``, ``.jpk-qi-image``, ``.h5-jpk``, Asylum ``.ibw``,
Gwyddion ``.gwy``, WSxM ``.stp`` and ``.top``, TopoStats ``.topostats``) or a grid of heights in
nm (``.npy``, ``.npz``, ``.csv``, with its pixel size given), levels it (`level_image`: a plane,
then each row's median, as Gwyddion and TopoStats do by default) and returns an
`afmjax.imaging.Sample` whose height between pixel centres is bilinear (`image_sample`).

Orientation: the image's rows are scan lines (y, the slow axis), its columns the fast axis (x),
row 0 at y = 0. A sample is square: a non-square image is cut to the square of its shorter side.
"""

from __future__ import annotations

import os
import re
import warnings

import numpy as np

from .errors import ParameterError
from .imaging import Sample

__all__ = [
    "read_sample",
    "read_image",
    "level_image",
    "image_sample",
    "FORMATS",
    "GRIDS",
    "LEVELS",
    "HEIGHT_CHANNELS",
    "file_format",
]

FORMATS = (".spm", ".jpk", ".jpk-qi-image", ".h5-jpk", ".ibw", ".gwy", ".stp", ".top", ".topostats")
GRIDS = (".npy", ".npz", ".csv")
LEVELS = ("plane+rows", "plane", "rows", "none")
NM = 1e-9

# the height channel each format names, tried in order when no channel is asked for: the trace
# first (a file may hold only the retrace, as AFMReader's JPK example does), then the sensor's
# own height where the instrument records one (the names are AFMReader's, checked on its
# public example files where they exist)
HEIGHT_CHANNELS = {
    ".spm": ("Height", "ZSensor", "Height Sensor"),
    ".gwy": ("Height", "ZSensor", "Topography"),
    ".ibw": ("HeightTracee", "HeightRetrace", "ZSensorTrace"),
    ".jpk": ("height_trace", "height_retrace", "measuredHeight_trace", "measuredHeight_retrace"),
    ".jpk-qi-image": ("height_trace", "height_retrace", "measuredHeight_trace"),
    ".h5-jpk": ("height_trace", "height_retrace", "measuredHeight_trace"),
    ".topostats": ("image", "image_original"),
    ".stp": ("",),
    ".top": ("",),
}


def file_format(path: str) -> str:
    """The format ``path``'s name ends in (one of `FORMATS` or `GRIDS`, else its last suffix)."""
    name = os.path.basename(path).lower()
    for s in sorted(FORMATS + GRIDS, key=len, reverse=True):  # '.jpk-qi-image' before '.jpk'
        if name.endswith(s):
            return s
    return os.path.splitext(name)[1]


def read_image(path: str, *, channel: str | None = None, pixel_nm: float | None = None) -> tuple[np.ndarray, float]:
    """The heights [nm] (rows, columns) of the image in ``path`` and its pixel size [nm].

    An instrument's file (`FORMATS`) is read through AFMReader, its ``channel`` (None: the
    first of the format's `HEIGHT_CHANNELS` the file has; ``.stp``/``.top`` have one; of an
    ``.h5-jpk`` stack the first frame), the pixel size from the file unless ``pixel_nm`` is
    given. A grid (`GRIDS`) is heights in nm: ``.npy`` one
    2-D array, ``.npz`` the array named ``channel`` (or its only array) and optionally
    ``pixel_nm``, ``.csv`` rows of comma-separated heights; its pixel size is ``pixel_nm``.
    Raises `ParameterError` naming what is wrong (no such file, format, channel, a non-finite
    or non-2-D image)."""
    heights, pixel, _ = _read_image(path, channel=channel, pixel_nm=pixel_nm)
    return heights, pixel


def _read_image(path: str, *, channel: str | None, pixel_nm: float | None):
    """`read_image`'s heights and pixel size, and the channel it read (None for a grid's only array)."""
    if not os.path.isfile(path):
        raise ParameterError("sample", path, "an existing file")
    # an empty file (an interrupted download) sends AFMReader's .gwy and .spm readers into an
    # endless loop of empty reads; so does a .gwy without Gwyddion's magic number
    if os.path.getsize(path) == 0:
        raise ParameterError("sample", path, "a file with an image in it (this one has 0 bytes)")
    suffix = file_format(path)
    if suffix == ".gwy":
        with open(path, "rb") as fh:
            if fh.read(4) != b"GWYP":
                raise ParameterError("sample", path, "a Gwyddion file (it begins with GWYP)")
    if suffix in GRIDS:
        heights, pixel = _read_grid(path, suffix, channel)
        pixel = pixel_nm if pixel_nm is not None else pixel
        if pixel is None:
            raise ParameterError("pixel_nm", None, f"the pixel size [nm] of a {suffix} grid (--pixel-nm)")
    elif suffix in FORMATS:
        heights, pixel, channel = _read_instrument(path, suffix, channel)
        pixel = pixel_nm if pixel_nm is not None else pixel
    else:
        raise ParameterError("sample", path, f"a file ending in one of {', '.join(FORMATS + GRIDS)}")
    heights = np.asarray(heights, dtype=float)
    if heights.ndim == 3:  # a stack of frames (.h5-jpk): the first
        heights = heights[0]
    if heights.ndim != 2 or min(heights.shape) < 2:
        raise ParameterError("sample", path, f"a 2-D image of at least 2 x 2 pixels (this is {heights.shape})")
    if not np.all(np.isfinite(heights)):
        bad = int(np.sum(~np.isfinite(heights)))
        raise ParameterError("sample", path, f"finite heights ({bad} pixels are NaN or infinite)")
    if not (pixel is not None and np.isfinite(pixel) and pixel > 0):
        raise ParameterError("pixel_nm", pixel, "a pixel size > 0 nm (the file gives none: --pixel-nm)")
    return heights, float(pixel), channel


def _read_grid(path: str, suffix: str, channel: str):
    try:
        if suffix == ".npy":
            return np.load(path, allow_pickle=False), None
        if suffix == ".csv":
            return np.loadtxt(path, delimiter=",", ndmin=2), None
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as err:
        raise ParameterError("sample", path, f"a readable {suffix} grid of heights in nm ({err})") from None
    pixel = float(arrays.pop("pixel_nm")) if "pixel_nm" in arrays else None
    if channel is not None and channel in arrays:
        return arrays[channel], pixel
    if len(arrays) == 1:
        return next(iter(arrays.values())), pixel
    raise ParameterError("channel", channel, f"one of the file's arrays: {', '.join(arrays)}")


def _read_instrument(path: str, suffix: str, channel: str | None):
    """(image, pixel size, the channel read): ``channel``, or the first of the format's
    `HEIGHT_CHANNELS` that the file has."""
    names = HEIGHT_CHANNELS[suffix] if channel is None else (channel,)
    for name in names:
        try:
            return (*_read_channel(path, suffix, name), name)
        except ParameterError as err:
            if err.name != "channel" or channel is not None:
                raise
            found = err.allowed
    raise ParameterError("channel", None, f"a height channel: none of {', '.join(names)} ({found}); --channel")


def _read_channel(path: str, suffix: str, channel: str):
    try:
        import AFMReader.general_loader  # noqa: F401 -- imports every reader, each enabling its log
        from loguru import logger
    except ImportError:
        raise ParameterError("sample", path, f"AFMReader to read {suffix} files: pip install 'afmjax[files]'") from None
    logger.disable("AFMReader")  # it logs every step to stderr
    try:
        if suffix == ".topostats":
            from AFMReader.topostats import load_topostats

            data = load_topostats(path)
            key = channel if channel in data else "image"
            if key not in data:
                images = [k for k in ("image", "image_original") if k in data]
                raise ParameterError("channel", channel, f"one of {', '.join(images)}")
            return data[key], data["pixel_to_nm_scaling"]
        if suffix in (".stp", ".top"):
            from AFMReader import stp, top

            image, pixel = (stp.load_stp if suffix == ".stp" else top.load_top)(path)
            if suffix == ".top":
                image = image * _top_z_correction(path)
            return image, pixel
        if suffix == ".jpk-qi-image":  # a JPK TIFF like .jpk; AFMReader 0.0.7's loader does not route it
            from AFMReader.jpk import load_jpk

            try:
                return load_jpk(path, channel)
            except ValueError as err:
                raise ParameterError("channel", channel, f"a channel of this {suffix} file ({err})") from None
        from AFMReader.general_loader import LoadFile

        image, pixel = LoadFile(path, channel).load()
    except ParameterError:
        raise
    except Exception as err:  # noqa: BLE001 -- every reader raises its own kinds
        raise ParameterError("sample", path, f"a {suffix} file AFMReader can read ({err})") from None
    if pixel is None:  # AFMReader's loader hands its error back in place of the image
        raise ParameterError("channel", channel, f"a channel of this {suffix} file ({image})")
    return image, pixel


_Z_UNITS = {"nm": 1.0, "µm": 1e3, "um": 1e3, "Å": 0.1, "A": 0.1, "pm": 1e-3}


def _top_z_correction(path: str) -> float:
    """The factor that corrects AFMReader 0.0.7's ``.top`` heights: it scales the image to the
    header's 'Z Amplitude' read without its decimals and unit (59 for '59.7449 nm'); this reads
    the number whole, with its unit."""
    with open(path, "rb") as fh:
        start = fh.read(150).decode("latin-1")
        size = re.search(r"Image header size: (\d+)", start)
        fh.seek(0)
        header = fh.read(int(size.group(1)) if size else 4096).decode("latin-1")
    whole = re.search(r"Z Amplitude: ([0-9.eE+-]+)\s*(\S+)", header)
    truncated = re.search(r"Z Amplitude: (\d+)", header)
    if whole is None or truncated is None or float(truncated.group(1)) == 0:
        return 1.0
    true_nm = float(whole.group(1)) * _Z_UNITS.get(whole.group(2), 1.0)
    return true_nm / float(truncated.group(1))


def level_image(heights, level: str = "plane+rows") -> np.ndarray:
    """``heights`` levelled: 'plane' subtracts the least-squares plane a + b x + c y (the
    sample's tilt), 'rows' each row's median (scan lines' offsets), 'plane+rows' both (each row's
    offset and one slope along the rows), 'none' nothing; then the background's median is 0.
    Each is fitted twice, the second time on the background alone: pixels more than 3 robust
    standard deviations (1.4826 MAD) from the first pass's level are features and left out, so
    that a tall feature does not tilt the plane under it (TopoStats levels in two passes too)."""
    if level not in LEVELS:
        raise ParameterError("level", level, f"one of {', '.join(LEVELS)}")
    z = np.array(heights, dtype=float)
    if level == "none":
        return z - np.median(z)
    first = _levelled(z, level, np.ones(z.shape, bool))
    spread = 1.4826 * np.median(np.abs(first - np.median(first)))
    background = np.abs(first - np.median(first)) <= 3.0 * max(spread, 1e-12 * max(np.ptp(z), 1.0))
    out = _levelled(z, level, background)
    return out - np.median(out[background])


def _levelled(z, level: str, use) -> np.ndarray:
    """``z`` less what ``level`` removes, fitted on the pixels ``use``: a plane by least
    squares; rows by their medians; both as each row's own offset with one slope along the rows
    (the plane's slope across them is the rows' offsets: a least-squares slope within rows,
    exact for a tilt under scan-line offsets whatever pixels are used). A row with none of the
    pixels ``use``: its median over all of them."""
    rows, cols = np.indices(z.shape)
    cols = cols.astype(float)
    if level == "plane":
        a = np.column_stack([np.ones(z.size), cols.ravel(), rows.ravel()])
        coef, *_ = np.linalg.lstsq(a[use.ravel()], z[use], rcond=None)
        return z - (a @ coef).reshape(z.shape)
    if level == "plane+rows":
        n = use.sum(axis=1, keepdims=True)
        x_mean = np.sum(np.where(use, cols, 0.0), axis=1, keepdims=True) / np.maximum(n, 1)
        z_mean = np.sum(np.where(use, z, 0.0), axis=1, keepdims=True) / np.maximum(n, 1)
        dx = np.where(use, cols - x_mean, 0.0)
        slope = np.sum(dx * (z - z_mean)) / max(np.sum(dx * dx), 1e-300)
        z = z - slope * cols
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a row without background: NaN, replaced
        background = np.nanmedian(np.where(use, z, np.nan), axis=1)
    return z - np.where(np.isfinite(background), background, np.median(z, axis=1))[:, None]


def image_sample(heights_nm, pixel_nm: float, *, name: str = "image", description: str = "") -> Sample:
    """A `Sample` of the height image ``heights_nm`` [nm] (rows along y) with square pixels of
    ``pixel_nm`` [nm]: bilinear between pixel centres (at (i + 1/2) x the pixel), the edge pixels'
    heights beyond them; cut to the square of the shorter side."""
    z = np.asarray(heights_nm, dtype=float)
    n = min(z.shape)
    z = z[:n, :n] * NM
    pixel = pixel_nm * NM
    size = n * pixel

    def height(x, y):
        u = np.clip(np.asarray(x, dtype=float) / pixel - 0.5, 0.0, n - 1.0)
        v = np.clip(np.asarray(y, dtype=float) / pixel - 0.5, 0.0, n - 1.0)
        i0 = np.minimum(np.floor(u).astype(int), n - 2)
        j0 = np.minimum(np.floor(v).astype(int), n - 2)
        fu, fv = u - i0, v - j0
        low = (1 - fu) * z[j0, i0] + fu * z[j0, i0 + 1]
        high = (1 - fu) * z[j0 + 1, i0] + fu * z[j0 + 1, i0 + 1]
        return (1 - fv) * low + fv * high

    return Sample(name, size, height, description=description)


def read_sample(
    path: str,
    *,
    channel: str | None = None,
    level: str = "plane+rows",
    pixel_nm: float | None = None,
    size_um: float | None = None,
) -> Sample:
    """The measured image in ``path`` as a `Sample` (`read_image`, `level_image`, `image_sample`):
    its ``channel`` (None: its height, `HEIGHT_CHANNELS`), levelled by ``level``, its pixel
    size from the file or ``pixel_nm`` [nm], or scaled so that the image's width is ``size_um`` [um]."""
    if level not in LEVELS:
        raise ParameterError("level", level, f"one of {', '.join(LEVELS)}")
    heights, pixel, channel = _read_image(path, channel=channel, pixel_nm=pixel_nm)
    used = f", channel {channel}" if channel else ""
    if size_um is not None:
        if not (np.isfinite(size_um) and size_um > 0):
            raise ParameterError("size_um", size_um, "a width > 0 um")
        pixel = size_um * 1e3 / heights.shape[1]
    z = level_image(heights, level)
    n = min(z.shape)
    rows, cols = heights.shape
    cut = f", cut to {n} x {n}" if rows != cols else ""
    text = (
        f"{os.path.basename(path)}{used}: {rows} x {cols} pixels of {pixel:.4g} nm{cut}, levelled {level}, "
        f"heights {np.ptp(z[:n, :n]):.3g} nm peak to peak"
    )
    return image_sample(z, pixel, name=os.path.basename(path), description=text)
