//! The native half of the `eigenlight` Python package (`eigenlight._eigenlight`):
//! thin wrappers over the library that take and give numpy arrays. The
//! package's `__init__.py` converts what users pass (dtypes, layouts, paths)
//! and documents the API; this module checks shapes again, releases the GIL
//! for the work, and turns library errors into Python exceptions carrying
//! the library's messages.

// pyo3's generated wrappers convert errors with `?` in ways clippy flags.
#![allow(clippy::useless_conversion)]

use eigenlight::image::{Encoding, RgbImage};
use eigenlight::input::dataset::{Dataset, OpenOptions, StageValues};
use eigenlight::input::imageio::{self, WriteOptions};
use eigenlight::input::lp::BelowHorizon;
use eigenlight::model::grid::{HemisphereGrid, Projection};
use eigenlight::model::{Model, load_model};
use eigenlight::named::Named;
use eigenlight::precompute::choose::{self, Request};
use eigenlight::precompute::compress::{CompressOptions, GivenSettings};
use eigenlight::precompute::tiles;
use eigenlight::progress::Progress;
use eigenlight::synthesis::light::sky::{Sky, SkyParams};
use eigenlight::synthesis::light::{EnvFormat, LightMap};
use eigenlight::synthesis::relight::{EigenNumbers, Relighter, SEQUENCE_FRAMES};
use numpy::ndarray::{ArrayView3, Axis};
use numpy::{
    PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray2, PyReadonlyArray3,
    PyReadonlyArray4, PyUntypedArrayMethods,
};
use pyo3::exceptions::{
    PyFileNotFoundError, PyIsADirectoryError, PyOSError, PyPermissionError, PyValueError,
};
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::Duration;

/// A library error as the Python exception a caller expects: files that
/// cannot be read are `OSError` (`FileNotFoundError`, `PermissionError`),
/// bad contents and bad values `ValueError`; the message is the library's,
/// with its cause.
fn py_err(e: eigenlight::Error) -> PyErr {
    let msg = message(&e);
    match &e {
        eigenlight::Error::Io { source, .. } => match source.kind() {
            std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(msg),
            std::io::ErrorKind::PermissionDenied => PyPermissionError::new_err(msg),
            _ => PyOSError::new_err(msg),
        },
        _ => PyValueError::new_err(msg),
    }
}

/// A library error's message, with its causes.
fn message(e: &eigenlight::Error) -> String {
    let mut msg = e.to_string();
    let mut source = std::error::Error::source(e);
    while let Some(s) = source {
        msg.push_str(": ");
        msg.push_str(&s.to_string());
        source = s.source();
    }
    msg
}

/// How often a long call wakes to look for signals (Ctrl-C) and to report
/// progress.
const POLL: Duration = Duration::from_millis(50);

/// A stage as the progress callback hears of it.
enum Event {
    Begin(String, u64),
    End,
}

/// The [`Progress`] of a long call: it records stages and steps from the
/// library's threads (no Python there) for the calling thread to report,
/// and tells the library to stop once the caller has seen a signal.
#[derive(Default)]
struct Watch {
    cancel: AtomicBool,
    events: Mutex<Vec<Event>>,
    done: AtomicU64,
}

impl Progress for Watch {
    fn begin(&self, stage: &str, total: u64) {
        self.done.store(0, Ordering::Relaxed);
        if let Ok(mut e) = self.events.lock() {
            e.push(Event::Begin(stage.to_string(), total));
        }
    }
    fn advance(&self, steps: u64) {
        self.done.fetch_add(steps, Ordering::Relaxed);
    }
    fn end(&self) {
        if let Ok(mut e) = self.events.lock() {
            e.push(Event::End);
        }
    }
    fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }
}

/// What the calling thread tells the callback: the stage in progress.
#[derive(Default)]
struct Reported {
    stage: Option<(String, u64)>,
    done: u64,
}

impl Reported {
    /// Calls `callback(stage, done, total)` for the stages begun and ended
    /// since the last call and for the steps done in the current one.
    fn report(&mut self, watch: &Watch, callback: &Bound<'_, PyAny>) -> PyResult<()> {
        let events: Vec<Event> = match watch.events.lock() {
            Ok(mut e) => std::mem::take(&mut *e),
            Err(_) => Vec::new(),
        };
        for event in events {
            match event {
                Event::Begin(stage, total) => {
                    callback.call1((stage.as_str(), 0u64, total))?;
                    self.stage = Some((stage, total));
                    self.done = 0;
                }
                Event::End => {
                    if let Some((stage, total)) = self.stage.take() {
                        callback.call1((stage.as_str(), total, total))?;
                    }
                }
            }
        }
        if let Some((stage, total)) = &self.stage {
            let done = watch.done.load(Ordering::Relaxed).min(*total);
            if done != self.done {
                self.done = done;
                callback.call1((stage.as_str(), done, *total))?;
            }
        }
        Ok(())
    }
}

/// Runs `work` on a thread of its own with the GIL released, while the
/// calling thread wakes every [`POLL`] to run Python's signal handlers
/// (Ctrl-C raises `KeyboardInterrupt` there) and the `progress` callback.
/// A signal handler's or the callback's exception stops the work at its
/// next checkpoint (the library's `Error::Cancelled`) and is raised.
fn interruptible<T: Send>(
    py: Python<'_>,
    progress: Option<&Bound<'_, PyAny>>,
    work: impl FnOnce(&dyn Progress) -> eigenlight::Result<T> + Send,
) -> PyResult<T> {
    let watch = Watch::default();
    let mut reported = Reported::default();
    // The work's result, and the signal that it is there.
    let slot: (Mutex<Option<eigenlight::Result<T>>>, Condvar) = Default::default();
    std::thread::scope(|scope| {
        let (watch, slot) = (&watch, &slot);
        let worker = scope.spawn(move || {
            let result = work(watch);
            if let Ok(mut s) = slot.0.lock() {
                *s = Some(result);
            }
            slot.1.notify_all();
        });
        loop {
            let got = py.detach(|| {
                let guard = slot.0.lock().ok()?;
                let (mut guard, _) = slot
                    .1
                    .wait_timeout_while(guard, POLL, |r| r.is_none())
                    .ok()?;
                guard.take()
            });
            let looked = py.check_signals().and_then(|()| match progress {
                Some(cb) => reported.report(watch, cb),
                None => Ok(()),
            });
            match (got, looked) {
                (Some(result), Ok(())) => {
                    let _ = py.detach(|| worker.join());
                    return result.map_err(py_err);
                }
                (None, Ok(())) if worker.is_finished() => {
                    // Its result may have come after the wait.
                    if let Some(r) = slot.0.lock().ok().and_then(|mut g| g.take()) {
                        let _ = py.detach(|| worker.join());
                        return r.map_err(py_err);
                    }
                    // The work panicked: re-raise it here.
                    return match py.detach(|| worker.join()) {
                        Err(panic) => std::panic::resume_unwind(panic),
                        Ok(()) => Err(value_err("the work stopped without a result")),
                    };
                }
                (None, Ok(())) => {}
                (_, Err(e)) => {
                    watch.cancel.store(true, Ordering::Relaxed);
                    let _ = py.detach(|| worker.join());
                    return Err(e);
                }
            }
        }
    })
}

