//! `.lp` light files, the RTI convention: the first line holds the count N,
//! then N lines `filename x y z`. File names are relative to the `.lp` file's
//! folder and may contain spaces (the last three fields are the numbers).

use crate::error::{QUOTE_CHARS, escaped, escaped_bytes, quote};
use crate::{Error, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// One light of a light file: the image it lit and its direction.
#[derive(Debug, Clone, PartialEq)]
pub struct LightEntry {
    /// The image file, resolved against the `.lp` file's folder.
    pub image: PathBuf,
    /// Unit direction from the scene towards the light.
    pub direction: [f64; 3],
    /// 1-based line number in the `.lp` file (for messages).
    pub line: usize,
}

/// What to do with lights below the horizon (z < 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BelowHorizon {
    /// Refuse the file, naming the line (the default).
    #[default]
    Error,
    /// Leave such lights (and their images) out.
    Drop,
}

/// A parsed light file.
#[derive(Debug, Clone, PartialEq)]
pub struct LightFile {
    /// The `.lp` file itself.
    pub path: PathBuf,
    /// The lights kept, in file order.
    pub lights: Vec<LightEntry>,
    /// Lines dropped because their light was below the horizon.
    pub dropped_below_horizon: Vec<usize>,
    /// Lines whose light was a hair below the horizon (within
    /// [`HORIZON_TOLERANCE_DEG`]) and was moved onto it.
    pub moved_to_horizon: Vec<usize>,
    /// Lights (indices into `lights`) that name an image an earlier light
    /// names, each with that first light ([`same_images`]); their directions
    /// agree (else the file is refused). Harmless but suspicious: the image
    /// counts twice.
    pub duplicate_images: Vec<(usize, usize)>,
}

/// The words of [`read_lp`]'s refusal of a light below the horizon, which
/// [`is_below_horizon`] looks for.
const BELOW_HORIZON: &str = "below the horizon";

/// Whether `err` is [`read_lp`]'s refusal of a light below the horizon (under
/// [`BelowHorizon::Error`]), for callers that offer a way to drop such lights.
pub fn is_below_horizon(err: &Error) -> bool {
    matches!(err, Error::Line { detail, .. } if detail.contains(BELOW_HORIZON))
}

/// Lights this far below the horizon, in degrees, are moved onto it with a
/// note (real dome calibrations give z = −0.0012); farther is an error
/// unless dropped.
pub const HORIZON_TOLERANCE_DEG: f64 = 2.0;

/// Vectors shorter than this are refused as having no direction.
const MIN_NORM: f64 = 1e-6;

/// Two lights whose directions agree within this angle, in degrees, have
/// "the same direction": [`duplicate_directions`] pairs them, and one image
/// named twice must have it both times ([`parse_lp`]).
pub const SAME_DIRECTION_DEG: f64 = 0.01;

/// Reads and parses a `.lp` file ([`parse_lp_bytes`]: names that are not
/// UTF-8 are kept as the bytes they are).
pub fn read_lp(path: &Path, below: BelowHorizon) -> Result<LightFile> {
    let bytes = crate::files::read_input(path, crate::files::TEXT_MAX_BYTES)?;
    parse_lp_bytes(&bytes, path, below)
}

/// Parses the text of a `.lp` file; `path` names it in errors and anchors the
/// relative image names.
pub fn parse_lp(text: &str, path: &Path, below: BelowHorizon) -> Result<LightFile> {
    parse_lp_bytes(text.as_bytes(), path, below)
}

