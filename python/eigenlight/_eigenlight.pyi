"""Type hints of the native module (the Rust half of the package)."""

from __future__ import annotations

import os
from typing import Any, Optional, Union

import numpy as np
import numpy.typing as npt

__version__: str
DEFAULT_THRESHOLD: float
DEFAULT_ANGLE_BINS: int
DEFAULT_STATISTICS_PIXELS: int
DEFAULT_TURBIDITY: float

_Path = Union[str, "os.PathLike[str]"]
_GridLike = Union["Model", "Grid", int, None]

class Grid:
    """The hemisphere grid of light maps: Q×Q cells of a disc over the upper
    hemisphere, each with a direction and a solid angle."""

    def __init__(self, q: int = 21, projection: str = "equidistant") -> None: ...
    @property
    def q(self) -> int: ...
    @property
    def projection(self) -> str: ...
    @property
    def directions(self) -> npt.NDArray[np.float64]:
        """Unit directions of the cells' centres, (cells, 3)."""
    @property
    def solid_angles(self) -> npt.NDArray[np.float64]:
        """Solid angles of the cells in steradians, (cells,)."""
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
    def color_basis(self) -> str:
        """'joint' or 'per-channel'."""
    @property
    def alignment(self) -> str:
        """'major-axis' or 'none'."""
    @property
    def quantization(self) -> str:
        """'f32', 'f16' or 'u8'."""
    @property
    def interpolation(self) -> str: ...
    @property
    def interpolation_space(self) -> str: ...
    @property
    def input_encoding(self) -> str:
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
    images: npt.NDArray[Any], directions: npt.NDArray[np.float64], encoding: Optional[str],
    options: dict[str, Any], progress: Optional[Any] = None,
) -> Model:
    """See eigenlight.compress; `options` holds every shared option by name."""
def compress_dataset(
    path: str, encoding: str, drop_below_horizon: bool, options: dict[str, Any],
    progress: Optional[Any] = None,
) -> Model:
    """See eigenlight.compress_dataset."""
def light_map_from_probe(
    probe: npt.NDArray[np.float32],
    format: Optional[str] = None,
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
def read_image(path: str, encoding: str = "srgb") -> npt.NDArray[np.float32]: ...
def write_image(
    path: str,
    image: npt.NDArray[np.float32],
    exposure_ev: float = 0.0,
    tonemap: str = "clamp",
    encoding: str = "srgb",
    auto_exposure: bool = False,
) -> None: ...