fn value_err(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// The names of `T`'s values, quoted as Python strings, after `first`
/// (values a parameter takes besides them, such as `auto`): `'a', 'b' or
/// 'c'`. One list with the library's names ([`Named`]), as the model file
/// and the command line use them.
fn quoted_names<T: Named>(first: &[&str]) -> String {
    eigenlight::named::list(
        first
            .iter()
            .copied()
            .chain(T::ALL.iter().map(|v| v.name()))
            .map(|n| format!("'{n}'")),
    )
}

/// `value` as a `T`, or a `ValueError` naming the parameter and listing
/// the names.
fn named<T: Named>(value: &str, param: &str) -> PyResult<T> {
    T::from_name(value).ok_or_else(|| {
        value_err(format!(
            "unknown {param}='{value}': use {}",
            quoted_names::<T>(&[])
        ))
    })
}

fn optional<T: Named>(value: Option<&str>, param: &str) -> PyResult<Option<T>> {
    value.map(|v| named(v, param)).transpose()
}

fn projection(name: &str) -> PyResult<Projection> {
    named(name, "projection")
}

fn encoding(name: &str, param: &str) -> PyResult<Encoding> {
    named(name, param)
}

/// The hemisphere grid of light maps: Q×Q cells of a disc over the upper
/// hemisphere, with a direction and a solid angle each.
#[pyclass(name = "Grid", module = "eigenlight", frozen)]
struct PyGrid {
    grid: Arc<HemisphereGrid>,
}

#[pymethods]
impl PyGrid {
    #[new]
    #[pyo3(signature = (q = 21, projection = "equidistant"))]
    fn new(q: usize, projection: &str) -> PyResult<Self> {
        let p = self::projection(projection)?;
        Ok(PyGrid {
            grid: Arc::new(HemisphereGrid::new(q, p).map_err(py_err)?),
        })
    }

    /// Grid size Q.
    #[getter]
    fn q(&self) -> usize {
        self.grid.q()
    }

    /// `'equidistant'` or `'equal-area'`.
    #[getter]
    fn projection(&self) -> &'static str {
        self.grid.projection().name()
    }

    /// Number of cells (the length of a light map).
    fn __len__(&self) -> usize {
        self.grid.len()
    }

    /// Unit directions of the cells' centres, (cells, 3) float64.
    #[getter]
    fn directions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        cell_directions(py, &self.grid)
    }

    /// Solid angles of the cells in steradians, (cells,) float64.
    #[getter]
    fn solid_angles<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        cell_solid_angles(py, &self.grid)
    }

    /// Each cell's place in the Q×Q raster, (cells, 2) int64: (row, column),
    /// row 0 at the top (+y), column 0 at the left (-x).
    #[getter]
    fn raster_indices<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<i64>>> {
        let flat: Vec<i64> = self
            .grid
            .cells()
            .iter()
            .flat_map(|c| [c.row as i64, c.col as i64])
            .collect();
        PyArray1::from_vec(py, flat).reshape([self.grid.len(), 2])
    }

    /// Values per cell (..., cells) laid into the Q×Q raster: float64
    /// (..., Q, Q), `fill` (NaN by default) outside the disc; e.g. a
    /// model's eigencomponent shown with `plt.imshow`.
    #[pyo3(signature = (values, fill = f64::NAN))]
    fn raster<'py>(
        &self,
        py: Python<'py>,
        values: &Bound<'py, PyAny>,
        fill: f64,
    ) -> PyResult<Bound<'py, PyAny>> {
        let cells = self.grid.len();
        let values = float64_array::<numpy::IxDyn>(values, "values", "(..., cells)")?;
        let shape = values.shape().to_vec();
        if shape.last() != Some(&cells) {
            return Err(value_err(format!(
                "values of shape {shape:?}: give (..., {cells}), one value per cell of this grid"
            )));
        }
        let q = self.grid.q();
        let src = values.as_slice().map_err(|e| value_err(e.to_string()))?;
        let mut out = vec![fill; src.len() / cells * q * q];
        for (from, to) in src.chunks(cells).zip(out.chunks_mut(q * q)) {
            for (v, c) in from.iter().zip(self.grid.cells()) {
                to[c.row * q + c.col] = *v;
            }
        }
        let mut dims = shape[..shape.len() - 1].to_vec();
        dims.extend([q, q]);
        Ok(PyArray1::from_vec(py, out).reshape(dims)?.into_any())
    }

    /// Grids are equal when their Q and projection are (they then have the
    /// same cells).
    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        other.cast::<PyGrid>().is_ok_and(|o| {
            let o = &o.get().grid;
            (o.q(), o.projection()) == (self.grid.q(), self.grid.projection())
        })
    }

    fn __hash__(&self) -> u64 {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        (self.grid.q(), self.grid.projection().name()).hash(&mut h);
        h.finish()
    }

    fn __repr__(&self) -> String {
        format!(
            "Grid(q={}, projection={:?}) with {} cells",
            self.grid.q(),
            self.grid.projection().name(),
            self.grid.len()
        )
    }
}

fn cell_directions<'py>(
    py: Python<'py>,
    grid: &HemisphereGrid,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let flat: Vec<f64> = grid.cells().iter().flat_map(|c| c.direction).collect();
    PyArray1::from_vec(py, flat).reshape([grid.len(), 3])
}

fn cell_solid_angles<'py>(py: Python<'py>, grid: &HemisphereGrid) -> Bound<'py, PyArray1<f64>> {
    PyArray1::from_vec(py, grid.cells().iter().map(|c| c.solid_angle).collect())
}

/// The grid a light-map function works on: a model's, a `Grid`'s, an
/// int Q's (equidistant, as `compress`'s `grid=`), or the default (Q = 21,
/// equidistant) for `None`.
fn grid_of(grid: Option<&Bound<'_, PyAny>>) -> PyResult<Arc<HemisphereGrid>> {
    static DEFAULT: OnceLock<Arc<HemisphereGrid>> = OnceLock::new();
    let Some(g) = grid else {
        if let Some(d) = DEFAULT.get() {
            return Ok(d.clone());
        }
        let d = Arc::new(HemisphereGrid::new(21, Projection::Equidistant).map_err(py_err)?);
        return Ok(DEFAULT.get_or_init(|| d).clone());
    };
    if let Ok(m) = g.cast::<PyModel>() {
        return Ok(m.get().grid.clone());
    }
    if let Ok(g) = g.cast::<PyGrid>() {
        return Ok(g.get().grid.clone());
    }
    if !g.is_instance_of::<pyo3::types::PyBool>()
        && let Ok(q) = g.extract::<i64>()
    {
        let q = usize::try_from(q).map_err(|_| value_err(format!("grid={q}: give Q ≥ 1")))?;
        return Ok(Arc::new(
            HemisphereGrid::new(q, Projection::Equidistant).map_err(py_err)?,
        ));
    }
    Err(value_err(format!(
        "grid must be a Model, a Grid, an int Q or None, not {}",
        g.get_type().name()?
    )))
}

fn light_map_array<'py>(py: Python<'py>, map: &LightMap) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let flat: Vec<f64> = map.cells.iter().flatten().copied().collect();
    PyArray1::from_vec(py, flat).reshape([map.cells.len(), 3])
}

/// A relightable image: the model `compress` makes (or a legacy `.ptm` /
/// `.rti` file read as one).
#[pyclass(name = "Model", module = "eigenlight", frozen)]
struct PyModel {
    model: Model,
    /// The model's grid (made once: a grid takes milliseconds to make).
    grid: Arc<HemisphereGrid>,
    /// Made on the first relight (rotating the components to every angle
    /// bin in use takes a while on aligned models).
    relighter: OnceLock<Relighter>,
    /// Eigen-numbers reused from frame to frame (no allocation per frame).
    scratch: Mutex<Option<EigenNumbers>>,
}

impl PyModel {
    fn wrap(model: Model) -> PyResult<Self> {
        Ok(PyModel {
            grid: Arc::new(model.grid().map_err(py_err)?),
            model,
            relighter: OnceLock::new(),
            scratch: Mutex::new(None),
        })
    }

    /// The relighter, made on first use with the GIL released.
    fn relighter(&self, py: Python<'_>) -> PyResult<&Relighter> {
        if let Some(r) = self.relighter.get() {
            return Ok(r);
        }
        let r = py.detach(|| Relighter::new(&self.model)).map_err(py_err)?;
        Ok(self.relighter.get_or_init(|| r))
    }

    fn components_arg(&self, components: Option<&Bound<'_, PyAny>>) -> PyResult<usize> {
        let p = self.model.info.components;
        let k = match components {
            None => p as i64,
            Some(c) => whole_number(c, "components")?,
        };
        if k <= 0 || k > p as i64 {
            return Err(value_err(format!(
                "components={k}: the model has {p}, use 1 to {p}"
            )));
        }
        Ok(k as usize)
    }

    /// Light maps of an (N, cells, 3) array, checked.
    fn light_maps(&self, view: ArrayView3<'_, f64>) -> PyResult<Vec<LightMap>> {
        let cells = self.grid.len();
        let shape = view.shape();
        if shape[1] != cells || shape[2] != 3 {
            return Err(value_err(format!(
                "light maps of shape {shape:?}: this model's grid has {cells} cells, give (N, {cells}, 3)"
            )));
        }
        let mut out = Vec::with_capacity(shape[0]);
        for (f, frame) in view.axis_iter(Axis(0)).enumerate() {
            let mut map = LightMap::zero(cells);
            for (i, row) in frame.axis_iter(Axis(0)).enumerate() {
                for c in 0..3 {
                    let v = row[c];
                    if !v.is_finite() {
                        return Err(value_err(format!(
                            "light map {f} cell {i} channel {c} is {v} (not finite)"
                        )));
                    }
                    map.cells[i][c] = v;
                }
            }
            out.push(map);
        }
        Ok(out)
    }
}

#[pymethods]
impl PyModel {
    /// Reads a model file: eigenlight's `.safetensors`, or a legacy RTI
    /// file (`.ptm` PTM 1.2, `.rti` HSH) read as a model.
    #[staticmethod]
    fn load(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        if path.is_dir() {
            return Err(PyIsADirectoryError::new_err(format!(
                "{} is a folder: give a model file (.safetensors, .ptm or .rti); \
                 a dataset folder is compressed with compress_dataset",
                eigenlight::error::escaped(&path)
            )));
        }
        let model = py.detach(|| load_model(&path)).map_err(py_err)?;
        PyModel::wrap(model)
    }