/// Parses the bytes of a `.lp` file. The numbers are ASCII; a file name that
/// is not UTF-8 (a dome PC's Latin-1 `café.jpg`, é the byte 0xE9) is kept
/// byte for byte, so the image on disk is found (on Unix, where a file name
/// is bytes), and messages print it with [`crate::error::escaped`].
///
/// Errors name the line: a malformed line, a zero vector, a light below the
/// horizon (under [`BelowHorizon::Error`]), a count that does not match, and
/// one image named on two lines with different directions.
pub fn parse_lp_bytes(bytes: &[u8], path: &Path, below: BelowHorizon) -> Result<LightFile> {
    let folder = path.parent().unwrap_or(Path::new("")).to_path_buf();
    let line_err = |line: usize, detail: String| Error::Line {
        path: path.to_path_buf(),
        line,
        detail,
    };
    // Strip a UTF-8 byte-order mark some Windows tools write.
    let bytes = bytes.strip_prefix("\u{feff}".as_bytes()).unwrap_or(bytes);
    let mut lines = bytes
        .split(|&b| b == b'\n')
        .enumerate()
        .map(|(i, l)| (i + 1, trim_line(l)))
        .filter(|(_, l)| !l.is_empty());

    let (count_line, count_text) = lines.next().ok_or_else(|| {
        Error::format(
            path,
            "empty light file: expected the number of lights on the first line",
        )
    })?;
    let count: usize = std::str::from_utf8(count_text)
        .ok()
        .and_then(|t| t.split_whitespace().next())
        .and_then(|t| t.parse().ok())
        .ok_or_else(|| {
            line_err(
                count_line,
                format!(
                    "expected the number of lights, found {}",
                    quote_bytes(count_text)
                ),
            )
        })?;

    let mut lights = Vec::with_capacity(count.min(100_000));
    let mut dropped = Vec::new();
    let mut moved = Vec::new();
    let mut seen = 0usize;
    for (line, content) in lines {
        seen += 1;
        if seen > count {
            return Err(line_err(
                line,
                format!(
                    "the first line says {count} lights but there are more lines; fix the count or remove the extra lines"
                ),
            ));
        }
        let mut entry = parse_light_line(content, line, &folder).map_err(|d| line_err(line, d))?;
        if let Some(d) = onto_horizon(entry.direction) {
            entry.direction = d;
            moved.push(line);
        }
        if entry.direction[2] < 0.0 {
            match below {
                BelowHorizon::Error => {
                    return Err(line_err(
                        line,
                        format!(
                            "light direction ({:.4}, {:.4}, {:.4}) is {:.1}° {BELOW_HORIZON} \
                             (more than {HORIZON_TOLERANCE_DEG}°); fix the direction, or read the file \
                             with lights below the horizon dropped (BelowHorizon::Drop)",
                            entry.direction[0],
                            entry.direction[1],
                            entry.direction[2],
                            -entry.direction[2].asin().to_degrees()
                        ),
                    ));
                }
                BelowHorizon::Drop => {
                    dropped.push(line);
                    continue;
                }
            }
        }
        lights.push(entry);
    }
    if seen < count {
        return Err(Error::format(
            path,
            format!(
                "the first line says {count} lights but only {seen} light lines follow; fix the count or add the missing lines"
            ),
        ));
    }
    // One photograph was taken under one light: an image named twice with
    // two directions is a mistake in the file (a copied line whose name or
    // numbers were not edited), and fitting both would blur the pixel's
    // reflection function between them.
    let duplicate_images = same_images(&lights);
    let cos_same = SAME_DIRECTION_DEG.to_radians().cos();
    if let Some(&(a, b)) = duplicate_images
        .iter()
        .find(|&&(a, b)| dot(lights[a].direction, lights[b].direction) < cos_same)
    {
        let (da, db) = (lights[a].direction, lights[b].direction);
        return Err(line_err(
            lights[b].line,
            format!(
                "image {} is named on lines {} and {} with different light directions \
                 ({:.4}, {:.4}, {:.4}) and ({:.4}, {:.4}, {:.4}); an image has one light: \
                 fix the name or the direction, or remove one of the lines",
                escaped(&lights[b].image),
                lights[a].line,
                lights[b].line,
                da[0],
                da[1],
                da[2],
                db[0],
                db[1],
                db[2]
            ),
        ));
    }
    Ok(LightFile {
        path: path.to_path_buf(),
        lights,
        dropped_below_horizon: dropped,
        moved_to_horizon: moved,
        duplicate_images,
    })
}

/// A line without its line end and the white space around it: Unicode
/// white space where the line is UTF-8, ASCII white space otherwise.
fn trim_line(line: &[u8]) -> &[u8] {
    let line = line.strip_suffix(b"\r").unwrap_or(line);
    match std::str::from_utf8(line) {
        Ok(text) => text.trim().as_bytes(),
        Err(_) => line.trim_ascii(),
    }
}

