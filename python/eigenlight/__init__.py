"""eigenlight: PCA-compressed relightable images from OLAT stacks.

Compress a one-light-at-a-time (OLAT) image stack -- a static scene, one
fixed camera, one image per light direction -- into a small relightable
image (a :class:`Model`), and relight it in real time under HDR environment
maps, procedural skies and distant lights. The work is done by the Rust
library; arrays go in and come out as numpy arrays, without copies where
the layout allows, and the GIL is released while compressing and relighting.

Conventions (those of the command-line tool, ``docs/design.md``):

- Light directions point from the scene towards the light, in the RTI
  frame: x image right, y image up, z towards the viewer (the camera looks
  down -z). Lights lie in the upper hemisphere (z > 0).
- Images are (H, W, 3) RGB, row 0 at the top (OpenCV users: reverse its
  BGR channel order, ``img[..., ::-1]``). Float images are linear radiance
  unless ``encoding='srgb'`` says they hold sRGB-encoded values 0 to 1;
  8- and 16-bit images are decoded with their transfer function (sRGB by
  default).
- Long calls (:func:`compress`, :func:`compress_dataset`,
  :meth:`Model.relight_batch`) stop on Ctrl-C with ``KeyboardInterrupt``.
- A *light map* is an array (cells, 3) float64: per cell of the model's
  hemisphere grid, the radiance integrated over the cell (its solid angle
  times the radiance). :attr:`Model.cell_directions` and
  :attr:`Model.cell_solid_angles` say where the cells lie.

- Data in and out as arrays: :func:`read_dataset` and :func:`read_lp` read
  what the command line reads; a :class:`Model` gives its ``basis``,
  ``mean``, ``coefficients``, ``cluster_labels``, ``angles`` and
  ``covered_cells`` as read-only numpy copies; :func:`to_display` turns a
  relit image into the uint8 RGB a PNG would hold.
- Collections of datasets on a Dask cluster: ``eigenlight.dask`` (the
  ``dask`` extra).

Example::

    import numpy as np, eigenlight as el
    images, directions, names = el.read_dataset("dome/")   # (N, H, W, 3), (N, 3)
    model = el.compress(images, directions)
    frame = model.relight(el.light_map_directional([0.3, 0.2, 0.9], grid=model))
    env = model.relight(el.light_map_from_probe("probe.hdr", grid=model))
    plt.imshow(el.to_display(env, exposure_ev="auto"))
"""

from __future__ import annotations

import math
import operator
import os
from typing import Callable, List, Literal, Optional, Sequence, Tuple, Union

import numpy as np

from . import _eigenlight
from ._eigenlight import Grid, Model, __version__, sun_position

__all__ = [
    "Grid",
    "Model",
    "compress",
    "compress_dataset",
    "light_map_directional",
    "light_map_from_probe",
    "read_dataset",
    "read_image",
    "read_lp",
    "sky",
    "sun_position",
    "to_display",
    "write_image",
    "__version__",
]

PathLike = Union[str, "os.PathLike[str]"]
GridLike = Union[Model, Grid, int, None]

# The string options, as type checkers see them.
EncodingName = Literal["srgb", "linear"]
ColorName = Literal["joint", "per-channel"]
AlignName = Literal["auto", "major-axis", "none"]
QuantizeName = Literal["webp", "u8", "f16", "f32"]
InterpolationName = Literal["auto", "direct", "nearest", "rbf", "smooth-rbf", "hsh2"]
InterpolateInName = Literal["linear", "encoded"]
ChooseName = Literal["auto", "off"]
ProjectionName = Literal["equidistant", "equal-area"]
ToneMapName = Literal["clamp", "aces"]
ProbeFormatName = Literal["auto", "latlong", "fisheye", "angular", "mirror-ball"]
Progress = Callable[[str, int, int], object]