    /// A model from the bytes of a model file (`to_bytes`): `bytes` or
    /// `bytearray`.
    #[staticmethod]
    fn from_bytes(py: Python<'_>, data: pyo3::pybacked::PyBackedBytes) -> PyResult<Self> {
        let model = py
            .detach(|| Model::from_bytes(&data, Path::new("(bytes)")))
            .map_err(py_err)?;
        PyModel::wrap(model)
    }

    /// Writes the model file (`.safetensors`), atomically. Other names are
    /// refused (no other format is written).
    fn save(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
        if !ext.eq_ignore_ascii_case("safetensors") {
            return Err(value_err(format!(
                "{}: Model.save writes eigenlight's model file only; name it \
                 *.safetensors (.ptm and .rti files are read, not written)",
                eigenlight::error::escaped(&path)
            )));
        }
        py.detach(|| self.model.save(&path)).map_err(py_err)
    }

    /// The bytes of the model file.
    fn to_bytes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let bytes = py.detach(|| self.model.to_bytes()).map_err(py_err)?;
        Ok(PyBytes::new(py, &bytes))
    }

    #[getter]
    fn width(&self) -> usize {
        self.model.info.width
    }

    #[getter]
    fn height(&self) -> usize {
        self.model.info.height
    }

    /// Eigencomponents P.
    #[getter]
    fn components(&self) -> usize {
        self.model.info.components
    }

    /// Clusters K (1: one basis for all pixels).
    #[getter]
    fn clusters(&self) -> usize {
        self.model.clusters()
    }

    /// Lights of the dataset it was made from.
    #[getter]
    fn lights(&self) -> usize {
        self.model.info.lights
    }

    /// Bytes a pixel of the model's file (the whole file over the pixels).
    #[getter]
    fn bytes_per_pixel(&self) -> PyResult<f64> {
        self.model.file_bytes_per_pixel().map_err(py_err)
    }

    /// `'joint'` or `'per-channel'`.
    #[getter]
    fn color_basis(&self) -> &'static str {
        self.model.info.color.name()
    }

    /// `'major-axis'` or `'none'`.
    #[getter]
    fn alignment(&self) -> &'static str {
        self.model.info.alignment.name()
    }

    /// `'webp'` (a coded model), `'u8'`, `'f16'` or `'f32'`.
    #[getter]
    fn quantization(&self) -> &'static str {
        self.model.quantization().name()
    }

    #[getter]
    fn interpolation(&self) -> &'static str {
        self.model.info.interpolation.name()
    }

    #[getter]
    fn interpolation_space(&self) -> &'static str {
        self.model.info.interpolation_space.name()
    }

    /// The transfer function of the images it was made from (`'srgb'`,
    /// `'linear'`): what display outputs are encoded with.
    #[getter]
    fn input_encoding(&self) -> &'static str {
        self.model.info.input_encoding.name()
    }

    #[getter]
    fn centred(&self) -> bool {
        self.model.info.centred
    }

    /// Fraction of the energy per eigencomponent.
    #[getter]
    fn energy(&self) -> Vec<f64> {
        self.model.info.energy.clone()
    }

    /// The model's settings and figures as a dict (`selection`: the
    /// cross-validated choice, parsed, or None).
    #[getter]
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        let i = &self.model.info;
        let d = pyo3::types::PyDict::new(py);
        d.set_item("width", i.width)?;
        d.set_item("height", i.height)?;
        d.set_item("lights", i.lights)?;
        d.set_item("q", i.q)?;
        d.set_item("projection", i.projection.name())?;
        d.set_item("cells", self.model.covered.len())?;
        d.set_item("components", i.components)?;
        d.set_item("color_basis", i.color.name())?;
        d.set_item("clusters", self.model.clusters())?;
        d.set_item("alignment", i.alignment.name())?;
        d.set_item("angle_bins", i.angle_bins)?;
        d.set_item("centred", i.centred)?;
        d.set_item("interpolation", i.interpolation.name())?;
        d.set_item("interpolation_space", i.interpolation_space.name())?;
        d.set_item("input_encoding", self.input_encoding())?;
        d.set_item("quantization", self.quantization())?;
        d.set_item("bytes_per_pixel", self.bytes_per_pixel()?)?;
        d.set_item("energy", i.energy.clone())?;
        let selection = match &i.selection {
            Some(text) => py.import("json")?.call_method1("loads", (text,))?,
            None => py.None().into_bound(py),
        };
        d.set_item("selection", selection)?;
        Ok(d)
    }

    /// The model's light-map grid.
    #[getter]
    fn grid(&self) -> PyResult<PyGrid> {
        Ok(PyGrid {
            grid: self.grid.clone(),
        })
    }

    /// Unit directions of the grid cells' centres, (cells, 3) float64.
    #[getter]
    fn cell_directions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        cell_directions(py, &self.grid)
    }

    /// Solid angles of the grid cells in steradians, (cells,) float64.
    #[getter]
    fn cell_solid_angles<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<f64>>> {
        Ok(cell_solid_angles(py, &self.grid))
    }

    /// The shape of a relit image, (H, W, 3).
    #[getter]
    fn shape(&self) -> (usize, usize, usize) {
        (self.model.info.height, self.model.info.width, 3)
    }

    /// The eigencomponents, (K, P, S, cells) float32, a read-only copy: per
    /// cluster k and component p a map over the grid's cells in the aligned
    /// frame; S = 1 for a per-channel model (one grey map shared by R, G
    /// and B), 3 for a joint one (R, G, B maps).
    #[getter]
    fn basis<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let m = &self.model;
        let shape = [
            m.clusters(),
            m.info.components,
            m.info.color.planes(),
            m.covered.len(),
        ];
        read_only(PyArray1::from_vec(py, m.basis.clone()).reshape(shape)?)
    }

    /// The mean map per cluster, (K, S, cells) float32 (S as for `basis`),
    /// a read-only copy; None for an uncentred model.
    #[getter]
    fn mean<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        let m = &self.model;
        let Some(mean) = &m.mean else {
            return Ok(None);
        };
        let shape = [m.clusters(), m.info.color.planes(), m.covered.len()];
        read_only(PyArray1::from_vec(py, mean.clone()).reshape(shape)?).map(Some)
    }

    /// The coefficients decoded to float32, (H, W, sets, P): sets = 3 for
    /// a per-channel model (R, G, B), 1 for a joint one; 8-bit and coded
    /// storage dequantised with each cluster's scale and offset. A new
    /// read-only array each access (keep it in a variable).
    #[getter]
    fn coefficients<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let m = &self.model;
        let shape = [
            m.info.height,
            m.info.width,
            m.info.color.sets(),
            m.info.components,
        ];
        let values = py.detach(|| m.coefficients_f32());
        read_only(PyArray1::from_vec(py, values).reshape(shape)?)
    }

    /// Each pixel's cluster, (H, W) uint16 in 0..K (all 0 when K = 1), a
    /// read-only copy.
    #[getter]
    fn cluster_labels<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let m = &self.model;
        let shape = [m.info.height, m.info.width];
        read_only(PyArray1::from_vec(py, m.pixel_clusters()).reshape(shape)?)
    }

    /// Each pixel's alignment angle in radians, (H, W) float32 (all 0 for
    /// an unaligned model), a read-only copy: the pixel's reflection map is
    /// about its cluster's `mean + Σ coefficients · basis` turned by this
    /// angle about the zenith (from +x towards +y).
    #[getter]
    fn angles<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let m = &self.model;
        let bins = m.bins();
        let angles: Vec<f32> = m
            .pixel_bins()
            .iter()
            .map(|&b| bins.angle(b as usize) as f32)
            .collect();
        read_only(PyArray1::from_vec(py, angles).reshape([m.info.height, m.info.width])?)
    }

    /// Which grid cells the capture's lights covered, (cells,) bool: the
    /// model file keeps these, not the lights' directions (read those with
    /// `read_lp` or `read_dataset`).
    #[getter]
    fn covered_cells<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        read_only(PyArray1::from_vec(py, self.model.covered.clone()))
    }

    /// Relights under one light map (cells, 3) float64: (H, W, 3) float32
    /// linear RGB, written into `out` when given (C-contiguous float32 of
    /// that shape; nothing is allocated then).
    #[pyo3(signature = (light_map, components = None, out = None))]
    fn relight<'py>(
        &self,
        py: Python<'py>,
        light_map: &Bound<'py, PyAny>,
        components: Option<&Bound<'py, PyAny>>,
        out: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let k = self.components_arg(components)?;
        let light_map = float64_array::<numpy::Ix2>(light_map, "light_map", "(cells, 3)")?;
        let cells = self.grid.len();
        if light_map.shape() != [cells, 3] {
            return Err(value_err(format!(
                "a light map of shape {:?}: this model's grid has {cells} cells, give ({cells}, 3)",
                light_map.shape()
            )));
        }
        let maps = self.light_maps(light_map.as_array().insert_axis(Axis(0)))?;
        let (w, h) = (self.model.info.width, self.model.info.height);
        let (out, given) = output::<numpy::Ix3>(py, out, &[h, w, 3])?;
        let relighter = self.relighter(py)?;
        {
            let mut rw = out
                .try_readwrite()
                .map_err(|e| value_err(format!("out cannot be written: {e}")))?;
            let pixels = rw.as_slice_mut().map_err(|e| value_err(e.to_string()))?;
            py.detach(|| -> PyResult<()> {
                let mut guard = self.scratch.try_lock().ok();
                let mut local = None;
                let slot = match guard.as_deref_mut() {
                    Some(s) => s,
                    None => &mut local,
                };
                // Both halves of the frame on one trip into the thread
                // pool: a call from outside the pool hands each parallel
                // loop over and waits for it, which costs tens of µs.
                rayon::scope(|_| -> PyResult<()> {
                    let e = match slot {
                        Some(e) => {
                            relighter
                                .eigen_numbers_into(&maps[0], k, e)
                                .map_err(py_err)?;
                            e
                        }
                        None => slot.insert(relighter.eigen_numbers(&maps[0], k).map_err(py_err)?),
                    };
                    relighter.render_into(e, pixels).map_err(py_err)?;
                    Ok(())
                })
            })?;
        }
        Ok(given.unwrap_or_else(|| out.into_any()))
    }

    /// Relights under N light maps (N, cells, 3) float64: (N, H, W, 3)
    /// float32 in one call (the eigen-numbers of many frames as one matrix
    /// product, several frames summed per pass over the coefficients); per
    /// frame no faster than `relight(out=)` in a loop where the per-pixel
    /// sum dominates (measured at 320×240, see the package's README).
    #[pyo3(signature = (light_maps, components = None, out = None))]
    fn relight_batch<'py>(
        &self,
        py: Python<'py>,
        light_maps: &Bound<'py, PyAny>,
        components: Option<&Bound<'py, PyAny>>,
        out: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let k = self.components_arg(components)?;
        let light_maps = float64_array::<numpy::Ix3>(light_maps, "light_maps", "(N, cells, 3)")?;
        let maps = self.light_maps(light_maps.as_array())?;
        let (w, h) = (self.model.info.width, self.model.info.height);
        let (out, given) = output::<numpy::Ix4>(py, out, &[maps.len(), h, w, 3])?;
        let relighter = self.relighter(py)?;
        {
            let mut rw = out
                .try_readwrite()
                .map_err(|e| value_err(format!("out cannot be written: {e}")))?;
            let pixels = rw.as_slice_mut().map_err(|e| value_err(e.to_string()))?;
            py.detach(|| -> PyResult<()> {
                let len = w * h * 3;
                let chunk = relighter.sequence_chunk().clamp(1, SEQUENCE_FRAMES);
                for (si, (segment, frames)) in maps
                    .chunks(SEQUENCE_FRAMES)
                    .zip(pixels.chunks_mut(SEQUENCE_FRAMES * len.max(1)))
                    .enumerate()
                {
                    // Ctrl-C between chunks (this thread is the caller's:
                    // its signal handlers run here).
                    Python::attach(|py| py.check_signals())?;
                    let es = relighter.eigen_numbers_batch(segment, k).map_err(py_err)?;
                    for (ci, (part, px)) in es
                        .chunks(chunk)
                        .zip(frames.chunks_mut(chunk * len.max(1)))
                        .enumerate()
                    {
                        if ci > 0 {
                            Python::attach(|py| py.check_signals())?;
                        }
                        let mut outs: Vec<&mut [f32]> = px.chunks_mut(len.max(1)).collect();
                        // The library names a frame by its place in
                        // `part`; the caller's index is the one to give.
                        let first = si * SEQUENCE_FRAMES + ci * chunk;
                        // Both halves on one trip into the thread pool.
                        rayon::scope(|_| relighter.render_batch_into(part, &mut outs)).map_err(
                            |e| {
                                value_err(format!(
                                    "light maps {first} to {}: {}",
                                    first + part.len() - 1,
                                    py_err(e)
                                ))
                            },
                        )?;
                    }
                }
                Ok(())
            })?;
        }
        Ok(given.unwrap_or_else(|| out.into_any()))
    }

    /// Benchmarks only: seconds of one pass over `light_maps` (N, cells, 3)
    /// frame by frame in Rust alone, as `eigenlight relight --bench` times
    /// its "frame by frame" figure (eigen-numbers into one reused set, then
    /// the per-pixel sum into one buffer), so that a Python loop and the Rust
    /// loop can be timed in turns in one process.
    #[pyo3(signature = (light_maps, components = None))]
    fn _rust_frames_seconds(
        &self,
        py: Python<'_>,
        light_maps: &Bound<'_, PyAny>,
        components: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<f64> {
        let k = self.components_arg(components)?;
        let light_maps = float64_array::<numpy::Ix3>(light_maps, "light_maps", "(N, cells, 3)")?;
        let maps = self.light_maps(light_maps.as_array())?;
        let relighter = self.relighter(py)?;
        py.detach(|| -> PyResult<f64> {
            let Some(first) = maps.first() else {
                return Ok(0.0);
            };
            let mut out = vec![0.0f32; self.model.info.width * self.model.info.height * 3];
            let mut e = relighter.eigen_numbers(first, k).map_err(py_err)?;
            let t = std::time::Instant::now();
            for m in &maps {
                relighter.eigen_numbers_into(m, k, &mut e).map_err(py_err)?;
                relighter.render_into(&e, &mut out).map_err(py_err)?;
            }
            std::hint::black_box(&out);
            Ok(t.elapsed().as_secs_f64())
        })
    }

    fn __reduce__<'py>(
        slf: &Bound<'py, Self>,
    ) -> PyResult<(Bound<'py, PyAny>, (Bound<'py, PyBytes>,))> {
        let py = slf.py();
        let from_bytes = slf.get_type().getattr("from_bytes")?;
        Ok((from_bytes, (slf.get().to_bytes(py)?,)))
    }

    fn __repr__(&self) -> String {
        let i = &self.model.info;
        format!(
            "Model({}×{}, P = {}, {}, {} cluster(s), {}, {}, {} B/px)",
            i.width,
            i.height,
            i.components,
            i.color.name(),
            self.model.clusters(),
            i.alignment.name(),
            self.model.quantization().name(),
            self.model.file_bytes_per_pixel().unwrap_or(f64::NAN)
        )
    }
}

