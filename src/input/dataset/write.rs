//! Writing a dataset: its images, then the light file naming them
//! ([`write_dataset`]).

use super::*;

/// The light file's name in a dataset [`write_dataset`] writes.
pub const LIGHT_FILE: &str = "lights.lp";

/// How [`write_dataset`] names and encodes a dataset's images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageFiles<'a> {
    /// The start of each image's name, before its light's number (e.g.
    /// `olat_` for `olat_000.exr`).
    pub prefix: &'a str,
    /// The extension, which picks the format (e.g. `exr`, `png`, `jpg`).
    pub ext: &'a str,
    /// JPEG quality, 1 to 100 (the other formats ignore it).
    pub jpeg_quality: u8,
}

/// Writes an OLAT dataset into the existing folder `dir`: for each light,
/// the image `image_for_light(direction)` as `{prefix}{i}.{ext}` (`i` the
/// light's index, zero-padded to at least three digits), then the light
/// file [`LIGHT_FILE`] naming them, written last so that an interrupted run
/// leaves no dataset that looks whole. Every file is written atomically;
/// 8/16-bit formats are written sRGB-encoded with exposure 0 and clipping
/// (`WriteOptions::default()`). `progress` advances once per image written
/// (the caller begins and ends the stage). Returns the light file's path.
///
/// Errors: as [`imageio::write_rgb_with_quality`] (an unknown extension, a
/// JPEG quality outside 1–100, I/O).
pub fn write_dataset(
    dir: &Path,
    lights: &[[f64; 3]],
    files: &ImageFiles,
    mut image_for_light: impl FnMut([f64; 3]) -> RgbImage,
    progress: &dyn Progress,
) -> Result<PathBuf> {
    let digits = lights.len().to_string().len().max(3);
    let names: Vec<String> = (0..lights.len())
        .map(|i| format!("{}{i:0digits$}.{}", files.prefix, files.ext))
        .collect();
    for (name, &d) in names.iter().zip(lights) {
        imageio::write_rgb_with_quality(
            &dir.join(name),
            &image_for_light(d),
            &imageio::WriteOptions::default(),
            files.jpeg_quality,
        )?;
        progress.advance(1);
    }
    let lp_path = dir.join(LIGHT_FILE);
    let text = lp::format_lp(names.iter().map(String::as_str).zip(lights.iter().copied()));
    crate::atomic::write_bytes_atomic(&lp_path, text.as_bytes())?;
    Ok(lp_path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::progress::Silent;

    #[test]
    fn written_datasets_open_with_their_lights() {
        let dir = tempfile::tempdir().unwrap();
        let lights = [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, -0.6, 0.8]];
        let files = ImageFiles {
            prefix: "olat_",
            ext: "png",
            jpeg_quality: 90,
        };
        let lp_path = write_dataset(
            dir.path(),
            &lights,
            &files,
            |d| RgbImage {
                width: 2,
                height: 1,
                pixels: vec![d[0] as f32, d[1] as f32, d[2] as f32, 0.0, 0.5, 1.0],
            },
            &Silent,
        )
        .unwrap();
        assert_eq!(lp_path, dir.path().join(LIGHT_FILE));
        assert!(dir.path().join("olat_002.png").is_file());
        let ds = Dataset::open(dir.path(), OpenOptions::default()).unwrap();
        assert_eq!((ds.len(), ds.width, ds.height), (3, 2, 1));
        for (l, d) in ds.lights.iter().zip(&lights) {
            assert!(crate::model::grid::angle_between(l.direction, *d) < 1e-6);
        }
        let bad = ImageFiles {
            ext: "bmp",
            ..files
        };
        let e = write_dataset(dir.path(), &lights, &bad, |_| RgbImage::new(1, 1), &Silent);
        assert!(e.unwrap_err().to_string().contains(".bmp"));
    }
}
