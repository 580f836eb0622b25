"""Type hints of the native module (the Rust half of the package)."""

from __future__ import annotations

import os
from typing import Any, Literal, Optional, Union

import numpy as np
import numpy.typing as npt

__version__: str
DEFAULT_THRESHOLD: float
DEFAULT_ANGLE_BINS: int
DEFAULT_STATISTICS_PIXELS: int
DEFAULT_TURBIDITY: float

_Path = Union[str, "os.PathLike[str]"]
_GridLike = Union["Model", "Grid", int, None]
_Encoding = Literal["srgb", "linear"]
_ToneMap = Literal["clamp", "aces"]
_Projection = Literal["equidistant", "equal-area"]
_ProbeFormat = Literal["auto", "latlong", "fisheye", "angular", "mirror-ball"]

class Grid:
    """The hemisphere grid of light maps: Q×Q cells of a disc over the upper
    hemisphere, each with a direction and a solid angle."""

    def __init__(self, q: int = 21, projection: _Projection = "equidistant") -> None: ...
    @property
    def q(self) -> int: ...
    @property
    def projection(self) -> _Projection: ...
    @property
    def directions(self) -> npt.NDArray[np.float64]:
        """Unit directions of the cells' centres, (cells, 3)."""
    @property
    def solid_angles(self) -> npt.NDArray[np.float64]:
        """Solid angles of the cells in steradians, (cells,)."""
    @property
    def raster_indices(self) -> npt.NDArray[np.int64]:
        """Each cell's (row, column) in the Q×Q raster, (cells, 2): row 0 at
        the top (+y), column 0 at the left (-x)."""
    def raster(self, values: npt.ArrayLike, fill: float = ...) -> npt.NDArray[np.float64]:
        """Values per cell (..., cells) laid into the raster: (..., Q, Q)
        float64, ``fill`` (NaN) outside the disc; e.g.
        ``plt.imshow(m.grid.raster(m.basis[0, 0, 0]))``."""
    def __len__(self) -> int: ...
    def __eq__(self, other: object) -> bool:
        """Equal Q and projection (the same cells)."""
    def __hash__(self) -> int: ...

class Model:
    """A relightable image: what :func:`eigenlight.compress` makes, or a
    legacy RTI file (.ptm, .rti) read as one. Picklable (as its file's bytes)."""

    @staticmethod
    def load(path: _Path) -> Model:
        """Reads a model file: eigenlight's .safetensors, or .ptm (PTM 1.2) /
        .rti (HSH) read as a model."""
    @staticmethod
    def from_bytes(data: Union[bytes, bytearray]) -> Model:
        """A model from the bytes of a model file."""
    def save(self, path: _Path) -> None:
        """Writes the model file (.safetensors), atomically; any other
        extension is a ValueError (no other format is written)."""
    def to_bytes(self) -> bytes:
        """The bytes of the model file."""
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def components(self) -> int:
        """Eigencomponents P."""
    @property
    def clusters(self) -> int:
        """Clusters K (1: one basis for all pixels)."""
    @property
    def lights(self) -> int:
        """Lights of the dataset it was made from."""
    @property
    def bytes_per_pixel(self) -> float: ...
    @property
    def shape(self) -> tuple[int, int, int]:
        """The shape of a relit image, (H, W, 3)."""
    @property
    def color_basis(self) -> Literal["joint", "per-channel"]: ...
    @property
    def alignment(self) -> Literal["major-axis", "none"]: ...
    @property
    def quantization(self) -> Literal["webp", "u8", "f16", "f32"]:
        """How the coefficients are stored ('webp': a coded model's planes)."""
    @property
    def interpolation(self) -> Literal["auto", "direct", "nearest", "rbf", "smooth-rbf", "hsh2"]: ...
    @property
    def interpolation_space(self) -> Literal["linear", "encoded"]: ...
    @property
    def input_encoding(self) -> _Encoding:
        """Transfer function of the images it was made from ('srgb', 'linear')."""
    @property
    def centred(self) -> bool: ...
    @property
    def energy(self) -> list[float]:
        """Fraction of the energy per eigencomponent."""
    @property
    def info(self) -> dict[str, Any]:
        """Settings and figures; 'selection' is the cross-validated choice
        (parsed JSON) or None."""
    @property
    def grid(self) -> Grid:
        """The model's light-map grid."""
    @property
    def cell_directions(self) -> npt.NDArray[np.float64]:
        """Unit directions of the grid cells' centres, (cells, 3)."""
    @property
    def cell_solid_angles(self) -> npt.NDArray[np.float64]:
        """Solid angles of the grid cells in steradians, (cells,)."""
    @property
    def basis(self) -> npt.NDArray[np.float32]:
        """The eigencomponents, (K, P, S, cells): per cluster and component
        a map over the grid's cells (aligned frame); S = 1 per-channel (one
        grey map for R, G and B), 3 joint (R, G, B maps). A read-only copy."""
    @property
    def mean(self) -> Optional[npt.NDArray[np.float32]]:
        """The mean map per cluster, (K, S, cells); None when uncentred. A
        read-only copy."""
    @property
    def coefficients(self) -> npt.NDArray[np.float32]:
        """The coefficients decoded to float32, (H, W, sets, P): sets = 3
        per-channel (R, G, B), 1 joint. A new read-only array each access."""
    @property
    def cluster_labels(self) -> npt.NDArray[np.uint16]:
        """Each pixel's cluster, (H, W), 0 to K-1. A read-only copy."""
    @property
    def angles(self) -> npt.NDArray[np.float32]:
        """Each pixel's alignment angle in radians, (H, W) (0 unaligned)."""
    @property
    def covered_cells(self) -> npt.NDArray[np.bool_]:
        """The grid cells the capture's lights covered, (cells,)."""
    def relight(
        self,
        light_map: npt.ArrayLike,
        components: Optional[int] = None,
        out: Any = None,
    ) -> npt.NDArray[np.float32]:
        """Relights under one light map (cells, 3): (H, W, 3) float32 linear
        RGB (negative sums written as 0). ``components`` uses only the
        first K eigencomponents; ``out`` (C-contiguous float32 (H, W, 3): a
        numpy array, or what numpy views without a copy, such as a CPU
        torch tensor) receives the image and is returned. The GIL is
        released."""
    def relight_batch(
        self,
        light_maps: npt.ArrayLike,
        components: Optional[int] = None,
        out: Any = None,
    ) -> npt.NDArray[np.float32]:
        """Relights under N light maps (N, cells, 3): (N, H, W, 3) float32,
        in one call (``out`` as for :meth:`relight`); stops on Ctrl-C. Per
        frame it is no faster than :meth:`relight` with ``out=`` in a loop
        (measured at 320x240: 0.38-0.47 ms against 0.34 ms a frame); it saves
        the loop, not the per-pixel sums."""