# The command line's defaults, from the library.
_DEFAULT_THRESHOLD = _eigenlight.DEFAULT_THRESHOLD
_DEFAULT_ANGLE_BINS = _eigenlight.DEFAULT_ANGLE_BINS
_DEFAULT_STATISTICS_PIXELS = _eigenlight.DEFAULT_STATISTICS_PIXELS


def _images(images) -> np.ndarray:
    """(N, H, W, 3) float32, uint8 or uint16, C-contiguous (no copy when it is one)."""
    a = np.asarray(images)
    if a.ndim != 4 or a.shape[3] != 3:
        raise ValueError(
            f"images of shape {a.shape}: give (N, H, W, 3), one RGB image per light"
            " (stack grey images to 3 channels)"
        )
    if a.dtype in (np.uint8, np.uint16, np.float32):
        return np.ascontiguousarray(a)
    if np.issubdtype(a.dtype, np.floating):
        return np.ascontiguousarray(a, dtype=np.float32)
    raise ValueError(
        f"images of dtype {a.dtype}: give float32 (values), uint8 or uint16 (codes);"
        " scale other integer images to float32 values first"
    )


def _directions(directions, n: Optional[int] = None) -> np.ndarray:
    d = np.asarray(directions, dtype=np.float64)
    if d.ndim == 1 and d.shape[0] == 3 and n is None:
        d = d[None, :]
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"directions of shape {d.shape}: give (N, 3), x y z towards the light")
    # The library checks the count too, but only after the images are
    # copied and decoded: a big stack would take that memory first.
    if n is not None and d.shape[0] != n:
        raise ValueError(f"{n} images but {d.shape[0]} light directions: give one direction per image")
    # Finite, non-zero, above the horizon: checked by the library.
    return np.ascontiguousarray(d)


# The options `compress` and `compress_dataset` share, named as the CLI's flags.
_OPTIONS = (
    "grid", "projection", "components", "color", "align", "threshold", "angle_bins", "uncentred",
    "clusters", "statistics_pixels", "nonnegative", "quantize", "plane_quality", "interpolation",
    "interpolate_in", "budget", "choose", "memory",
)


# Whole-number options and the least value each takes; number options.
_COUNTS = {"grid": 1, "components": 1, "clusters": 1, "angle_bins": 1, "statistics_pixels": 1,
           "plane_quality": 0, "memory": 1}
_NUMBERS = ("threshold", "budget")


def _count(name: str, value):
    """``value`` as an int (numpy integers too), or ValueError naming ``name``."""
    if isinstance(value, bool):
        raise ValueError(f"{name}={value!r}: give a whole number")
    try:
        return operator.index(value)
    except TypeError:
        raise ValueError(f"{name}={value!r}: give a whole number") from None


def _options(arguments: dict) -> dict:
    """The shared options out of a call's arguments (``locals()``), as the
    native module takes them, each checked (a ValueError names it);
    ``choose`` may be a bool."""
    options = {k: arguments[k] for k in _OPTIONS}
    for name, least in _COUNTS.items():
        v = options[name]
        if v is None:
            continue
        v = options[name] = _count(name, v)
        if v < least:
            raise ValueError(f"{name}={v}: give at least {least}")
    for name in _NUMBERS:
        v = options[name]
        if v is None:
            continue
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{name}={v!r}: give a number") from None
        if not math.isfinite(f):
            raise ValueError(f"{name}={v!r}: give a finite number")
        options[name] = f
    if options["choose"] is True:
        options["choose"] = "auto"
    elif options["choose"] is False:
        options["choose"] = "off"
    return options


def _encoding(encoding: Optional[str], input_color: Optional[str]) -> Optional[str]:
    """One transfer function out of ``encoding`` and its command-line name
    ``input_color`` (either may be given; both only if they agree)."""
    if encoding is not None and input_color is not None and encoding != input_color:
        raise ValueError(
            f"encoding={encoding!r} and input_color={input_color!r}: give one (they are the same option)"
        )
    return encoding if encoding is not None else input_color