/// `bytes` for an error message as [`quote`] gives text; bytes outside
/// UTF-8 as `\xNN` ([`crate::error::escaped_bytes`]).
fn quote_bytes(bytes: &[u8]) -> String {
    match std::str::from_utf8(bytes) {
        Ok(text) => quote(text),
        Err(_) => {
            let head = &bytes[..bytes.len().min(QUOTE_CHARS)];
            let rest = bytes.len() - head.len();
            if rest == 0 {
                format!("\"{}\"", escaped_bytes(head))
            } else {
                format!("\"{}\"… ({rest} more bytes)", escaped_bytes(head))
            }
        }
    }
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// A unit direction a hair below the horizon (within
/// [`HORIZON_TOLERANCE_DEG`]) moved onto it; `None` for any other direction
/// (above the horizon, or farther below).
pub fn onto_horizon(d: [f64; 3]) -> Option<[f64; 3]> {
    let horizon_z = -HORIZON_TOLERANCE_DEG.to_radians().sin();
    (d[2] < 0.0 && d[2] >= horizon_z).then(|| {
        crate::vec3::unit_direction([d[0], d[1], 0.0], MIN_NORM).unwrap_or([1.0, 0.0, 0.0])
    })
}

/// A light direction as given (any length) made a unit vector, `None` when
/// it is not finite or (nearly) zero.
pub fn unit_light_direction(v: [f64; 3]) -> Option<[f64; 3]> {
    crate::vec3::unit_direction(v, MIN_NORM)
}

/// Parses `filename x y z`, where the file name may contain spaces. The
/// fields are split at ASCII white space (the numbers are ASCII; splitting
/// at any Unicode space would cut a name's multi-byte character).
fn parse_light_line(content: &[u8], line: usize, folder: &Path) -> Result<LightEntry, String> {
    let mut rest = content;
    let mut nums = [0.0f64; 3];
    for k in (0..3).rev() {
        let t = rest.trim_ascii_end();
        let split = t
            .iter()
            .rposition(u8::is_ascii_whitespace)
            .ok_or_else(|| format!("expected `filename x y z`, found {}", quote_bytes(content)))?;
        let field = &t[split + 1..];
        nums[k] = std::str::from_utf8(field)
            .ok()
            .and_then(|f| f.parse::<f64>().ok())
            .ok_or_else(|| {
                format!(
                    "expected a number for the light direction, found {} in {}",
                    quote_bytes(field),
                    quote_bytes(content)
                )
            })?;
        if !nums[k].is_finite() {
            return Err(format!(
                "light direction component {} is not finite",
                quote_bytes(field)
            ));
        }
        rest = &t[..split];
    }
    let name = rest.trim_ascii();
    if name.is_empty() {
        return Err(format!(
            "missing image file name in {}",
            quote_bytes(content)
        ));
    }
    let Some(direction) = crate::vec3::unit_direction(nums, MIN_NORM) else {
        return Err(format!(
            "light direction ({}, {}, {}) is a zero vector; give the direction towards the light",
            nums[0], nums[1], nums[2]
        ));
    };
    // Windows-made .lp files use backslashes; on Unix treat them as separators.
    let name: Vec<u8> = if std::path::MAIN_SEPARATOR == '/' {
        name.iter()
            .map(|&b| if b == b'\\' { b'/' } else { b })
            .collect()
    } else {
        name.to_vec()
    };
    let name = file_name(name);
    let image = if name.is_absolute() {
        name
    } else {
        folder.join(name)
    };
    Ok(LightEntry {
        image,
        direction,
        line,
    })
}

/// A file name from a `.lp` line's bytes: UTF-8 as text; other bytes as
/// they are on Unix (a file name there is bytes), through a lossy decoding
/// elsewhere (such a name cannot be spelled there).
fn file_name(name: Vec<u8>) -> PathBuf {
    match String::from_utf8(name) {
        Ok(text) => PathBuf::from(text),
        #[cfg(unix)]
        Err(e) => {
            use std::os::unix::ffi::OsStringExt;
            PathBuf::from(std::ffi::OsString::from_vec(e.into_bytes()))
        }
        #[cfg(not(unix))]
        Err(e) => PathBuf::from(String::from_utf8_lossy(e.as_bytes()).into_owned()),
    }
}

/// Formats a light file's text: the count, then `filename x y z` lines.
pub fn format_lp<'a>(entries: impl IntoIterator<Item = (&'a str, [f64; 3])>) -> String {
    let entries: Vec<_> = entries.into_iter().collect();
    let mut s = format!("{}\n", entries.len());
    for (name, d) in entries {
        s.push_str(&format!("{name} {:.9} {:.9} {:.9}\n", d[0], d[1], d[2]));
    }
    s
}

/// Pairs (first, later) of lights naming one image, as indices into
/// `lights`: every light whose image an earlier light names, with the first
/// light naming it, in file order. One hash of the names: linear time.
/// Names are compared as paths ([`Path`]'s equality: `a/./b.png` is
/// `a/b.png`), not through the file system.
pub fn same_images(lights: &[LightEntry]) -> Vec<(usize, usize)> {
    let mut first: HashMap<&Path, usize> = HashMap::with_capacity(lights.len());
    let mut out = Vec::new();
    for (i, l) in lights.iter().enumerate() {
        match first.entry(l.image.as_path()) {
            std::collections::hash_map::Entry::Occupied(e) => out.push((*e.get(), i)),
            std::collections::hash_map::Entry::Vacant(e) => {
                e.insert(i);
            }
        }
    }
    out
}