/// `array` marked read-only (numpy's `writeable` flag cleared): the
/// arrays a model gives are copies, and writing into one would not change
/// the model.
fn read_only<'py, T: numpy::Element, D: numpy::ndarray::Dimension>(
    array: Bound<'py, numpy::PyArray<T, D>>,
) -> PyResult<Bound<'py, PyAny>> {
    let a = array.into_any();
    a.getattr("flags")?.setattr("writeable", false)?;
    Ok(a)
}

/// `obj` as a C-contiguous float64 array of `D` dimensions (no copy when it
/// is one already), or a `ValueError` naming the parameter and its `shape`.
fn float64_array<'py, D: numpy::ndarray::Dimension>(
    obj: &Bound<'py, PyAny>,
    param: &str,
    shape: &str,
) -> PyResult<numpy::PyReadonlyArray<'py, f64, D>> {
    // A C-contiguous float64 array (what the light-map functions return)
    // is taken as it is, without a call into numpy.
    if let Ok(a) = obj.extract::<numpy::PyReadonlyArray<'py, f64, D>>()
        && a.is_c_contiguous()
    {
        return Ok(a);
    }
    let py = obj.py();
    let converted = py
        .import("numpy")?
        .call_method1("ascontiguousarray", (obj, "float64"))
        .map_err(|e| value_err(format!("{param} must be a float array {shape}: {e}")))?;
    converted.extract().map_err(|_| {
        let got: Vec<usize> = converted
            .cast::<numpy::PyUntypedArray>()
            .map(|a| a.shape().to_vec())
            .unwrap_or_default();
        value_err(format!("{param} of shape {got:?}: give {shape}"))
    })
}

/// The array a relight writes, and the caller's `out` to give back.
type Output<'py, D> = (
    Bound<'py, numpy::PyArray<f32, D>>,
    Option<Bound<'py, PyAny>>,
);