def _callback(progress):
    if progress is not None and not callable(progress):
        raise ValueError(
            f"progress must be callable as progress(stage, done, total), not {type(progress).__name__}"
        )
    return progress


def compress(
    images,
    directions,
    *,
    encoding: Optional[EncodingName] = None,
    input_color: Optional[EncodingName] = None,
    progress: Optional[Progress] = None,
    budget: Optional[float] = None,
    clusters: Optional[int] = None,
    components: Optional[int] = None,
    color: Optional[ColorName] = None,
    align: Optional[AlignName] = None,
    quantize: Optional[QuantizeName] = None,
    plane_quality: Optional[int] = None,
    interpolation: InterpolationName = "auto",
    interpolate_in: Optional[InterpolateInName] = None,
    choose: Union[bool, ChooseName] = "auto",
    grid: int = 21,
    projection: ProjectionName = "equidistant",
    threshold: float = _DEFAULT_THRESHOLD,
    angle_bins: int = _DEFAULT_ANGLE_BINS,
    uncentred: bool = False,
    nonnegative: bool = False,
    statistics_pixels: int = _DEFAULT_STATISTICS_PIXELS,
    memory: int = 1024,
) -> Model:
    """Compresses an OLAT stack held in arrays into a :class:`Model`.

    Gives the same model, byte for byte, as ``eigenlight compress`` of the
    same images written as files (float32 as EXR/PFM, uint8 as PNG) with the
    same options.

    Args:
        images: (N, H, W, 3) array, one image per light, at least 2 (one
            image cannot be relit: it gives the same picture, scaled, under
            every light; fewer than 10 lights are compressed with fixed
            settings, without cross-validation). float32: values, linear
            unless ``encoding`` says otherwise (other float dtypes are
            converted); uint8 / uint16: 8- / 16-bit codes (code / 255 or
            code / 65535), decoded with ``encoding`` and treated as
            photographs (8-bit budget, cross-validation scored on 8-bit
            codes), as the command line reads 8- and 16-bit PNG/TIFF files.
        directions: (N, 3) directions towards the lights (any length; made
            unit). Directions a hair below the horizon (within 2 degrees)
            are moved onto it; farther below is an error.
        encoding: the images' transfer function, ``'srgb'`` or ``'linear'``.
            Default: ``'srgb'`` for uint8/uint16, ``'linear'`` for floats
            (``'srgb'`` for floats: sRGB-encoded values 0 to 1, such as
            ``uint8_images / 255.0``, decoded to linear). The model records
            it as :attr:`Model.input_encoding`. ``input_color`` is the same
            option under the command line's name.
        progress: called as ``progress(stage, done, total)`` on the calling
            thread when a stage begins (done 0), as it advances (at most 20
            times a second) and when it ends (done == total); an exception
            it raises stops the work and is raised. E.g.
            ``progress=lambda stage, done, total: print(stage, done, total)``.
        budget: bytes per pixel of the whole model file (default 4 for
            uint8, 24 for float images).
        clusters: clustered PCA with K clusters, 1 to 256 (default 16 where
            the image has 4096 pixels a cluster or more).
        components: eigencomponents P (default: the most the budget allows).
        color: ``'joint'`` or ``'per-channel'`` (default: chosen).
        align: ``'auto'``, ``'major-axis'`` or ``'none'`` (default: chosen).
        quantize: ``'webp'`` (a coded model, the default), ``'u8'``,
            ``'f16'`` or ``'f32'``.
        plane_quality: WebP quality 0 to 100 of a coded model's planes
            (default: chosen with P by the rate-distortion chooser).
        interpolation: ``'auto'``, ``'direct'``, ``'nearest'``, ``'rbf'``,
            ``'smooth-rbf'`` or ``'hsh2'``.
        interpolate_in: ``'linear'`` or ``'encoded'`` (default: chosen).
        choose: ``'auto'`` (or True): settings not given are chosen by
            5-fold cross-validation over the lights; ``'off'`` (or False):
            fixed defaults.
        grid, projection, threshold, angle_bins, uncentred, nonnegative,
        statistics_pixels, memory: as the command line's options of the
            same names (``eigenlight compress --help``).

    Raises:
        ValueError: bad shapes, dtypes, non-finite values, directions below
            the horizon, fewer than 2 images, bad or unknown option values
            (the message names the option).
        KeyboardInterrupt: Ctrl-C (the work stops within a fraction of a
            second).
    """
    options = _options(locals())
    enc = _encoding(encoding, input_color)
    imgs = _images(images)
    dirs = _directions(directions, imgs.shape[0])
    return _eigenlight.compress(imgs, dirs, enc, options, _callback(progress))