/// Pairs (i, j), i < j, of lights whose unit directions agree within
/// `tolerance_rad` (a · b ≥ cos tolerance), as indices into `lights` (used to
/// warn about duplicate directions): the first `max_pairs` of them in the
/// order (i, then j) of comparing every pair, which they equal.
///
/// A spatial hash instead of every pair (10⁶ lights took minutes): the
/// directions go into cubic buckets of twice the tolerance's chord, so a
/// light's partners lie in its own bucket or, per axis, in the one beside
/// it on the side of the bucket it sits nearer (8 buckets, not 27). The
/// cost is linear in the lights plus the lights that share those buckets;
/// crowds of lights in one place are pairs, and `max_pairs` ends the search
/// early (10⁶ lights of one direction give their first pairs at once).
pub fn duplicate_directions(
    lights: &[LightEntry],
    tolerance_rad: f64,
    max_pairs: usize,
) -> Vec<(usize, usize)> {
    let cos_tol = tolerance_rad.cos();
    let mut out = Vec::new();
    if lights.len() < 2 || max_pairs == 0 || tolerance_rad.is_nan() {
        return out;
    }
    // Unit vectors at an angle t lie a chord 2·sin(t/2) apart; a hair more
    // keeps pairs exactly at the tolerance inside the search despite
    // rounding. At least 2/2²⁰ per bucket: 21 bits an axis pack a key into
    // a u64 (a finer tolerance only widens the search, never misses).
    let chord = 2.0 * (tolerance_rad.clamp(0.0, std::f64::consts::PI) / 2.0).sin();
    let size = (2.0 * chord * (1.0 + 1e-9) + 1e-12).max(2.0 / f64::from(1u32 << 20));
    const BIAS: i64 = 1 << 20;
    let cell = |v: f64| ((v / size).floor() as i64).clamp(-BIAS + 1, BIAS - 2);
    let key = |c: [i64; 3]| {
        c.iter().fold(0u64, |k, &x| {
            (k << 21) | (x + BIAS) as u64 & ((1 << 21) - 1)
        })
    };
    let mut buckets: HashMap<u64, Vec<usize>, CellHash> =
        HashMap::with_capacity_and_hasher(lights.len(), CellHash);
    let mut cells = Vec::with_capacity(lights.len());
    for (i, l) in lights.iter().enumerate() {
        let c = l.direction.map(cell);
        buckets.entry(key(c)).or_default().push(i);
        cells.push(c);
    }
    let mut partners = Vec::new();
    for (i, l) in lights.iter().enumerate() {
        let d = l.direction;
        let c = cells[i];
        // Per axis the neighbouring bucket on the nearer side: a partner
        // within `chord` ≤ size/2 cannot be on the farther side.
        let side = [0, 1, 2].map(|a| {
            if d[a] / size - c[a] as f64 >= 0.5 {
                1
            } else {
                -1
            }
        });
        partners.clear();
        for corner in 0..8 {
            let n = [0, 1, 2].map(|a| c[a] + if corner >> a & 1 == 1 { side[a] } else { 0 });
            let Some(members) = buckets.get(&key(n)) else {
                continue;
            };
            // Members are in rising order: only those after i.
            let after = members.partition_point(|&j| j <= i);
            partners.extend(
                members[after..]
                    .iter()
                    .filter(|&&j| dot(d, lights[j].direction) >= cos_tol),
            );
        }
        partners.sort_unstable();
        for &j in partners.iter() {
            out.push((i, j));
            if out.len() == max_pairs {
                return out;
            }
        }
    }
    out
}

/// The hasher of [`duplicate_directions`]' bucket keys: one multiply-xorshift
/// of the packed key (SipHash's resistance to chosen keys buys nothing for
/// a function's own table and cost most of its time).
#[derive(Debug, Clone, Copy, Default)]
struct CellHash;

impl std::hash::BuildHasher for CellHash {
    type Hasher = CellHasher;
    fn build_hasher(&self) -> CellHasher {
        CellHasher(0)
    }
}

#[derive(Debug, Clone, Copy)]
struct CellHasher(u64);

impl std::hash::Hasher for CellHasher {
    fn finish(&self) -> u64 {
        crate::input::dataset::splitmix64(self.0)
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = self.0.rotate_left(8) ^ u64::from(b);
        }
    }
    fn write_u64(&mut self, v: u64) {
        self.0 ^= v;
    }
}

/// One light of a weighted light set: a direction and an RGB weight.
pub type WeightedLight = ([f64; 3], [f32; 3]);