/// `out` checked to be a C-contiguous float32 array of `shape` (a numpy
/// array, or an object numpy sees as one without a copy: a CPU torch
/// tensor, a buffer), with `out` itself to give back; or a new array of
/// that shape.
fn output<'py, D: numpy::ndarray::Dimension>(
    py: Python<'py>,
    out: Option<&Bound<'py, PyAny>>,
    shape: &[usize],
) -> PyResult<Output<'py, D>> {
    let want = || format!("out must be a C-contiguous float32 array of shape {shape:?}");
    let Some(given) = out else {
        let dim = D::from_dimension(&numpy::ndarray::IxDyn(shape))
            .ok_or_else(|| value_err("output shape"))?;
        // Not zeroed (a zeroed array costs a pass over it, 20 % of a frame
        // at 320×240): every caller writes every value before it is seen.
        // SAFETY: f32 has no invalid bit patterns, and the array is filled
        // by the relight before it is returned to Python.
        return Ok((unsafe { numpy::PyArray::new(py, dim, false) }, None));
    };
    let viewed;
    let o = if given.cast::<numpy::PyUntypedArray>().is_ok() {
        given
    } else {
        // numpy's view of it, if it shares the object's memory (a copy
        // would take the image and drop it).
        match py.import("numpy")?.call_method1("asarray", (given,)) {
            Ok(a) if !a.getattr("flags")?.getattr("owndata")?.extract::<bool>()? => {
                viewed = a;
                &viewed
            }
            _ => {
                return Err(value_err(format!(
                    "{}, not a {} (give a numpy array, or an object such as a CPU torch \
                     tensor that numpy can view without a copy)",
                    want(),
                    given.get_type().name()?
                )));
            }
        }
    };
    let Ok(a) = o.cast::<numpy::PyArray<f32, D>>() else {
        let what = match o.cast::<numpy::PyUntypedArray>() {
            Ok(u) => format!("an array of dtype {} and shape {:?}", u.dtype(), u.shape()),
            Err(_) => format!("a {}", o.get_type().name()?),
        };
        return Err(value_err(format!("{}, not {what}", want())));
    };
    if a.shape() != shape || !a.is_c_contiguous() {
        return Err(value_err(format!(
            "{}, not {:?}{}",
            want(),
            a.shape(),
            if a.is_c_contiguous() {
                ""
            } else {
                " (not contiguous)"
            }
        )));
    }
    Ok((a.clone(), Some(given.clone())))
}

/// `value` as a whole number, or a `ValueError` naming the parameter
/// (not Python's `TypeError`/`OverflowError` of a failed conversion).
fn whole_number(value: &Bound<'_, PyAny>, param: &str) -> PyResult<i64> {
    let bad = || -> PyResult<PyErr> {
        Ok(value_err(format!(
            "{param}={}: give a whole number",
            value.repr()?
        )))
    };
    if value.is_instance_of::<pyo3::types::PyBool>() {
        return Err(bad()?);
    }
    match value.extract::<i64>() {
        Ok(v) => Ok(v),
        Err(_) => Err(bad()?),
    }
}

/// The settings of a compress call, named as the command line's options:
/// a dict with every key (the package's `compress` and `compress_dataset`
/// fill it from their keyword arguments).
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct CompressArgs {
    grid: usize,
    projection: String,
    components: Option<usize>,
    color: Option<String>,
    align: Option<String>,
    threshold: f32,
    angle_bins: usize,
    uncentred: bool,
    clusters: Option<usize>,
    statistics_pixels: usize,
    nonnegative: bool,
    quantize: Option<String>,
    plane_quality: Option<usize>,
    interpolation: String,
    interpolate_in: Option<String>,
    budget: Option<f64>,
    choose: String,
    memory: usize,
}

impl CompressArgs {
    fn request(&self) -> PyResult<Request> {
        if let Some(k) = self.clusters
            && !(1..=256).contains(&k)
        {
            return Err(value_err(format!("clusters={k}: use 1 to 256")));
        }
        if self.components == Some(0) {
            return Err(value_err(
                "components=0: give at least 1 (or None for the most the budget allows)",
            ));
        }
        Ok(Request {
            base: CompressOptions {
                q: self.grid,
                projection: self::projection(&self.projection)?,
                threshold: self.threshold,
                angle_bins: self.angle_bins,
                centred: !self.uncentred,
                memory_budget: eigenlight::input::dataset::memory_budget_bytes(self.memory)
                    .map_err(py_err)?,
                nonnegative: self.nonnegative,
                statistics_pixels: self.statistics_pixels,
                ..CompressOptions::default()
            }
            .with_settings(GivenSettings {
                components: self.components,
                color: optional(self.color.as_deref(), "color")?,
                alignment: optional(self.align.as_deref(), "align")?,
                quantization: optional(self.quantize.as_deref(), "quantize")?,
                interpolation: Some(named(&self.interpolation, "interpolation")?),
                interpolation_space: optional(self.interpolate_in.as_deref(), "interpolate_in")?,
                clusters: self.clusters,
                plane_quality: match self.plane_quality {
                    Some(q) if q > 100 => {
                        return Err(value_err(format!("plane_quality={q}: use 0 to 100")));
                    }
                    q => q.map(|q| q as u8),
                },
            }),
            basis_bits: None,
            budget: self.budget,
            choose: match self.choose.as_str() {
                "auto" => true,
                "off" => false,
                c => {
                    return Err(value_err(format!(
                        "unknown choose='{c}': use 'auto' or 'off'"
                    )));
                }
            },
        })
    }
}

/// The fewest lights `compress` takes: one image cannot be relit (every
/// light would give the same picture, scaled).
const MIN_LIGHTS: usize = 2;

fn compressed(
    py: Python<'_>,
    ds: &Dataset,
    request: &Request,
    progress: Option<&Bound<'_, PyAny>>,
) -> PyResult<PyModel> {
    if ds.len() < MIN_LIGHTS {
        return Err(value_err(format!(
            "{} image: relighting needs the scene under at least {MIN_LIGHTS} lights \
             (one image gives the same picture, only scaled, under every light)",
            ds.len()
        )));
    }
    if let Some(cb) = progress
        && !cb.is_callable()
    {
        return Err(value_err(format!(
            "progress must be callable as progress(stage, done, total), not a {}",
            cb.get_type().name()?
        )));
    }
    let made = interruptible(py, progress, |p| choose::compress_request(ds, request, p))?;
    PyModel::wrap(made.model)
}

/// Images as linear values (one `Vec` a light), width, height, their
/// encoding, and whether they were integer codes.
type Images = (Vec<Vec<f32>>, usize, usize, Encoding, bool);

/// Images (N, H, W, 3) as linear values, one `Vec` a light: float32 values
/// (linear, or sRGB-encoded values 0 to 1 decoded when `encoding` says
/// so), uint8 or uint16 codes decoded with `encoding` (sRGB by default) as
/// the image readers decode 8- and 16-bit files; with the encoding used and
/// whether they were integer codes.
fn images_of(
    py: Python<'_>,
    images: &Bound<'_, PyAny>,
    encoding: Option<Encoding>,
) -> PyResult<Images> {
    fn shape_of(shape: &[usize]) -> PyResult<(usize, usize)> {
        if shape[3] != 3 {
            return Err(value_err(format!(
                "images of shape {shape:?}: give (N, H, W, 3), RGB last"
            )));
        }
        Ok((shape[1], shape[2]))
    }
    fn each<T: numpy::Element + Copy + Sync>(
        py: Python<'_>,
        a: &PyReadonlyArray4<'_, T>,
        decode: impl Fn(&[T]) -> Vec<f32> + Sync,
    ) -> Vec<Vec<f32>> {
        let view = a.as_array();
        py.detach(|| {
            view.axis_iter(Axis(0))
                .map(|img| match img.as_slice() {
                    Some(s) => decode(s),
                    None => decode(&img.iter().copied().collect::<Vec<T>>()),
                })
                .collect()
        })
    }
    if let Ok(a) = images.extract::<PyReadonlyArray4<'_, f32>>() {
        let (h, w) = shape_of(a.shape())?;
        let enc = encoding.unwrap_or(Encoding::Linear);
        let out = each(py, &a, |s| match enc {
            Encoding::Linear => s.to_vec(),
            Encoding::Srgb => s
                .iter()
                .map(|&v| eigenlight::color::srgb_to_linear(v))
                .collect(),
        });
        return Ok((out, w, h, enc, false));
    }
    let enc = encoding.unwrap_or(Encoding::Srgb);
    if let Ok(a) = images.extract::<PyReadonlyArray4<'_, u8>>() {
        let (h, w) = shape_of(a.shape())?;
        let out = each(py, &a, |s| imageio::decode_8bit(s, enc));
        return Ok((out, w, h, enc, true));
    }
    if let Ok(a) = images.extract::<PyReadonlyArray4<'_, u16>>() {
        let (h, w) = shape_of(a.shape())?;
        let out = each(py, &a, |s| imageio::decode_16bit(s, enc));
        return Ok((out, w, h, enc, true));
    }
    Err(value_err(
        "images must be a 4-d numpy array (N, H, W, 3) of float32 (values), uint8 or uint16 (codes)",
    ))
}

