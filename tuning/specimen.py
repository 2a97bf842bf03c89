"""A tuning problem made from measured images: blocks of consecutive scan lines, some held out.

A microscope scanning ``scan_lines`` lines over an image of side L visits the rows at
y_k = (k + 1/2) L / ``scan_lines`` (as `afmjax.scan_image` does), each line traced and
retraced with the loop's state carried on. `row_blocks` cuts those lines into blocks of
``lines`` consecutive ones; each block is one surface of the problem, scanned in order from the
engaged state (`tuning.objective`), so that a tuned loop meets the specimen's own features in
the order it will meet them. `split_blocks` alternates the blocks: the even ones are selected
on, the odd ones held out (judged only, on fresh noise streams), so that both halves sample
the whole image and a loop that learned one block's particles is judged on others.
"""

from __future__ import annotations

import dataclasses

import numpy as np

import afmjax as aj
from afmjax.imaging import Sample, line_surfaces

from .problem import Problem, make_problem

__all__ = ["Specimen", "row_blocks", "split_blocks", "sample_problem", "SCAN_LINES", "POINTS"]

SCAN_LINES = 16  # the lines a tuning scan takes over an image (blocks of `Problem.lines` each)
# samples per line: the images' own (`afmjax.imaging.line_surfaces`), so that a loop is tuned on
# the profile `afmjax image --sample` scans (a 100-pixel image is 10x oversampled)
POINTS = 1024


@dataclasses.dataclass(frozen=True, eq=False)
class Specimen:
    """The measured images behind a problem: ``labels`` of its surfaces (the selected blocks),
    the ``held_out`` blocks (`afmjax.Surface`, leading axis a line) and their ``held_out_labels``,
    and what made them (``files``, ``scan_lines``, the image ``size`` [m], each file's
    ``description``)."""

    labels: tuple
    held_out: tuple
    held_out_labels: tuple
    files: tuple
    scan_lines: int
    size: float
    descriptions: tuple = ()

    def judged_held_out(self) -> Specimen:
        """The specimen of the held-out problem: its blocks are the surfaces, none held out."""
        return dataclasses.replace(self, labels=self.held_out_labels, held_out=(), held_out_labels=())

    def record(self) -> dict:
        """Plain values for JSON."""
        return {
            "files": list(self.files),
            "scan_lines": self.scan_lines,
            "size_um": self.size / 1e-6,
            "selected": list(self.labels),
            "held_out": list(self.held_out_labels),
            "descriptions": list(self.descriptions),
        }


def split_blocks(n_blocks: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(selected, held out) block indices: the even blocks, the odd ones."""
    if not (isinstance(n_blocks, int) and n_blocks >= 2):
        raise aj.ParameterError("blocks", n_blocks, "at least 2 blocks (one selected on, one held out)")
    return tuple(range(0, n_blocks, 2)), tuple(range(1, n_blocks, 2))


def row_blocks(smp: Sample, *, scan_lines: int, lines: int, scan_speed: float, points: int = POINTS) -> list:
    """``scan_lines`` lines over ``smp`` cut into blocks of ``lines``: a list of (label,
    `afmjax.Surface` with a leading line axis), line k at y = (k + 1/2) size / ``scan_lines``,
    each sampled at ``points`` positions over the image's width, scanned at ``scan_speed`` [m/s]."""
    if not (isinstance(lines, int) and lines >= 2):
        raise aj.ParameterError("lines", lines, "at least 2 lines per block (scanned in order)")
    if not (isinstance(scan_lines, int) and scan_lines >= 2 * lines and scan_lines % lines == 0):
        raise aj.ParameterError(
            "scan_lines", scan_lines, f"a multiple of the block's {lines} lines, at least two blocks ({2 * lines})"
        )
    ys = (np.arange(scan_lines) + 0.5) * smp.size / scan_lines
    out = []
    for b in range(scan_lines // lines):
        block = ys[b * lines : (b + 1) * lines]
        surface = line_surfaces(smp, block, scan_speed=scan_speed, lead=0.0, e_base=1.0, points=points)
        out.append((f"{smp.name} lines {b * lines}-{(b + 1) * lines - 1}", surface))
    return out


def sample_problem(
    samples, *, scan_lines: int = SCAN_LINES, lines: int = 4, scan_speed: float = 1e-3, points: int = POINTS, **kw
) -> Problem:
    """The tuning problem of the measured ``samples`` (`afmjax.read_sample`'s, one scan size):
    every image's ``scan_lines`` lines in blocks of ``lines`` (`row_blocks`), its even blocks
    selected on and its odd ones held out (`split_blocks`), each line scanned across the image
    at ``scan_speed`` [m/s] (the run's periods follow), ``kw`` the other `Problem` fields."""
    samples = list(samples)
    if not samples:
        raise aj.ParameterError("sample", "", "at least one measured image")
    size = samples[0].size
    for smp in samples[1:]:
        if not np.isclose(smp.size, size, rtol=1e-3):
            raise aj.ParameterError(
                "sample",
                smp.name,
                f"images of one scan size ({samples[0].name}: {size / 1e-6:.4g} um, this "
                f"{smp.size / 1e-6:.4g} um; --size-um sets one)",
            )
    if not (np.isfinite(scan_speed) and scan_speed > 0):
        raise aj.ParameterError("scan_speed", scan_speed, "a speed > 0 m/s")
    for name in ("surfaces", "line_length", "line_shift", "periods", "specimen"):
        if name in kw:
            raise aj.ParameterError(name, kw[name], "left to the images (their blocks, width and scan speed)")
    selected, held = [], []
    for smp in samples:
        blocks = row_blocks(smp, scan_lines=scan_lines, lines=lines, scan_speed=scan_speed, points=points)
        if len(samples) == 1:  # the file's name only where several share the table
            blocks = [(label.removeprefix(f"{smp.name} "), s) for label, s in blocks]
        chosen, out = split_blocks(len(blocks))
        selected += [blocks[i] for i in chosen]
        held += [blocks[i] for i in out]
    params = kw.get("params") or aj.get_preset(kw.get("preset", "tapping")).params
    periods = size / scan_speed * float(np.min(params.drive_frequency))
    specimen = Specimen(
        labels=tuple(label for label, _ in selected),
        held_out=tuple(s for _, s in held),
        held_out_labels=tuple(label for label, _ in held),
        files=tuple(smp.name for smp in samples),
        scan_lines=scan_lines,
        size=size,
        descriptions=tuple(smp.description for smp in samples),
    )
    return make_problem(
        surfaces=tuple(s for _, s in selected),
        specimen=specimen,
        lines=lines,
        line_length=size,
        line_shift=0.0,
        periods=periods,
        scan_speed=scan_speed,
        **kw,
    )