def compress_dataset(
    path: PathLike,
    *,
    encoding: Optional[EncodingName] = None,
    input_color: Optional[EncodingName] = None,
    progress: Optional[Progress] = None,
    drop_below_horizon: bool = False,
    budget: Optional[float] = None,
    clusters: Optional[int] = None,
    components: Optional[int] = None,
    color: Optional[ColorName] = None,
    align: Optional[AlignName] = None,
    quantize: Optional[QuantizeName] = None,
    plane_quality: Optional[int] = None,
    interpolation: InterpolationName = "auto",
    interpolate_in: Optional[InterpolateInName] = None,
    choose: Union[bool, ChooseName] = "auto",
    grid: int = 21,
    projection: ProjectionName = "equidistant",
    threshold: float = _DEFAULT_THRESHOLD,
    angle_bins: int = _DEFAULT_ANGLE_BINS,
    uncentred: bool = False,
    nonnegative: bool = False,
    statistics_pixels: int = _DEFAULT_STATISTICS_PIXELS,
    memory: int = 1024,
) -> Model:
    """Compresses a dataset on disk -- a folder holding one ``.lp`` light
    file, or the ``.lp`` file -- as ``eigenlight compress`` does (images
    read band by band within ``memory`` MiB). Options as :func:`compress`
    (``progress`` too); ``encoding`` (or ``input_color``, the command
    line's name) is the transfer function of 8/16-bit images, default
    ``'srgb'`` (float files are linear; the model records ``encoding``, as
    the command line does), and ``drop_below_horizon`` leaves lights below
    the horizon out instead of refusing the file.

    Raises:
        FileNotFoundError, OSError: files that cannot be read.
        ValueError: malformed light files or images (the message names the
            file and line), bad option values.
        KeyboardInterrupt: Ctrl-C.
    """
    options = _options(locals())
    enc = _encoding(encoding, input_color) or "srgb"
    return _eigenlight.compress_dataset(
        os.fspath(path), enc, drop_below_horizon, options, _callback(progress)
    )


def light_map_from_probe(
    probe,
    grid: GridLike = None,
    *,
    format: Optional[ProbeFormatName] = None,
    rotate_deg: float = 0.0,
    scale: float = 1.0,
) -> np.ndarray:
    """An HDR environment map prefiltered onto a grid: (cells, 3) float64.

    Args:
        probe: a picture file (``.hdr``, ``.exr``, ``.pfm``, ...; 8-bit
            files are read as linear values, as the command line does) or an
            (H, W, 3) array of linear radiance.
        grid: the model (or :class:`Grid`) the light map is for; None: the
            default grid (Q = 21, equidistant).
        format: ``'latlong'``, ``'fisheye'``, ``'angular'`` or
            ``'mirror-ball'``; None guesses from the size (2:1 is latlong;
            a square image must be named).
        rotate_deg: turns the environment about the zenith (from +x
            towards +y).
        scale: factor on the radiance.
    """
    if isinstance(probe, (str, os.PathLike)):
        name = os.fspath(probe)
        image = _eigenlight.read_image(name, encoding="linear")
    else:
        name = "probe array"
        image = np.asarray(probe)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"probe of shape {image.shape}: give (H, W, 3), RGB last")
        if not np.issubdtype(image.dtype, np.floating):
            raise ValueError(f"probe of dtype {image.dtype}: give linear radiance as floats")
        image = np.ascontiguousarray(image, dtype=np.float32)
    return _eigenlight.light_map_from_probe(
        image, format=format, grid=grid, rotate_deg=rotate_deg, scale=scale, name=name
    )


