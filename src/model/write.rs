//! Writing a model file: the tensors and metadata of the layout in the
//! [module docs](crate::model), and the save check ("never write what you
//! cannot read back").

use crate::model::read::FileTensors;
use crate::model::{
    CodedPlanes, Coefficients, ColorBasis, FORMAT_NAME, FORMAT_VERSION,
    FORMAT_VERSION_WITHOUT_8BIT_BASES, Model, basis_code,
};
use crate::{Error, Result};
use half::f16;
use safetensors::tensor::Dtype;
use std::borrow::Cow;
use std::collections::HashMap;
use std::path::Path;

impl Model {
    /// Serialises the model into safetensors bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        self.write_to(&mut out, Path::new("the model"))?;
        Ok(out)
    }

    /// The model's tensors, borrowing the big ones: what [`Model::write_to`]
    /// writes.
    pub(super) fn tensors(&self) -> Result<Vec<Tensor<'_>>> {
        self.tensors_with(None)
    }

    /// A coded model's per-pixel maps as its file stores them (PNG images),
    /// made once for files counted many times ([`Model::file_bytes_with`]).
    pub(crate) fn map_images(&self) -> Result<MapImages> {
        let (w, h) = (self.info.width, self.info.height);
        let png = |v: &[u16]| crate::model::plane_coding::encode_map(v, w, h);
        let (cluster, angle_bins) = rayon::join(
            || {
                (self.clusters() > 1)
                    .then(|| png(&self.cluster))
                    .transpose()
            },
            || {
                (!self.angle_bins.is_empty())
                    .then(|| png(&self.angle_bins))
                    .transpose()
            },
        );
        Ok(MapImages {
            cluster: cluster?,
            angle_bins: angle_bins?,
        })
    }

    /// [`Model::tensors`], a coded model's maps taken from `maps` (made by
    /// [`Model::map_images`] of a model with the same maps) where given.
    fn tensors_with<'a>(&'a self, maps: Option<&'a MapImages>) -> Result<Vec<Tensor<'a>>> {
        let i = &self.info;
        let grid = self.grid()?;
        let n = grid.len();
        let (h, w, p) = (i.height, i.width, i.components);
        let joint = i.color == ColorBasis::Joint;
        let k = self.clusters();
        // Clustered models lead every per-cluster tensor with K.
        let lead = if k > 1 { vec![k] } else { Vec::new() };
        let map_shape = if joint { vec![3, n] } else { vec![n] };
        let tensor = |name, shape: Vec<usize>, data| Tensor { name, shape, data };
        // A coded model's side information: f16 bases and means (the values
        // in memory were rounded to f16 when the planes were coded).
        let coded = self.coded.is_some();
        fn floats(v: &[f32], coded: bool) -> TensorData<'_> {
            if coded {
                TensorData::F16(v.iter().map(|&x| f16::from_f32(x)).collect())
            } else {
                TensorData::F32(v.into())
            }
        }
        let basis_shape = [lead.clone(), vec![p], map_shape.clone()].concat();
        let basis_8bit = self.coded.as_ref().and_then(|c| c.basis_8bit.as_ref());
        let mut out = vec![
            match basis_8bit {
                // 8-bit bases: the codes, and each row's offset and scale.
                Some(params) => {
                    let row = self.basis_row();
                    let codes: Vec<u8> = self
                        .basis
                        .chunks(row.max(1))
                        .zip(params)
                        .flat_map(|(r, &param)| r.iter().map(move |&v| basis_code(v, param)))
                        .collect();
                    tensor("basis", basis_shape, TensorData::U8(codes.into()))
                }
                None => tensor("basis", basis_shape, floats(&self.basis, coded)),
            },
            tensor(
                "cell_directions",
                vec![n, 3],
                TensorData::F32(grid.directions_f32().into()),
            ),
            tensor(
                "cell_solid_angles",
                vec![n],
                TensorData::F32(grid.solid_angles_f32().into()),
            ),
            tensor(
                "cell_covered",
                vec![n],
                TensorData::U8(self.covered.iter().map(|&c| c as u8).collect()),
            ),
        ];
        if let Some(params) = basis_8bit {
            let column = |j: usize| -> Vec<f32> { params.iter().map(|p| p[j]).collect() };
            out.push(tensor(
                "basis_offset",
                [lead.clone(), vec![p]].concat(),
                TensorData::F32(column(0).into()),
            ));
            out.push(tensor(
                "basis_scale",
                [lead.clone(), vec![p]].concat(),
                TensorData::F32(column(1).into()),
            ));
        }
        if let Some(mean) = &self.mean {
            out.push(tensor(
                "mean",
                [lead.clone(), map_shape].concat(),
                floats(mean, coded),
            ));
        }
        // A coded model's per-pixel maps as PNG images (bytes [len]).
        let png = |v: &[u16], made: Option<&'a Vec<u8>>| -> Result<TensorData<'a>> {
            Ok(match made {
                Some(bytes) => TensorData::U8(bytes.as_slice().into()),
                None => TensorData::U8(crate::model::plane_coding::encode_map(v, w, h)?.into()),
            })
        };
        if k > 1 {
            out.push(match self.coded {
                Some(_) => {
                    let data = png(&self.cluster, maps.and_then(|m| m.cluster.as_ref()))?;
                    tensor("cluster_map", vec![data.len()], data)
                }
                None => tensor("cluster", vec![h, w], TensorData::U16(&self.cluster)),
            });
        }
        if !self.angle_bins.is_empty() {
            out.push(match self.coded {
                Some(_) => {
                    let made = maps.and_then(|m| m.angle_bins.as_ref());
                    let data = png(&self.angle_bins, made)?;
                    tensor("angle_bin_map", vec![data.len()], data)
                }
                None => tensor("angle_bin", vec![h, w], TensorData::U16(&self.angle_bins)),
            });
        }
        let shape = if joint {
            vec![h, w, p]
        } else {
            vec![h, w, 3, p]
        };
        self.coefficient_tensors(shape, lead, &mut out);
        check_shapes(out)
    }

    /// The coefficients' tensors (of `shape`; `lead` leads the per-cluster
    /// ones): the values, or a coded model's images with where each starts,
    /// and 8-bit codes' scales and offsets.
    fn coefficient_tensors<'a>(
        &'a self,
        shape: Vec<usize>,
        lead: Vec<usize>,
        out: &mut Vec<Tensor<'a>>,
    ) {
        let p = self.info.components;
        match &self.coefficients {
            Coefficients::F32(v) => out.push(Tensor::new(
                "coefficients",
                shape,
                TensorData::F32(v.as_slice().into()),
            )),
            Coefficients::F16(v) => out.push(Tensor::new(
                "coefficients",
                shape,
                TensorData::F16(v.as_slice().into()),
            )),
            Coefficients::U8 {
                codes,
                scale,
                offset,
            } => {
                match &self.coded {
                    // A coded model: the images one after another, with
                    // where each starts (and the end of the last).
                    Some(coded) => {
                        let mut starts = Vec::with_capacity(coded.images.len() + 1);
                        let mut at = 0u64;
                        starts.push(0);
                        for img in &coded.images {
                            at += img.len() as u64;
                            starts.push(at);
                        }
                        let all: Vec<u8> = coded.images.concat();
                        out.push(Tensor::new(
                            "coefficient_images",
                            vec![all.len()],
                            TensorData::U8(all.into()),
                        ));
                        out.push(Tensor::new(
                            "coefficient_image_offsets",
                            vec![starts.len()],
                            TensorData::U64(starts),
                        ));
                    }
                    None => out.push(Tensor::new(
                        "coefficients",
                        shape,
                        TensorData::U8(codes.as_slice().into()),
                    )),
                }
                out.push(Tensor::new(
                    "coefficient_scale",
                    [lead.clone(), vec![p]].concat(),
                    TensorData::F32(scale.as_slice().into()),
                ));
                out.push(Tensor::new(
                    "coefficient_offset",
                    [lead, vec![p]].concat(),
                    TensorData::F32(offset.as_slice().into()),
                ));
            }
        }
    }

    /// Writes the model as safetensors to `w` (`path` names it in errors),
    /// streaming the tensors without copying them whole: the layout of the
    /// `safetensors` crate (tensors by descending dtype alignment, then
    /// name) with a header whose keys are sorted at every level (the crate
    /// writes metadata from a hash map, in a random order), padded with
    /// spaces to a multiple of 8 bytes: the same model gives the same bytes.
    pub fn write_to(&self, w: &mut dyn std::io::Write, path: &Path) -> Result<()> {
        write_tensors(w, self.tensors()?, &self.metadata(), path)
    }

    /// [`Model::file_bytes`] with the maps' images `maps` of
    /// [`Model::map_images`] (of this model's maps, or of a model with the
    /// same ones) instead of coding them again.
    pub(crate) fn file_bytes_with(&self, maps: &MapImages) -> Result<u64> {
        let mut c = ByteCount(0);
        let tensors = self.tensors_with(Some(maps))?;
        write_tensors(&mut c, tensors, &self.metadata(), Path::new("the model"))?;
        Ok(c.0)
    }

    pub(super) fn metadata(&self) -> HashMap<String, String> {
        let i = &self.info;
        let mut m = HashMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(k.to_string(), v);
        };
        put("format", FORMAT_NAME.into());
        let version = match &self.coded {
            Some(CodedPlanes {
                basis_8bit: Some(_),
                ..
            }) => FORMAT_VERSION,
            _ => FORMAT_VERSION_WITHOUT_8BIT_BASES,
        };
        put("format_version", version.to_string());
        put("width", i.width.to_string());
        put("height", i.height.to_string());
        put("q", i.q.to_string());
        put("projection", i.projection.name().into());
        put("components", i.components.to_string());
        put("color_basis", i.color.name().into());
        put("alignment", i.alignment.name().into());
        put("angle_bins", i.angle_bins.to_string());
        put("threshold", i.threshold.to_string());
        put("centred", i.centred.to_string());
        put("interpolation", i.interpolation.name().into());
        put("interpolation_space", i.interpolation_space.name().into());
        put("colour_space", "linear Rec.709/sRGB primaries".into());
        put("input_encoding", i.input_encoding.name().into());
        put("quantization", self.quantization().name().into());
        if let Some(c) = &self.coded {
            put("plane_quality", c.quality.to_string());
            put("plane_tile", c.tile.to_string());
        }
        put("lights", i.lights.to_string());
        put(
            "energy",
            serde_json::to_string(&i.energy).unwrap_or_else(|_| "[]".into()),
        );
        put("basis", i.basis_kind.name());
        if let Some(sel) = &i.selection {
            put("selection", sel.clone());
        }
        // Written only when clustered: unclustered files stay as they were.
        if i.clusters > 1 {
            put("clusters", i.clusters.to_string());
        }
        put(
            "created_by",
            format!("eigenlight {}", env!("CARGO_PKG_VERSION")),
        );
        m
    }

    /// Writes the model atomically, after checking the written file with
    /// this library's own loader: a model that could not be read back is
    /// never written (the error says why). The tensors are streamed to the
    /// file, and the check reads every tensor but the 8-bit codes (any byte
    /// is a code), so saving holds no second copy of the model.
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::atomic::write_atomic_checked(
            path,
            |w| self.write_to(w, path),
            |file| {
                Model::parse(&FileTensors::new(file, path)?, path, false)
                    .map(drop)
                    .map_err(|e| {
                        Error::Invalid(format!(
                            "the model for {} would not load back, so it was not written: {e}",
                            path.display()
                        ))
                    })
            },
        )
    }
}