/// Reads a weighted light set: one light a line, `x y z r g b` (or `x y z w`
/// for a grey weight); blank lines and lines starting with `#` are skipped.
/// The direction points towards the light and is normalised; a weight
/// multiplies that light's OLAT image.
pub fn read_weighted_lights(path: &Path) -> Result<Vec<WeightedLight>> {
    let bytes = crate::files::read_input(path, crate::files::TEXT_MAX_BYTES)?;
    let text = String::from_utf8_lossy(&bytes);
    parse_weighted_lights(&text, path)
}

/// Parses the text of a weighted light set (see [`read_weighted_lights`]).
pub fn parse_weighted_lights(text: &str, path: &Path) -> Result<Vec<WeightedLight>> {
    let mut out = Vec::new();
    for (i, raw) in text.split('\n').enumerate() {
        let line = raw.trim_end_matches('\r').trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let err = |detail: String| Error::Line {
            path: path.to_path_buf(),
            line: i + 1,
            detail,
        };
        let nums: Vec<f64> = line
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|t| !t.is_empty())
            .map(|t| {
                t.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| err(format!("{} is not a finite number", quote(t))))
            })
            .collect::<Result<_>>()?;
        let weight = match nums.len() {
            4 => [nums[3] as f32; 3],
            6 => [nums[3] as f32, nums[4] as f32, nums[5] as f32],
            k if k > 6 => {
                return Err(err(format!(
                    "expected `x y z r g b` or `x y z w`, found {k} numbers in {}",
                    quote(line)
                )));
            }
            k => {
                return Err(err(format!(
                    "expected `x y z r g b` or `x y z w`, found {k} numbers"
                )));
            }
        };
        if weight.iter().any(|w| !w.is_finite()) {
            return Err(err(format!(
                "the weight {:?} is out of range (beyond 3.4e38)",
                &nums[3..]
            )));
        }
        let Some(direction) = crate::vec3::unit_direction([nums[0], nums[1], nums[2]], MIN_NORM)
        else {
            return Err(err("light direction is a zero vector".into()));
        };
        out.push((direction, weight));
    }
    if out.is_empty() {
        return Err(Error::format(path, "no lights in the weighted light set"));
    }
    Ok(out)
}