def light_map_directional(
    directions,
    color=(1.0, 1.0, 1.0),
    *,
    radius_deg: float = 0.0,
    grid: GridLike = None,
) -> np.ndarray:
    """Distant lights as a light map: (cells, 3) float64.

    Args:
        directions: one direction (3,) or several (N, 3) towards the lights
            (any length; z ≥ 0: a direction within 2 degrees below the
            horizon is moved onto it, as :func:`compress` takes lights).
        color: RGB intensity (3,) of every light, or one per light (N, 3),
            in the unit of the input lights (1: as bright as one light of
            the dataset).
        radius_deg: angular radius of each light (0: a point light).
        grid: as for :func:`light_map_from_probe`; an int Q is the
            equidistant grid of that size, as ``compress(grid=Q)``.

    This is what ``eigenlight relight --light x,y,z --light-color r,g,b
    --light-radius deg`` lights with.
    """
    d = _directions(directions)
    try:
        c = np.array(color, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"color {color!r}: give three numbers R G B, or (N, 3) for N lights") from None
    if c.shape == (3,):
        c = np.broadcast_to(c, d.shape)
    if c.shape != d.shape:
        raise ValueError(
            f"color of shape {c.shape} for {d.shape[0]} light(s): give three numbers R G B,"
            f" or ({d.shape[0]}, 3), one colour per light"
        )
    return _eigenlight.light_map_directional(
        d, np.ascontiguousarray(c), radius_deg=radius_deg, grid=grid
    )


def sky(
    sun_elevation_deg: Optional[float] = None,
    sun_azimuth_deg: Optional[float] = None,
    *,
    turbidity: float = _eigenlight.DEFAULT_TURBIDITY,
    date: Optional[Sequence[int]] = None,
    hour: Optional[float] = None,
    latitude_deg: Optional[float] = None,
    longitude_deg: Optional[float] = None,
    utc_offset_hours: float = 0.0,
    grid: GridLike = None,
    rotate_deg: float = 0.0,
) -> np.ndarray:
    """A procedural daylight sky (Preetham et al.) with its sun, as a light
    map: (cells, 3) float64, in the scene's radiance units (absolute: a noon
    sky is very bright; scale the result or expose the image).

    The sun stands at ``sun_elevation_deg`` (above the horizon) and
    ``sun_azimuth_deg`` (compass degrees: 0 north = +y, 90 east = +x), or
    where it stands at ``date`` (year, month, day), local clock ``hour``
    (fractional), ``latitude_deg``, ``longitude_deg`` (east positive) and
    ``utc_offset_hours`` (see :func:`sun_position`).

    At night the sky fades as the command line's time-lapse shows it: the
    Preetham sky is faded below 2 degrees (x0.35 at 0, x7e-4 at -6, the end
    of civil twilight) and a sun lower than -10 degrees gives the -10 degree
    sky (dark, 1e-5 of the horizon's), so a 24-hour loop never fails.
    """
    if date is not None or hour is not None:
        if sun_elevation_deg is not None or sun_azimuth_deg is not None:
            raise ValueError("give either the sun's elevation and azimuth or a date and hour, not both")
        if date is None or hour is None or latitude_deg is None or longitude_deg is None:
            raise ValueError("a sun placed by the clock needs date, hour, latitude_deg and longitude_deg")
        y, m, d = date
        sun_elevation_deg, sun_azimuth_deg = sun_position(
            int(y), int(m), int(d), float(hour), float(latitude_deg), float(longitude_deg),
            float(utc_offset_hours),
        )
    if sun_elevation_deg is None or sun_azimuth_deg is None:
        raise ValueError("give the sun's elevation and azimuth (degrees), or a date and hour")
    return _eigenlight.sky(
        float(sun_elevation_deg), float(sun_azimuth_deg), turbidity=turbidity, grid=grid,
        rotate_deg=rotate_deg,
    )