/// Compresses images held in arrays; see the package's `compress`.
#[pyfunction]
#[pyo3(signature = (images, directions, encoding, options, progress = None))]
fn compress(
    py: Python<'_>,
    images: &Bound<'_, PyAny>,
    directions: PyReadonlyArray2<'_, f64>,
    encoding: Option<&str>,
    options: CompressArgs,
    progress: Option<&Bound<'_, PyAny>>,
) -> PyResult<PyModel> {
    let request = options.request()?;
    let enc = encoding
        .map(|e| self::encoding(e, "encoding"))
        .transpose()?;
    let d = directions.shape();
    if d[1] != 3 {
        return Err(value_err(format!(
            "directions of shape {d:?}: give (N, 3), one direction towards the light per image"
        )));
    }
    let dirs: Vec<[f64; 3]> = directions
        .as_array()
        .axis_iter(Axis(0))
        .map(|r| [r[0], r[1], r[2]])
        .collect();
    let (images, w, h, enc, integer) = images_of(py, images, enc)?;
    let mut ds = py
        .detach(|| Dataset::from_memory(images, &dirs, w, h, integer.then_some(enc)))
        .map_err(py_err)?;
    // What the model records as its input's encoding (float values too).
    ds.integer_encoding = enc;
    compressed(py, &ds, &request, progress)
}

/// Compresses a dataset folder or `.lp` file; see the package's `compress_dataset`.
#[pyfunction]
#[pyo3(signature = (path, encoding, drop_below_horizon, options, progress = None))]
fn compress_dataset(
    py: Python<'_>,
    path: PathBuf,
    encoding: &str,
    drop_below_horizon: bool,
    options: CompressArgs,
    progress: Option<&Bound<'_, PyAny>>,
) -> PyResult<PyModel> {
    let request = options.request()?;
    let ds = open_dataset(py, &path, encoding, drop_below_horizon)?;
    compressed(py, &ds, &request, progress)
}

/// A dataset opened as `compress_dataset` opens it.
fn open_dataset(py: Python<'_>, path: &Path, encoding: &str, drop: bool) -> PyResult<Dataset> {
    let opts = OpenOptions {
        integer_encoding: self::encoding(encoding, "encoding")?,
        below_horizon: if drop {
            BelowHorizon::Drop
        } else {
            BelowHorizon::Error
        },
    };
    py.detach(|| Dataset::open(path, opts))
        .map_err(|e| light_file_err(e, drop))
}

/// `ds` reading its images from the shared stage file `stage` (when given)
/// holding values as `values` names them.
fn on_stage(
    py: Python<'_>,
    ds: Dataset,
    stage: Option<PathBuf>,
    values: &str,
) -> PyResult<Dataset> {
    let Some(stage) = stage else {
        return Ok(ds);
    };
    let values = StageValues::from_name(values).ok_or_else(|| {
        value_err(format!(
            "stage_values={values:?}: use 'codes', 'f16' or 'f32'"
        ))
    })?;
    py.detach(|| ds.with_stage(&stage, values)).map_err(py_err)
}

/// The request and the dataset (read from its stage, when given) of a
/// tiled compression's tile or assembly step.
fn staged_request(
    py: Python<'_>,
    path: &Path,
    encoding: &str,
    drop_below_horizon: bool,
    options: CompressArgs,
    stage: Option<PathBuf>,
    stage_values: &str,
) -> PyResult<(Request, Dataset)> {
    let request = options.request()?;
    let ds = open_dataset(py, path, encoding, drop_below_horizon)?;
    Ok((request, on_stage(py, ds, stage, stage_values)?))
}

/// `count` runs of `0..n` as (first, length), as even as whole items allow,
/// none empty: the library's row tiles, for the stage parts and the tiles
/// of `eigenlight.dask.compress_tiled`.
#[pyfunction]
fn row_tiles(n: usize, count: usize) -> Vec<(usize, usize)> {
    tiles::row_tiles(n, count)
}

/// What a tiled compression of a dataset needs to know first: its size,
/// its lights and how it is staged; see `eigenlight.dask.compress_tiled`.
#[pyfunction]
#[pyo3(signature = (path, encoding, drop_below_horizon, options))]
fn tiling_plan<'py>(
    py: Python<'py>,
    path: PathBuf,
    encoding: &str,
    drop_below_horizon: bool,
    options: CompressArgs,
) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    let request = options.request()?;
    let ds = open_dataset(py, &path, encoding, drop_below_horizon)?;
    if ds.len() < MIN_LIGHTS {
        return Err(value_err(format!(
            "{} image: relighting needs the scene under at least {MIN_LIGHTS} lights",
            ds.len()
        )));
    }
    let values = ds.stage_values(request.base.memory_budget);
    let d = pyo3::types::PyDict::new(py);
    d.set_item("width", ds.width)?;
    d.set_item("height", ds.height)?;
    d.set_item("lights", ds.len())?;
    d.set_item("stage_values", values.map(|v| v.name()))?;
    d.set_item("stage_bytes", values.map(|v| ds.stage_file_bytes(v)))?;
    Ok(d)
}

/// Decodes images `images` of a dataset into the shared stage file
/// `stage`; False when `values` is 'codes' and an image is not 8-bit.
#[pyfunction]
#[pyo3(signature = (path, encoding, drop_below_horizon, options, stage, values, images))]
#[allow(clippy::too_many_arguments)]
fn stage_images(
    py: Python<'_>,
    path: PathBuf,
    encoding: &str,
    drop_below_horizon: bool,
    options: CompressArgs,
    stage: PathBuf,
    values: &str,
    images: Vec<usize>,
) -> PyResult<bool> {
    let request = options.request()?;
    let ds = open_dataset(py, &path, encoding, drop_below_horizon)?;
    let values = StageValues::from_name(values)
        .ok_or_else(|| value_err(format!("values={values:?}: use 'codes', 'f16' or 'f32'")))?;
    interruptible(py, None, |p| {
        ds.stage_images_into(&stage, values, &images, request.base.memory_budget, p)
    })
}

/// Writes row tile `first_row .. first_row + rows` of a dataset's model to
/// `output`; see `eigenlight.dask.compress_tiled`.
#[pyfunction]
#[pyo3(signature = (path, encoding, drop_below_horizon, options, stage, stage_values, first_row, rows, output))]
#[allow(clippy::too_many_arguments)]
fn compress_tile<'py>(
    py: Python<'py>,
    path: PathBuf,
    encoding: &str,
    drop_below_horizon: bool,
    options: CompressArgs,
    stage: Option<PathBuf>,
    stage_values: &str,
    first_row: usize,
    rows: usize,
    output: PathBuf,
) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    let (request, ds) = staged_request(
        py,
        &path,
        encoding,
        drop_below_horizon,
        options,
        stage,
        stage_values,
    )?;
    let t = interruptible(py, None, |p| {
        tiles::compress_tile(&ds, &request, first_row, rows, &output, p)
    })?;
    let d = pyo3::types::PyDict::new(py);
    d.set_item("first_row", t.first_row)?;
    d.set_item("rows", t.rows)?;
    d.set_item("bytes", t.bytes)?;
    Ok(d)
}

/// A dataset's model from its row tiles' files (in order); see
/// `eigenlight.dask.compress_tiled`.
#[pyfunction]
#[pyo3(signature = (path, encoding, drop_below_horizon, options, stage, stage_values, tiles))]
#[allow(clippy::too_many_arguments)]
fn compress_from_tiles(
    py: Python<'_>,
    path: PathBuf,
    encoding: &str,
    drop_below_horizon: bool,
    options: CompressArgs,
    stage: Option<PathBuf>,
    stage_values: &str,
    tiles: Vec<PathBuf>,
) -> PyResult<PyModel> {
    let (request, ds) = staged_request(
        py,
        &path,
        encoding,
        drop_below_horizon,
        options,
        stage,
        stage_values,
    )?;
    let made = interruptible(py, None, |p| {
        tiles::compress_from_tiles(&ds, &request, &tiles, p)
    })?;
    PyModel::wrap(made.model)
}

/// An (H, W, 3) array (its shape checked by the caller) as the library's
/// picture: one copy, in row order whatever the array's strides.
fn rgb_image(array: &PyReadonlyArray3<'_, f32>) -> RgbImage {
    let shape = array.shape();
    RgbImage {
        width: shape[1],
        height: shape[0],
        pixels: match array.as_slice() {
            Ok(s) => s.to_vec(),
            Err(_) => array.as_array().iter().copied().collect(),
        },
    }
}