def compress(
    images: npt.NDArray[Any], directions: npt.NDArray[np.float64], encoding: Optional[_Encoding],
    options: dict[str, Any], progress: Optional[Any] = None,
) -> Model:
    """See eigenlight.compress; `options` holds every shared option by name."""
def compress_dataset(
    path: str, encoding: _Encoding, drop_below_horizon: bool, options: dict[str, Any],
    progress: Optional[Any] = None,
) -> Model:
    """See eigenlight.compress_dataset."""
def row_tiles(n: int, count: int) -> list[tuple[int, int]]:
    """`count` runs of 0..n as (first, length), none empty."""
def tiling_plan(
    path: str, encoding: _Encoding, drop_below_horizon: bool, options: dict[str, Any],
) -> dict[str, Any]:
    """See eigenlight.dask.compress_tiled: width, height, lights, stage_values, stage_bytes."""
def stage_images(
    path: str, encoding: _Encoding, drop_below_horizon: bool, options: dict[str, Any],
    stage: str, values: str, images: list[int],
) -> bool:
    """See eigenlight.dask.compress_tiled."""
def compress_tile(
    path: str, encoding: _Encoding, drop_below_horizon: bool, options: dict[str, Any],
    stage: Optional[str], stage_values: str, first_row: int, rows: int, output: str,
) -> dict[str, int]:
    """See eigenlight.dask.compress_tiled."""
def compress_from_tiles(
    path: str, encoding: _Encoding, drop_below_horizon: bool, options: dict[str, Any],
    stage: Optional[str], stage_values: str, tiles: list[str],
) -> Model:
    """See eigenlight.dask.compress_tiled."""
def light_map_from_probe(
    probe: npt.NDArray[np.float32],
    format: Optional[_ProbeFormat] = None,
    grid: _GridLike = None,
    rotate_deg: float = 0.0,
    scale: float = 1.0,
    name: str = "probe",
) -> npt.NDArray[np.float64]: ...
def light_map_directional(
    directions: npt.NDArray[np.float64],
    colors: npt.NDArray[np.float64],
    radius_deg: float = 0.0,
    grid: _GridLike = None,
) -> npt.NDArray[np.float64]: ...
def sky(
    sun_elevation_deg: float,
    sun_azimuth_deg: float,
    turbidity: float = ...,
    grid: _GridLike = None,
    rotate_deg: float = 0.0,
) -> npt.NDArray[np.float64]: ...
def sun_position(
    year: int,
    month: int,
    day: int,
    hour: float,
    latitude_deg: float,
    longitude_deg: float,
    utc_offset_hours: float = 0.0,
) -> tuple[float, float]:
    """The sun's (elevation, compass azimuth) in degrees at a date, local
    clock hour and place (latitude north, longitude east, UTC offset in hours)."""
def read_image(path: str, encoding: _Encoding = "srgb") -> npt.NDArray[np.float32]: ...
def write_image(
    path: str,
    image: npt.NDArray[np.float32],
    exposure_ev: float = 0.0,
    tonemap: _ToneMap = "clamp",
    encoding: _Encoding = "srgb",
    auto_exposure: bool = False,
) -> None: ...
def to_display(
    image: npt.NDArray[np.float32],
    exposure_ev: float = 0.0,
    tonemap: _ToneMap = "clamp",
    encoding: _Encoding = "srgb",
    auto_exposure: bool = False,
) -> npt.NDArray[np.uint8]:
    """See eigenlight.to_display."""
def read_lp(
    path: str, drop_below_horizon: bool = False
) -> tuple[list[str], npt.NDArray[np.float64]]:
    """See eigenlight.read_lp ."""
def read_dataset(
    path: str, stored: bool, encoding: _Encoding, drop_below_horizon: bool,
    progress: Optional[Any] = None,
) -> tuple[npt.NDArray[Any], npt.NDArray[np.float64], list[str]]:
    """See eigenlight.read_dataset."""

def _names() -> dict[str, list[str]]:
    """The names each string option takes, from the library's own lists
    (the package's Literal type hints are tested against them)."""