def read_image(path: PathLike, encoding: EncodingName = "srgb") -> np.ndarray:
    """A picture file as (H, W, 3) float32 linear RGB, read as the command
    line reads dataset images (EXR, HDR, PFM, PNG, JPEG, TIFF; 8/16-bit
    files decoded with ``encoding``, ``'srgb'`` or ``'linear'``)."""
    return _eigenlight.read_image(os.fspath(path), encoding=encoding)


def write_image(
    path: PathLike,
    image,
    *,
    exposure_ev: Union[float, Literal["auto"]] = 0.0,
    tonemap: ToneMapName = "clamp",
    encoding: EncodingName = "srgb",
) -> None:
    """Writes (H, W, 3) linear RGB as a picture, format from the extension.
    EXR, HDR and PFM keep the linear values; PNG, JPEG and TIFF are exposed
    by 2^exposure_ev (``'auto'``: as ``relight --exposure auto``, from the
    image's luminances), tone-mapped (``'clamp'`` or ``'aces'``) and encoded
    (``'srgb'`` or ``'linear'``). The file is written atomically."""
    a, exposure, auto = _display_arguments(image, exposure_ev)
    _eigenlight.write_image(
        os.fspath(path), a, exposure_ev=exposure, tonemap=tonemap, encoding=encoding,
        auto_exposure=auto,
    )


def _display_arguments(image, exposure_ev) -> Tuple[np.ndarray, float, bool]:
    """(H, W, 3) float32 C-contiguous, the exposure in stops and whether it is 'auto'."""
    auto = isinstance(exposure_ev, str) and exposure_ev == "auto"
    if isinstance(exposure_ev, str) and not auto:
        raise ValueError(f"exposure_ev={exposure_ev!r}: give stops (a number) or 'auto'")
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"image of shape {a.shape}: give (H, W, 3), RGB last")
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"image of dtype {a.dtype}: give linear values as floats")
    try:
        exposure = 0.0 if auto else float(exposure_ev)
    except (TypeError, ValueError):
        raise ValueError(f"exposure_ev={exposure_ev!r}: give stops (a number) or 'auto'") from None
    return np.ascontiguousarray(a, dtype=np.float32), exposure, auto


def to_display(
    image,
    *,
    exposure_ev: Union[float, Literal["auto"]] = 0.0,
    tonemap: ToneMapName = "clamp",
    encoding: EncodingName = "srgb",
) -> np.ndarray:
    """(H, W, 3) linear RGB as an (H, W, 3) uint8 RGB picture to show, e.g.
    ``plt.imshow(el.to_display(model.relight(lm), exposure_ev="auto"))``
    in a notebook: the codes :func:`write_image` writes to a PNG with the
    same arguments (exposure by 2^exposure_ev or ``'auto'``, tone map
    ``'clamp'`` or ``'aces'``, transfer ``'srgb'`` or ``'linear'``), as
    ``eigenlight relight --exposure --tonemap`` writes its PNGs. Channels
    are RGB: OpenCV's ``cv2.imshow``/``imwrite`` want ``[..., ::-1]`` (BGR).
    A model made from linear data (``model.input_encoding == 'linear'``) is
    written by the command line with ``encoding='linear'``."""
    a, exposure, auto = _display_arguments(image, exposure_ev)
    return _eigenlight.to_display(
        a, exposure_ev=exposure, tonemap=tonemap, encoding=encoding, auto_exposure=auto
    )