/// An environment map (H, W, 3) float32 prefiltered onto a grid; see the
/// package's `light_map_from_probe`.
#[pyfunction]
#[pyo3(signature = (probe, format = None, grid = None, rotate_deg = 0.0, scale = 1.0, name = "probe"))]
fn light_map_from_probe<'py>(
    py: Python<'py>,
    probe: PyReadonlyArray3<'py, f32>,
    format: Option<&str>,
    grid: Option<&Bound<'py, PyAny>>,
    rotate_deg: f64,
    scale: f64,
    name: &str,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let grid = grid_of(grid)?;
    let shape = probe.shape();
    if shape[2] != 3 {
        return Err(value_err(format!(
            "{name} of shape {shape:?}: give (H, W, 3), RGB last"
        )));
    }
    let (h, w) = (shape[0], shape[1]);
    let format = match format {
        None | Some("auto") => EnvFormat::guess(w, h).ok_or_else(|| {
            value_err(format!(
                "{name}: a {w}×{h} image could be a fisheye, angular map or mirror ball; say which with format="
            ))
        })?,
        Some(f) => EnvFormat::from_name(f).ok_or_else(|| {
            value_err(format!(
                "unknown format='{f}': use {}",
                quoted_names::<EnvFormat>(&["auto"])
            ))
        })?,
    };
    if !(rotate_deg.is_finite() && scale.is_finite()) {
        return Err(value_err(format!(
            "rotate_deg={rotate_deg}, scale={scale}: give finite numbers"
        )));
    }
    let image = rgb_image(&probe);
    let map = py
        .detach(|| -> eigenlight::Result<LightMap> {
            let (mut m, _) = LightMap::from_probe(
                &grid,
                &image,
                format,
                rotate_deg.to_radians(),
                Path::new(name),
            )?;
            m.scale(scale);
            Ok(m)
        })
        .map_err(py_err)?;
    light_map_array(py, &map)
}

/// Distant lights on a grid; see the package's `light_map_directional`.
#[pyfunction]
#[pyo3(signature = (directions, colors, radius_deg = 0.0, grid = None))]
fn light_map_directional<'py>(
    py: Python<'py>,
    directions: PyReadonlyArray2<'py, f64>,
    colors: PyReadonlyArray2<'py, f64>,
    radius_deg: f64,
    grid: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let grid = grid_of(grid)?;
    if directions.shape()[1] != 3 {
        return Err(value_err(format!(
            "directions of shape {:?}: give (3,) or (N, 3)",
            directions.shape()
        )));
    }
    let n = directions.shape()[0];
    if colors.shape() != [n, 3] {
        return Err(value_err(format!(
            "color of shape {:?} for {n} lights: give (3,) or ({n}, 3)",
            colors.shape()
        )));
    }
    let colors = colors.as_array();
    if let Some(((i, _), c)) = colors.indexed_iter().find(|(_, c)| !c.is_finite()) {
        return Err(value_err(format!(
            "color of light {i} holds {c}: give finite numbers"
        )));
    }
    if !(radius_deg.is_finite() && (0.0..=90.0).contains(&radius_deg)) {
        return Err(value_err(format!("radius_deg={radius_deg}: use 0 to 90")));
    }
    let mut map = LightMap::zero(grid.len());
    for (i, r) in directions.as_array().axis_iter(Axis(0)).enumerate() {
        let raw = [r[0], r[1], r[2]];
        let mut d = eigenlight::input::lp::unit_light_direction(raw).ok_or_else(|| {
            value_err(format!(
                "direction {i} {raw:?} is not finite or is a zero vector: give the direction towards the light"
            ))
        })?;
        // As the dataset's lights: a hair below the horizon is on it.
        if let Some(h) = eigenlight::input::lp::onto_horizon(d) {
            d = h;
        }
        if d[2] < 0.0 {
            return Err(value_err(format!(
                "direction {i} {raw:?} is {:.1}° below the horizon (more than {}°): \
                 no data lights the scene from there",
                -d[2].asin().to_degrees(),
                eigenlight::input::lp::HORIZON_TOLERANCE_DEG
            )));
        }
        let c = colors.row(i);
        map.add_directional(&grid, d, [c[0], c[1], c[2]], radius_deg.to_radians());
    }
    light_map_array(py, &map)
}

/// A procedural sky (Preetham) with its sun on a grid; see the package's `sky`.
#[pyfunction]
#[pyo3(signature = (sun_elevation_deg, sun_azimuth_deg, turbidity = eigenlight::synthesis::light::sky::DEFAULT_TURBIDITY, grid = None, rotate_deg = 0.0))]
fn sky<'py>(
    py: Python<'py>,
    sun_elevation_deg: f64,
    sun_azimuth_deg: f64,
    turbidity: f64,
    grid: Option<&Bound<'py, PyAny>>,
    rotate_deg: f64,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let grid = grid_of(grid)?;
    if !rotate_deg.is_finite() {
        return Err(value_err(format!(
            "rotate_deg={rotate_deg}: give a finite number"
        )));
    }
    // A sun farther below the horizon than the sky model goes stands at its
    // lowest (a dark sky), as the command line's time-lapse places it.
    let lowest = eigenlight::synthesis::light::sky::MIN_SUN_ELEVATION_DEG;
    let elevation = if sun_elevation_deg < lowest {
        lowest
    } else {
        sun_elevation_deg
    };
    let params = SkyParams::new(elevation, sun_azimuth_deg, turbidity).map_err(py_err)?;
    let map = py.detach(|| LightMap::from_sky(&grid, &Sky::new(params), rotate_deg.to_radians()));
    light_map_array(py, &map)
}

/// The sun's (elevation, azimuth) in degrees at a date, local clock time
/// and place; see the package's `sun_position`.
#[pyfunction]
#[pyo3(signature = (year, month, day, hour, latitude_deg, longitude_deg, utc_offset_hours = 0.0))]
fn sun_position(
    year: i32,
    month: u32,
    day: u32,
    hour: f64,
    latitude_deg: f64,
    longitude_deg: f64,
    utc_offset_hours: f64,
) -> PyResult<(f64, f64)> {
    eigenlight::synthesis::light::sun::solar_position(
        year,
        month,
        day,
        hour,
        latitude_deg,
        longitude_deg,
        utc_offset_hours,
    )
    .map_err(py_err)
}

/// A picture file as (H, W, 3) float32 linear RGB; see the package's `read_image`.
#[pyfunction]
#[pyo3(signature = (path, encoding = "srgb"))]
fn read_image<'py>(
    py: Python<'py>,
    path: PathBuf,
    encoding: &str,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let enc = self::encoding(encoding, "encoding")?;
    let img = py
        .detach(|| imageio::read_rgb(&path, enc))
        .map_err(py_err)?;
    let (w, h) = (img.width, img.height);
    PyArray1::from_vec(py, img.pixels).reshape([h, w, 3])
}

/// Writes (H, W, 3) float32 linear RGB as a picture; see the package's `write_image`.
#[pyfunction]
#[pyo3(signature = (path, image, exposure_ev = 0.0, tonemap = "clamp", encoding = "srgb", auto_exposure = false))]
fn write_image(
    py: Python<'_>,
    path: PathBuf,
    image: PyReadonlyArray3<'_, f32>,
    exposure_ev: f32,
    tonemap: &str,
    encoding: &str,
    auto_exposure: bool,
) -> PyResult<()> {
    let shape = image.shape();
    if shape[2] != 3 {
        return Err(value_err(format!(
            "image of shape {shape:?}: give (H, W, 3), RGB last"
        )));
    }
    let img = rgb_image(&image);
    let opts = display_options(exposure_ev, tonemap, encoding, auto_exposure, &img)?;
    py.detach(|| imageio::write_rgb(&path, &img, &opts))
        .map_err(py_err)
}

/// A light file's error, with the Python argument that drops lights
/// below the horizon where that is what refused it.
fn light_file_err(e: eigenlight::Error, drop_below_horizon: bool) -> PyErr {
    if !drop_below_horizon && eigenlight::input::lp::is_below_horizon(&e) {
        return value_err(format!(
            "{} (drop_below_horizon=True leaves lights below the horizon out)",
            message(&e)
        ));
    }
    py_err(e)
}

fn below_horizon(drop: bool) -> BelowHorizon {
    if drop {
        BelowHorizon::Drop
    } else {
        BelowHorizon::Error
    }
}

/// The image paths and unit directions of a `.lp` light file (or of the
/// one `.lp` in a folder); see the package's `read_lp`.
#[pyfunction]
#[pyo3(signature = (path, drop_below_horizon = false))]
fn read_lp<'py>(
    py: Python<'py>,
    path: PathBuf,
    drop_below_horizon: bool,
) -> PyResult<(Vec<std::ffi::OsString>, Bound<'py, PyArray2<f64>>)> {
    let lf = py
        .detach(|| {
            let lp = eigenlight::input::dataset::find_lp(&path)?;
            eigenlight::input::lp::read_lp(&lp, below_horizon(drop_below_horizon))
        })
        .map_err(|e| light_file_err(e, drop_below_horizon))?;
    let n = lf.lights.len();
    let flat: Vec<f64> = lf.lights.iter().flat_map(|l| l.direction).collect();
    let names = lf
        .lights
        .into_iter()
        .map(|l| l.image.into_os_string())
        .collect();
    Ok((names, PyArray1::from_vec(py, flat).reshape([n, 3])?))
}

