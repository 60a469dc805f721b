"""Top-view plots of camera centres, against reference centres after an evaluation.

matplotlib is imported when a plot is drawn, not with this module.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .evaluate import EvaluationResult


class PngUnavailable(RuntimeError):
    """No PNG can be written in this process (:func:`png_encoder_works`)."""


@functools.cache
def png_encoder_works() -> bool:
    """Whether Pillow (matplotlib's PNG writer) can encode a PNG in this process.

    Not when pycolmap was loaded before Python's zlib: pycolmap's extension exports its own
    zlib, Pillow's encoder then binds to it and the process aborts ("corrupted size vs.
    prev_size"). ``import colmap_sdr`` loads zlib first, but a script may have imported pycolmap
    before. Probed once, in a forked child, so that the abort cannot take this process down.
    """
    if not hasattr(os, "fork"):
        return True
    pid = os.fork()
    if pid == 0:  # the child: encode, then leave without running any of the parent's cleanup
        code = 1
        try:
            import io

            import numpy
            from PIL import Image

            pixels = numpy.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=numpy.uint8)
            Image.fromarray(pixels).save(io.BytesIO(), format="PNG")
            code = 0
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    return os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0


def top_view_axes(centres: np.ndarray) -> np.ndarray:
    """The two principal directions of ``centres`` (rows of a (2, 3) array), for a top view.

    Captures spread their cameras around or along the object far more than up and down, so the
    plane of the two largest principal axes is the ground plane seen from above.
    """
    centres = np.asarray(centres, dtype=np.float64)
    if centres.ndim != 2 or centres.shape[1] != 3 or centres.shape[0] == 0:
        raise ValueError(f"{centres.shape=} but expected (n, 3) with n >= 1")
    _, _, vt = np.linalg.svd(centres - centres.mean(axis=0), full_matrices=True)
    return vt[:2]


def plot_top_view(
    path: str | os.PathLike,
    centres: np.ndarray,
    *,
    reference_centres: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Write a PNG of camera centres seen from above, optionally against matched reference centres.

    Parameters
    ----------
    path : str or PathLike
        PNG file to write; its folder must exist.
    centres : ndarray, shape (n, 3)
        Camera centres (aligned to the reference frame when a reference is given).
    reference_centres : ndarray, shape (n, 3), optional
        Reference centres, row k matching ``centres[k]``; drawn as circles joined to the estimate.
    title : str
        Figure title.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    PngUnavailable
        This process cannot encode a PNG (:func:`png_encoder_works`); nothing is written.
    """
    if not png_encoder_works():
        raise PngUnavailable(
            "no PNG can be written in this process: pycolmap was imported before colmap_sdr "
            "(or Python's zlib), and Pillow's PNG encoder would abort it; import colmap_sdr first")
    # The object-oriented Figure API needs no GUI backend and leaves pyplot's global state alone.
    from matplotlib.figure import Figure

    centres = np.asarray(centres, dtype=np.float64)
    axes_3d = top_view_axes(centres if reference_centres is None else reference_centres)
    est_2d = centres @ axes_3d.T
    figure = Figure(figsize=(6, 6), dpi=100)
    ax = figure.add_subplot()
    if reference_centres is not None:
        reference_centres = np.asarray(reference_centres, dtype=np.float64)
        if reference_centres.shape != centres.shape:
            raise ValueError(f"{reference_centres.shape=} but expected {centres.shape} like centres")
        ref_2d = reference_centres @ axes_3d.T
        for a, b in zip(est_2d, ref_2d):
            ax.plot([a[0], b[0]], [a[1], b[1]], color="0.6", linewidth=0.8)
        ax.scatter(ref_2d[:, 0], ref_2d[:, 1], facecolors="none", edgecolors="tab:green",
                   s=40, label="reference")
    ax.scatter(est_2d[:, 0], est_2d[:, 1], marker="x", color="tab:blue", s=30, label="estimate")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("first principal axis")
    ax.set_ylabel("second principal axis")
    ax.set_title(title or "camera centres, top view")
    ax.legend(loc="best")
    path = Path(path)
    figure.savefig(path)
    return path


def plot_evaluation(result: EvaluationResult, path: str | os.PathLike) -> Path:
    """Top view of the aligned estimated centres against the reference centres (PNG)."""
    return plot_top_view(
        path, result.aligned_centres, reference_centres=result.reference_centres,
        title=f"{result.num_registered}/{result.num_reference_images} registered, median centre "
              f"error {result.median_centre_error_m:.3g}",
    )
