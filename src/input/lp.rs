//! `.lp` light files, the RTI convention: the first line holds the count N,
//! then N lines `filename x y z`. File names are relative to the `.lp` file's
//! folder and may contain spaces (the last three fields are the numbers).

use crate::{Error, Result};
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

/// At most this many characters of a bad line are quoted in messages.
const QUOTE_CHARS: usize = 100;

/// `text` for an error message: quoted, cut to `QUOTE_CHARS` characters.
pub fn quote(text: &str) -> String {
    let mut chars = text.chars();
    let head: String = chars.by_ref().take(QUOTE_CHARS).collect();
    let rest = chars.count();
    if rest == 0 {
        format!("{head:?}")
    } else {
        format!("{head:?}… ({rest} more characters)")
    }
}

/// Vectors shorter than this are refused as having no direction.
const MIN_NORM: f64 = 1e-6;

/// Reads and parses a `.lp` file.
pub fn read_lp(path: &Path, below: BelowHorizon) -> Result<LightFile> {
    let bytes = crate::files::read_input(path, crate::files::TEXT_MAX_BYTES)?;
    let text = String::from_utf8_lossy(&bytes);
    parse_lp(&text, path, below)
}

/// Parses the text of a `.lp` file; `path` names it in errors and anchors the
/// relative image names.
pub fn parse_lp(text: &str, path: &Path, below: BelowHorizon) -> Result<LightFile> {
    let folder = path.parent().unwrap_or(Path::new("")).to_path_buf();
    let line_err = |line: usize, detail: String| Error::Line {
        path: path.to_path_buf(),
        line,
        detail,
    };
    // Strip a UTF-8 byte-order mark some Windows tools write.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text
        .split('\n')
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim_end_matches('\r').trim()))
        .filter(|(_, l)| !l.is_empty());

    let (count_line, count_text) = lines.next().ok_or_else(|| {
        Error::format(
            path,
            "empty light file: expected the number of lights on the first line",
        )
    })?;
    let count: usize = count_text
        .split_whitespace()
        .next()
        .and_then(|t| t.parse().ok())
        .ok_or_else(|| {
            line_err(
                count_line,
                format!("expected the number of lights, found {}", quote(count_text)),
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
    Ok(LightFile {
        path: path.to_path_buf(),
        lights,
        dropped_below_horizon: dropped,
        moved_to_horizon: moved,
    })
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

/// Parses `filename x y z`, where the file name may contain spaces.
fn parse_light_line(content: &str, line: usize, folder: &Path) -> Result<LightEntry, String> {
    let mut rest = content;
    let mut nums = [0.0f64; 3];
    for k in (0..3).rev() {
        let t = rest.trim_end();
        let split = t
            .rfind(char::is_whitespace)
            .ok_or_else(|| format!("expected `filename x y z`, found {}", quote(content)))?;
        let field = &t[split + 1..];
        nums[k] = field.parse::<f64>().map_err(|_| {
            format!(
                "expected a number for the light direction, found {} in {}",
                quote(field),
                quote(content)
            )
        })?;
        if !nums[k].is_finite() {
            return Err(format!(
                "light direction component {} is not finite",
                quote(field)
            ));
        }
        rest = &t[..split];
    }
    let name = rest.trim();
    if name.is_empty() {
        return Err(format!("missing image file name in {}", quote(content)));
    }
    let Some(direction) = crate::vec3::unit_direction(nums, MIN_NORM) else {
        return Err(format!(
            "light direction ({}, {}, {}) is a zero vector; give the direction towards the light",
            nums[0], nums[1], nums[2]
        ));
    };
    // Windows-made .lp files use backslashes; on Unix treat them as separators.
    let name = if std::path::MAIN_SEPARATOR == '/' {
        name.replace('\\', "/")
    } else {
        name.to_string()
    };
    let image = if Path::new(&name).is_absolute() {
        PathBuf::from(name)
    } else {
        folder.join(name)
    };
    Ok(LightEntry {
        image,
        direction,
        line,
    })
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

/// Pairs of lights whose directions agree within `tolerance_rad`, as indices
/// into `lights` (used to warn about duplicate directions).
pub fn duplicate_directions(lights: &[LightEntry], tolerance_rad: f64) -> Vec<(usize, usize)> {
    let cos_tol = tolerance_rad.cos();
    let mut out = Vec::new();
    for i in 0..lights.len() {
        for j in i + 1..lights.len() {
            let (a, b) = (lights[i].direction, lights[j].direction);
            if a[0] * b[0] + a[1] * b[1] + a[2] * b[2] >= cos_tol {
                out.push((i, j));
            }
        }
    }
    out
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
        assert_eq!(duplicate_directions(&f.lights, 1e-3), vec![(0, 1)]);
    }

    #[test]
    fn parser_never_panics_and_errors_name_the_file() {
        // A fuzz-style property test like the model loader's: random edits
        // of a valid file (bytes, whole numbers, long lines) parse or fail
        // with an error naming the file; a kept light is a unit vector on
        // or above the horizon; quoted text stays short.
        let good = "3\na.png 0 0 1\nb c.png 0.5 0 0.8\nd.png -0.3 0.2 0.9\n";
        let mut next = crate::input::xorshift(0x2545_F491_4F6C_DD1Du64);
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