/// Formats a weighted light set (see [`read_weighted_lights`]).
pub fn format_weighted_lights(lights: &[WeightedLight]) -> String {
    let mut s = String::from("# eigenlight weighted light set: x y z r g b\n");
    for (d, w) in lights {
        s.push_str(&format!(
            "{:.9} {:.9} {:.9} {:e} {:e} {:e}\n",
            d[0], d[1], d[2], w[0], w[1], w[2]
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<LightFile> {
        parse_lp(text, Path::new("/data/set/lights.lp"), BelowHorizon::Error)
    }

    #[test]
    fn plain_file() {
        let f = parse("2\na.jpg 0 0 1\nb.jpg 3 0 4\n").unwrap();
        assert_eq!(f.lights.len(), 2);
        assert_eq!(f.lights[0].image, PathBuf::from("/data/set/a.jpg"));
        let d = f.lights[1].direction;
        assert!((d[0] - 0.6).abs() < 1e-12 && (d[2] - 0.8).abs() < 1e-12);
        assert_eq!(f.lights[1].line, 3);
    }

    #[test]
    fn crlf_tabs_trailing_space_and_no_final_newline() {
        let f = parse("2\r\na.jpg\t0.1\t0.2\t0.9  \r\nb.jpg 0 0 1   ").unwrap();
        assert_eq!(f.lights.len(), 2);
        assert_eq!(f.lights[1].image, PathBuf::from("/data/set/b.jpg"));
    }

    #[test]
    fn spaces_in_file_names() {
        let f = parse("1\nmy photo 01.jpg -0.5 0.5 0.7071\n").unwrap();
        assert_eq!(
            f.lights[0].image,
            PathBuf::from("/data/set/my photo 01.jpg")
        );
        assert!(f.lights[0].direction[0] < 0.0);
    }

    #[test]
    fn blank_lines_and_bom_are_ignored() {
        let f = parse("\u{feff}2\n\na.png 0 0 1\n\nb.png 0 1 1\n\n").unwrap();
        assert_eq!(f.lights.len(), 2);
    }

    #[test]
    fn count_mismatch_is_an_error() {
        let e = parse("3\na.jpg 0 0 1\nb.jpg 0 0 1\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("lights.lp") && e.contains("3 lights") && e.contains("only 2"),
            "{e}"
        );
        let e = parse("1\na.jpg 0 0 1\nb.jpg 0 1 1\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains(":3:") && e.contains("more lines"), "{e}");
    }

    #[test]
    fn zero_vector_names_the_line() {
        let e = parse("2\na.jpg 0 0 1\nb.jpg 0 0 0\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("lights.lp:3:") && e.contains("zero vector"),
            "{e}"
        );
    }

    #[test]
    fn bad_numbers_name_the_line() {
        let e = parse("1\na.jpg 0 x 1\n").unwrap_err().to_string();
        assert!(e.contains(":2:") && e.contains("\"x\""), "{e}");
        let e = parse("1\n0 0 1\n").unwrap_err().to_string();
        assert!(e.contains(":2:"), "{e}");
        let e = parse("many\n").unwrap_err().to_string();
        assert!(e.contains(":1:"), "{e}");
    }

    #[test]
    fn below_horizon_error_or_drop() {
        let text = "2\na.jpg 0 0 1\nb.jpg 0 1 -0.2\n";
        let e = parse(text).unwrap_err().to_string();
        assert!(e.contains(":3:") && e.contains("below the horizon"), "{e}");
        let f = parse_lp(text, Path::new("l.lp"), BelowHorizon::Drop).unwrap();
        assert_eq!(f.lights.len(), 1);
        assert_eq!(f.dropped_below_horizon, vec![3]);
    }

    #[test]
    fn format_round_trip() {
        let text = format_lp([("a b.exr", [0.0, 0.6, 0.8]), ("c.exr", [0.0, 0.0, 1.0])]);
        let f = parse(&text).unwrap();
        assert_eq!(f.lights[0].image, PathBuf::from("/data/set/a b.exr"));
        assert!((f.lights[0].direction[1] - 0.6).abs() < 1e-9);
    }

    #[test]
    fn weighted_lights_parse_and_round_trip() {
        let p = Path::new("w.txt");
        let l = parse_weighted_lights("# c\n0 0 2 0.5\r\n\n1,0,1, 1 2 3\n", p).unwrap();
        assert_eq!(l.len(), 2);
        assert_eq!(l[0], ([0.0, 0.0, 1.0], [0.5; 3]));
        assert!((l[1].0[0] - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-12);
        let back = parse_weighted_lights(&format_weighted_lights(&l), p).unwrap();
        assert!((back[1].1[2] - 3.0).abs() < 1e-6);
        let e = parse_weighted_lights("0 0 1 1\n0 0 1\n", p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("w.txt:2:"), "{e}");
        let e = parse_weighted_lights("0 0 0 1\n", p)
            .unwrap_err()
            .to_string();
        assert!(e.contains("zero vector"), "{e}");
    }

    #[test]
    fn duplicates_found() {
        let f = parse("3\na 0 0 1\nb 0 0.0001 1\nc 1 0 1\n").unwrap();
        assert_eq!(
            duplicate_directions(&f.lights, 1e-3, usize::MAX),
            vec![(0, 1)]
        );
    }

    /// Every pair, as the spatial hash replaced it.
    fn all_pairs(lights: &[LightEntry], tolerance_rad: f64) -> Vec<(usize, usize)> {
        let cos_tol = tolerance_rad.cos();
        let mut out = Vec::new();
        for i in 0..lights.len() {
            for j in i + 1..lights.len() {
                if dot(lights[i].direction, lights[j].direction) >= cos_tol {
                    out.push((i, j));
                }
            }
        }
        out
    }

    fn entries(directions: &[[f64; 3]]) -> Vec<LightEntry> {
        directions
            .iter()
            .enumerate()
            .map(|(i, &direction)| LightEntry {
                image: PathBuf::from(format!("{i}.png")),
                direction,
                line: i + 2,
            })
            .collect()
    }

    #[test]
    fn the_spatial_hash_gives_exactly_the_pairs_of_comparing_every_pair() {
        // Random sets with crowds: directions scattered over the hemisphere,
        // and copies of some moved by about the tolerance (pairs just inside
        // and just outside it), repeated ones, lights on the bucket grid's
        // planes (0 and ±1 components, the zenith).
        let mut next = crate::files::xorshift(0x9E37_79B9_7F4A_7C15);
        let mut uniform = move || (next() >> 11) as f64 / (1u64 << 53) as f64;
        for round in 0..24 {
            let tolerance_rad = [1e-2f64.to_radians(), 1e-3, 0.05, 0.3, 1e-7, 3.2][round % 6];
            let mut dirs: Vec<[f64; 3]> = Vec::new();
            for _ in 0..400 {
                let z = uniform();
                let phi = std::f64::consts::TAU * uniform();
                let r = (1.0 - z * z).sqrt();
                dirs.push([r * phi.cos(), r * phi.sin(), z]);
            }
            for k in 0..300 {
                let base = dirs[k % 150];
                let spread = tolerance_rad.min(1.0) * (0.5 + uniform());
                let jitter = [uniform() - 0.5, uniform() - 0.5, uniform() - 0.5];
                let moved = [0, 1, 2].map(|a| base[a] + 1.2 * spread * jitter[a]);
                dirs.push(unit_light_direction(moved).unwrap());
                if k % 37 == 0 {
                    dirs.push(base);
                }
            }
            dirs.extend([
                [0.0, 0.0, 1.0],
                [0.0, 0.0, 1.0],
                [1.0, 0.0, 0.0],
                [0.0, -1.0, 0.0],
            ]);
            let lights = entries(&dirs);
            let truth = all_pairs(&lights, tolerance_rad);
            assert!(!truth.is_empty());
            assert_eq!(
                duplicate_directions(&lights, tolerance_rad, usize::MAX),
                truth,
                "tolerance {tolerance_rad}"
            );
            // A limit keeps the first pairs of that order.
            let cut = truth.len() / 3 + 1;
            assert_eq!(
                duplicate_directions(&lights, tolerance_rad, cut),
                truth[..cut]
            );
        }
        assert!(duplicate_directions(&entries(&[[0.0, 0.0, 1.0]]), 0.1, 10).is_empty());
    }

    #[test]
    fn a_million_directions_are_paired_in_linear_time() {
        // 10⁶ scattered lights (some 7,600 pairs within 0.01°), then 10⁶
        // of one direction (5·10¹¹ pairs): the limit ends each search. Each
        // took minutes when every pair was compared.
        let mut next = crate::files::xorshift(0x2545_F491_4F6C_DD1D);
        let mut uniform = move || (next() >> 11) as f64 / (1u64 << 53) as f64;
        let scattered: Vec<[f64; 3]> = (0..1_000_000)
            .map(|_| {
                let z = uniform();
                let phi = std::f64::consts::TAU * uniform();
                let r = (1.0 - z * z).sqrt();
                [r * phi.cos(), r * phi.sin(), z]
            })
            .collect();
        let tol = SAME_DIRECTION_DEG.to_radians();
        let started = std::time::Instant::now();
        let pairs = duplicate_directions(&entries(&scattered), tol, 1000);
        assert_eq!(pairs.len(), 1000);
        for &(i, j) in &pairs {
            assert!(i < j && dot(scattered[i], scattered[j]) >= tol.cos());
        }
        let same = entries(&vec![[0.6, 0.0, 0.8]; 1_000_000]);
        let pairs = duplicate_directions(&same, tol, 1000);
        assert_eq!(pairs.len(), 1000);
        assert_eq!(pairs[999], (0, 1000));
        let seconds = started.elapsed().as_secs_f64();
        assert!(seconds < 30.0, "{seconds} s");
    }

    #[test]
    fn one_image_named_twice() {
        // Different directions: refused, naming both lines and the image.
        let e = parse("3\na.png 0 0 1\nb.png 0 1 1\n./a.png 1 0 1\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("lights.lp:4:")
                && e.contains("lines 2 and 4")
                && e.contains("image /data/set/./a.png"),
            "{e}"
        );
        // The same direction: kept, and listed for a warning.
        let f = parse("3\na.png 0 0 1\nb.png 0 1 1\na.png 0 0 2\n").unwrap();
        assert_eq!(f.lights.len(), 3);
        assert_eq!(f.duplicate_images, vec![(0, 2)]);
        assert!(
            parse("2\na.png 0 0 1\nA.png 0 1 1\n")
                .unwrap()
                .duplicate_images
                .is_empty()
        );
        // Linear: 10⁶ lines, the copied name on the last.
        let mut text = String::from("1000001\n");
        for i in 0..1_000_000 {
            text.push_str(&format!("img{i}.png 0.{} 0.5 0.5\n", i % 1000));
        }
        text.push_str("img0.png 0 0 1\n");
        let started = std::time::Instant::now();
        let e = parse(&text).unwrap_err().to_string();
        assert!(
            e.contains(":1000002:") && e.contains("lines 2 and 1000002"),
            "{e}"
        );
        assert!(started.elapsed().as_secs_f64() < 30.0);
    }

    #[test]
    fn names_that_are_not_utf8_are_kept_as_bytes() {
        // Latin-1 "café 1.png": é is the byte 0xE9, alone not UTF-8.
        let text = b"\xef\xbb\xbf2\r\ncaf\xe9 1.png 0 0 1\r\nb.png\t0 1 1\r\n";
        let f = parse_lp_bytes(text, Path::new("/d/l.lp"), BelowHorizon::Error).unwrap();
        assert_eq!(f.lights.len(), 2);
        #[cfg(unix)]
        {
            use std::os::unix::ffi::OsStrExt;
            assert_eq!(
                f.lights[0].image.as_os_str().as_bytes(),
                b"/d/caf\xe9 1.png"
            );
        }
        assert_eq!(f.lights[1].image, PathBuf::from("/d/b.png"));
        // Messages print such bytes escaped.
        let e = parse_lp_bytes(
            b"1\ncaf\xe9.png 0 x 1\n",
            Path::new("/d/l.lp"),
            BelowHorizon::Error,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("caf\\xe9.png 0 x 1") && e.contains(":2:"), "{e}");
        let e = parse_lp_bytes(b"\xff\n", Path::new("/d/l.lp"), BelowHorizon::Error)
            .unwrap_err()
            .to_string();
        assert!(e.contains("\\xff"), "{e}");
        // Unicode white space does not split fields (it once cut a
        // character in two); around the line it is trimmed.
        let e = parse("1\na.png 0 0\u{3000}1\n").unwrap_err().to_string();
        assert!(e.contains(":2:"), "{e}");
        assert_eq!(
            parse("1\n\u{a0}a.png 0 0 1\u{2003}\n")
                .unwrap()
                .lights
                .len(),
            1
        );
    }

    #[test]
    fn parser_never_panics_and_errors_name_the_file() {
        // A fuzz-style property test like the model loader's: random edits
        // of a valid file (bytes, whole numbers, long lines) parse or fail
        // with an error naming the file; a kept light is a unit vector on
        // or above the horizon; quoted text stays short.
        let good = "3\na.png 0 0 1\nb c.png 0.5 0 0.8\nd.png -0.3 0.2 0.9\n";
        let mut next = crate::files::xorshift(0x2545_F491_4F6C_DD1Du64);
        let pieces = [
            "1e308",
            "-1e308",
            "nan",
            "inf",
            "-0",
            "1e-320",
            "0",
            "18446744073709551616",
            " ",
            "\t",
            "\r\n",
            "\n",
            "é",
            "\u{feff}",
            "-0.0012",
            "x",
        ];
        for round in 0..4000 {
            let mut text: Vec<char> = good.chars().collect();
            for _ in 0..(1 + next() % 4) {
                let i = (next() as usize) % (text.len() + 1);
                match next() % 3 {
                    0 if !text.is_empty() => {
                        text.remove(i.min(text.len() - 1));
                    }
                    1 => {
                        let p = pieces[(next() as usize) % pieces.len()];
                        for (k, c) in p.chars().enumerate() {
                            text.insert((i + k).min(text.len()), c);
                        }
                    }
                    _ => text.insert(i.min(text.len()), char::from(next() as u8 % 128)),
                }
            }
            let mut text: String = text.into_iter().collect();
            if round % 500 == 0 {
                text.push_str(&"9".repeat(5000));
            }
            for below in [BelowHorizon::Error, BelowHorizon::Drop] {
                match parse_lp(&text, Path::new("/d/fuzz.lp"), below) {
                    Ok(f) => {
                        for l in &f.lights {
                            let n = l.direction.iter().map(|v| v * v).sum::<f64>().sqrt();
                            assert!((n - 1.0).abs() < 1e-9, "{text:?}: {l:?}");
                            assert!(l.direction[2] >= 0.0, "{text:?}: {l:?}");
                        }
                    }
                    Err(e) => {
                        let m = e.to_string();
                        assert!(m.contains("fuzz.lp"), "{m}");
                        assert!(m.len() < 600, "message of {} bytes: {m}", m.len());
                    }
                }
            }
            let _ = parse_weighted_lights(&text, Path::new("/d/fuzz.txt"));
        }
    }

    #[test]
    fn lights_a_hair_below_the_horizon_move_onto_it() {
        let f = parse_lp(
            "2\na.png 0.6 0.8 -0.0012\nb.png 0 0 1\n",
            Path::new("/d/l.lp"),
            BelowHorizon::Error,
        )
        .unwrap();
        assert_eq!(f.moved_to_horizon, vec![2]);
        let d = f.lights[0].direction;
        assert!(d[2] == 0.0 && (d[0] - 0.6).abs() < 1e-12 && (d[1] - 0.8).abs() < 1e-12);
        // Farther than 2° stays an error naming the line.
        let e = parse_lp(
            "1\na.png 1 0 -0.05\n",
            Path::new("/d/l.lp"),
            BelowHorizon::Error,
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("l.lp:2") && e.contains("below the horizon"),
            "{e}"
        );
    }
}