/// A coded model's per-pixel maps as PNG images ([`Model::map_images`]).
pub(crate) struct MapImages {
    pub(super) cluster: Option<Vec<u8>>,
    pub(super) angle_bins: Option<Vec<u8>>,
}

/// A writer that counts the bytes written to it.
pub(super) struct ByteCount(pub(super) u64);

impl std::io::Write for ByteCount {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0 += b.len() as u64;
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// Every tensor's values match its shape (else an error).
fn check_shapes(out: Vec<Tensor<'_>>) -> Result<Vec<Tensor<'_>>> {
    for t in &out {
        let count: usize = t.shape.iter().product();
        if count != t.data.len() {
            return Err(Error::Invalid(format!(
                "serialising the model: tensor {} holds {} values for shape {:?}",
                t.name,
                t.data.len(),
                t.shape
            )));
        }
    }
    Ok(out)
}

/// A tensor's values as [`Model::write_to`] writes them (little-endian).
pub(super) enum TensorData<'a> {
    F32(Cow<'a, [f32]>),
    F16(Cow<'a, [f16]>),
    U16(&'a [u16]),
    U8(Cow<'a, [u8]>),
    U64(Vec<u64>),
}

/// Writes `tensors` with `metadata` as a safetensors file to `w` (`path`
/// names it in errors): tensors ordered by dtype, then name.
pub(super) fn write_tensors(
    w: &mut dyn std::io::Write,
    mut tensors: Vec<Tensor<'_>>,
    metadata: &HashMap<String, String>,
    path: &Path,
) -> Result<()> {
    tensors.sort_by(|a, b| b.data.dtype().cmp(&a.data.dtype()).then(a.name.cmp(b.name)));
    let mut header = serde_json::Map::new();
    header.insert(
        "__metadata__".into(),
        serde_json::to_value(metadata)
            .map_err(|e| Error::Invalid(format!("serialising the model: {e}")))?,
    );
    let mut offset = 0usize;
    for t in &tensors {
        let end = offset + t.data.len() * t.data.dtype().bitsize() / 8;
        header.insert(
            t.name.into(),
            serde_json::json!({
                "dtype": t.data.dtype(),
                "shape": t.shape,
                "data_offsets": [offset, end],
            }),
        );
        offset = end;
    }
    // serde_json's map is ordered by key (BTreeMap), at every level.
    let mut text = serde_json::to_vec(&serde_json::Value::Object(header))
        .map_err(|e| Error::Invalid(format!("serialising the model: {e}")))?;
    while text.len() % 8 != 0 {
        text.push(b' ');
    }
    let io = |e| Error::io(path, e);
    w.write_all(&(text.len() as u64).to_le_bytes())
        .map_err(io)?;
    w.write_all(&text).map_err(io)?;
    for t in &tensors {
        t.data.write(w).map_err(io)?;
    }
    Ok(())
}

/// A named tensor of a model file.
pub(super) struct Tensor<'a> {
    pub(super) name: &'static str,
    pub(super) shape: Vec<usize>,
    pub(super) data: TensorData<'a>,
}

impl<'a> Tensor<'a> {
    fn new(name: &'static str, shape: Vec<usize>, data: TensorData<'a>) -> Self {
        Tensor { name, shape, data }
    }
}

impl TensorData<'_> {
    fn dtype(&self) -> Dtype {
        match self {
            TensorData::F32(_) => Dtype::F32,
            TensorData::F16(_) => Dtype::F16,
            TensorData::U16(_) => Dtype::U16,
            TensorData::U8(_) => Dtype::U8,
            TensorData::U64(_) => Dtype::U64,
        }
    }

    fn len(&self) -> usize {
        match self {
            TensorData::F32(v) => v.len(),
            TensorData::F16(v) => v.len(),
            TensorData::U16(v) => v.len(),
            TensorData::U8(v) => v.len(),
            TensorData::U64(v) => v.len(),
        }
    }

    fn write(&self, w: &mut dyn std::io::Write) -> std::io::Result<()> {
        /// Values converted to bytes at a time.
        const STEP: usize = 1 << 14;
        fn each<T: Copy, const N: usize>(
            w: &mut dyn std::io::Write,
            values: &[T],
            bytes: impl Fn(T) -> [u8; N],
        ) -> std::io::Result<()> {
            let mut buf = Vec::with_capacity(STEP * N);
            for part in values.chunks(STEP) {
                buf.clear();
                buf.extend(part.iter().flat_map(|&v| bytes(v)));
                w.write_all(&buf)?;
            }
            Ok(())
        }
        match self {
            TensorData::F32(v) => each(w, v, f32::to_le_bytes),
            TensorData::F16(v) => each(w, v, f16::to_le_bytes),
            TensorData::U16(v) => each(w, v, u16::to_le_bytes),
            TensorData::U8(v) => w.write_all(v),
            TensorData::U64(v) => each(w, v, u64::to_le_bytes),
        }
    }
}