def read_lp(
    path: PathLike, *, drop_below_horizon: bool = False
) -> Tuple[List[str], np.ndarray]:
    """Reads a ``.lp`` light file (or the one ``.lp`` in a folder) with the
    command line's parser: ``(names, directions)``.

    ``names`` are the image paths, the ``.lp`` file's folder joined with
    the names the file writes (which may hold spaces); ``directions`` is
    (N, 3) float64, unit vectors towards the lights in file order, as
    :func:`compress_dataset` uses them (a light within 2 degrees below the
    horizon is moved onto it; farther below is an error unless
    ``drop_below_horizon`` leaves it out). CRLF, tabs, a byte-order mark
    and a missing final newline are accepted.

    Raises:
        FileNotFoundError, OSError: the file cannot be read.
        ValueError: a malformed file; the message names the file and line
            (a count that does not match, a bad number, a zero vector, a
            light below the horizon).
    """
    names, directions = _eigenlight.read_lp(os.fspath(path), drop_below_horizon=drop_below_horizon)
    return [os.fsdecode(n) for n in names], directions


def read_dataset(
    path: PathLike,
    *,
    dtype: Union[Literal["float32", "stored"], type, np.dtype] = "float32",
    encoding: Optional[EncodingName] = None,
    drop_below_horizon: bool = False,
    progress: Optional[Progress] = None,
) -> Tuple[np.ndarray, np.ndarray, List[str]]:
    """Reads a dataset -- a folder holding one ``.lp`` light file, or the
    ``.lp`` file -- with the command line's readers (8/16-bit PNG, JPEG,
    TIFF, float TIFF, EXR, HDR, PFM): ``(images, directions, names)``.

    Args:
        dtype: ``'float32'`` (default): images (N, H, W, 3) float32 of
            linear RGB, 8/16-bit files decoded with ``encoding`` (default
            ``'srgb'``) exactly as :func:`compress_dataset` decodes them,
            float files as stored. ``'stored'``: the samples as the files
            hold them, undecoded -- uint8 for 8-bit, uint16 for 16-bit,
            float32 for float files (all images must then share one type;
            ``encoding`` does not apply). ``el.compress(images, directions,
            encoding=...)`` of either gives :func:`compress_dataset`'s model.
        encoding: transfer function of 8/16-bit files, ``'srgb'`` or
            ``'linear'`` (``dtype='float32'`` only).
        drop_below_horizon: leave lights below the horizon (and their
            images) out instead of refusing the file.
        progress: as for :func:`compress` (one stage, ``'read images'``).

    Returns:
        images (N, H, W, 3), RGB channel order (OpenCV users: its BGR is
        ``images[..., ::-1]``), row 0 at the top; directions (N, 3) float64
        as :func:`read_lp` gives them; names, the image paths (as
        :func:`read_lp`). The images are read in parallel, the whole stack
        in memory (N·H·W·3 values).

    Raises:
        FileNotFoundError, OSError: files that cannot be read.
        ValueError: a malformed light file (file and line named), images of
            unknown format, of different sizes, corrupt or holding NaN/Inf
            (the file named), mixed sample types with ``dtype='stored'``.
        KeyboardInterrupt: Ctrl-C.
    """
    stored = isinstance(dtype, str) and dtype == "stored"
    if not stored:
        try:
            is_float32 = np.dtype(dtype) == np.float32
        except TypeError:
            is_float32 = False
        if not is_float32:
            raise ValueError(
                f"dtype={dtype!r}: use 'float32' (linear values) or 'stored' (the files' own samples)"
            )
    if stored and encoding is not None:
        raise ValueError(
            f"encoding={encoding!r} with dtype='stored': stored samples are not decoded;"
            " decode them with el.compress(..., encoding=) or read with dtype='float32'"
        )
    images, directions, names = _eigenlight.read_dataset(
        os.fspath(path), stored, encoding or "srgb", drop_below_horizon, _callback(progress)
    )
    return images, directions, [os.fsdecode(n) for n in names]