/// A dataset's images read into one (N, H, W, 3) array with `read`
/// (image i into its slice), in parallel with the GIL released; the first
/// image, already read, is `first`.
fn dataset_array<'py, T: numpy::Element + Copy + Send + Sync>(
    py: Python<'py>,
    ds: &Dataset,
    first: &[T],
    progress: Option<&Bound<'py, PyAny>>,
    read: impl Fn(usize, &mut [T]) -> eigenlight::Result<()> + Sync,
) -> PyResult<Bound<'py, PyAny>> {
    use rayon::prelude::*;
    let (n, len) = (ds.len(), ds.width * ds.height * 3);
    // numpy's own empty array: a stack too big for memory is its
    // MemoryError. Every value is written below before it is returned.
    let array = py
        .import("numpy")?
        .call_method1(
            "empty",
            ((n, ds.height, ds.width, 3), numpy::dtype::<T>(py)),
        )?
        .cast_into::<numpy::PyArray4<T>>()?;
    {
        let mut rw = array.readwrite();
        let all = rw.as_slice_mut().map_err(|e| value_err(e.to_string()))?;
        all[..len].copy_from_slice(first);
        interruptible(py, progress, |p| {
            p.begin("read images", n as u64);
            p.advance(1);
            all[len..]
                .par_chunks_mut(len)
                .enumerate()
                .try_for_each(|(i, out)| {
                    p.checkpoint()?;
                    read(i + 1, out)?;
                    p.advance(1);
                    Ok(())
                })?;
            p.end();
            Ok(())
        })?;
    }
    Ok(array.into_any())
}

/// The error of a dataset read as stored whose images differ in sample
/// type.
fn mixed_types(ds: &Dataset, i: usize, got: &str, first: &str) -> eigenlight::Error {
    eigenlight::Error::format(
        &ds.lights[i].image,
        format!(
            "its samples are {got} but those of {} are {first}: a dataset read with \
             dtype='stored' must hold one sample type (read it as float32)",
            eigenlight::error::escaped(&ds.lights[0].image)
        ),
    )
}

/// A dataset's images, directions and image paths; see the package's
/// `read_dataset`.
#[pyfunction]
#[pyo3(signature = (path, stored, encoding, drop_below_horizon, progress = None))]
#[allow(clippy::type_complexity)]
fn read_dataset<'py>(
    py: Python<'py>,
    path: PathBuf,
    stored: bool,
    encoding: &str,
    drop_below_horizon: bool,
    progress: Option<&Bound<'py, PyAny>>,
) -> PyResult<(
    Bound<'py, PyAny>,
    Bound<'py, PyArray2<f64>>,
    Vec<std::ffi::OsString>,
)> {
    use eigenlight::input::imageio::StoredSamples;
    let opts = OpenOptions {
        integer_encoding: self::encoding(encoding, "encoding")?,
        below_horizon: below_horizon(drop_below_horizon),
    };
    let ds = py
        .detach(|| Dataset::open(&path, opts))
        .map_err(|e| light_file_err(e, drop_below_horizon))?;
    let images = if stored {
        let first = py.detach(|| ds.read_stored(0)).map_err(py_err)?;
        let name = first.samples.type_name();
        macro_rules! fill {
            ($variant:ident, $values:expr) => {
                dataset_array(py, &ds, &$values, progress, |i, out| {
                    match ds.read_stored(i)?.samples {
                        StoredSamples::$variant(v) => {
                            out.copy_from_slice(&v);
                            Ok(())
                        }
                        other => Err(mixed_types(&ds, i, other.type_name(), name)),
                    }
                })?
            };
        }
        match first.samples {
            StoredSamples::U8(v) => fill!(U8, v),
            StoredSamples::U16(v) => fill!(U16, v),
            StoredSamples::F32(v) => fill!(F32, v),
        }
    } else {
        let first = py.detach(|| ds.read_image(0)).map_err(py_err)?;
        dataset_array(py, &ds, &first.pixels, progress, |i, out| {
            out.copy_from_slice(&ds.read_image(i)?.pixels);
            Ok(())
        })?
    };
    let n = ds.len();
    let flat: Vec<f64> = ds.lights.iter().flat_map(|l| l.direction).collect();
    let directions = PyArray1::from_vec(py, flat).reshape([n, 3])?;
    let names = ds
        .lights
        .iter()
        .map(|l| l.image.clone().into_os_string())
        .collect();
    Ok((images, directions, names))
}

/// The write options of a display-referred picture, checked.
fn display_options(
    exposure_ev: f32,
    tonemap: &str,
    encoding: &str,
    auto_exposure: bool,
    img: &RgbImage,
) -> PyResult<WriteOptions> {
    if !exposure_ev.is_finite() {
        return Err(value_err(format!(
            "exposure_ev={exposure_ev}: give a finite number"
        )));
    }
    let mut opts = WriteOptions {
        exposure_ev,
        tonemap: named(tonemap, "tonemap")?,
        encoding: self::encoding(encoding, "encoding")?,
    };
    if auto_exposure {
        // As `relight --exposure auto` sets it.
        opts.exposure_ev = eigenlight::color::auto_exposure_ev(&img.pixels);
    }
    Ok(opts)
}

/// (H, W, 3) float32 linear RGB as the 8-bit codes of its PNG; see the
/// package's `to_display`.
#[pyfunction]
#[pyo3(signature = (image, exposure_ev = 0.0, tonemap = "clamp", encoding = "srgb", auto_exposure = false))]
fn to_display<'py>(
    py: Python<'py>,
    image: PyReadonlyArray3<'py, f32>,
    exposure_ev: f32,
    tonemap: &str,
    encoding: &str,
    auto_exposure: bool,
) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let shape = image.shape().to_vec();
    if shape[2] != 3 {
        return Err(value_err(format!(
            "image of shape {shape:?}: give (H, W, 3), RGB last"
        )));
    }
    let img = rgb_image(&image);
    let opts = display_options(exposure_ev, tonemap, encoding, auto_exposure, &img)?;
    let codes = py.detach(|| imageio::display_8bit(&img.pixels, &opts));
    PyArray1::from_vec(py, codes).reshape([shape[0], shape[1], 3])
}

/// The names each string option takes, from the library's own lists
/// ([`Named`]): the package's `Literal` type hints are tested against them.
#[pyfunction]
fn _names() -> std::collections::BTreeMap<&'static str, Vec<&'static str>> {
    fn all<T: Named>() -> Vec<&'static str> {
        T::ALL.iter().map(|v| v.name()).collect()
    }
    use eigenlight::input::imageio::ToneMap;
    use eigenlight::model::{
        Alignment, ColorBasis, Interpolation, InterpolationSpace, Quantization,
    };
    std::collections::BTreeMap::from([
        ("encoding", all::<Encoding>()),
        ("color", all::<ColorBasis>()),
        ("align", all::<Alignment>()),
        ("quantize", all::<Quantization>()),
        ("interpolation", all::<Interpolation>()),
        ("interpolate_in", all::<InterpolationSpace>()),
        ("projection", all::<Projection>()),
        ("tonemap", all::<ToneMap>()),
        ("probe_format", all::<EnvFormat>()),
    ])
}

/// The native module; the package `eigenlight` re-exports it.
#[pymodule]
fn _eigenlight(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyModel>()?;
    m.add_function(wrap_pyfunction!(_names, m)?)?;
    m.add_class::<PyGrid>()?;
    m.add_function(wrap_pyfunction!(compress, m)?)?;
    m.add_function(wrap_pyfunction!(compress_dataset, m)?)?;
    m.add_function(wrap_pyfunction!(tiling_plan, m)?)?;
    m.add_function(wrap_pyfunction!(row_tiles, m)?)?;
    m.add_function(wrap_pyfunction!(stage_images, m)?)?;
    m.add_function(wrap_pyfunction!(compress_tile, m)?)?;
    m.add_function(wrap_pyfunction!(compress_from_tiles, m)?)?;
    m.add_function(wrap_pyfunction!(light_map_from_probe, m)?)?;
    m.add_function(wrap_pyfunction!(light_map_directional, m)?)?;
    m.add_function(wrap_pyfunction!(sky, m)?)?;
    m.add_function(wrap_pyfunction!(sun_position, m)?)?;
    m.add_function(wrap_pyfunction!(read_image, m)?)?;
    m.add_function(wrap_pyfunction!(write_image, m)?)?;
    m.add_function(wrap_pyfunction!(to_display, m)?)?;
    m.add_function(wrap_pyfunction!(read_lp, m)?)?;
    m.add_function(wrap_pyfunction!(read_dataset, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add(
        "DEFAULT_THRESHOLD",
        eigenlight::precompute::align::DEFAULT_THRESHOLD,
    )?;
    m.add(
        "DEFAULT_ANGLE_BINS",
        eigenlight::model::rotation::DEFAULT_BINS,
    )?;
    m.add(
        "DEFAULT_STATISTICS_PIXELS",
        eigenlight::precompute::compress::STATISTICS_PIXELS,
    )?;
    m.add(
        "DEFAULT_TURBIDITY",
        eigenlight::synthesis::light::sky::DEFAULT_TURBIDITY,
    )?;
    Ok(())
}
