//! `eigenlight sky`: the procedural sky alone, as a lat-long map; and the
//! text of dates and clock times (`--date`, `--time`, `--time-end`) that
//! place the sun of `--sky` here and in `eigenlight relight`.

use super::relight::{DisplayArgs, LightArgs};
use anyhow::{Result, anyhow, bail};
use eigenlight::error::escaped;
use eigenlight::input::imageio::{self, Encoding};
use eigenlight::synthesis::light::sky::Sky;
use eigenlight::synthesis::light::sun;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct SkyArgs {
    /// Output lat-long image (.exr, .hdr, .pfm; .png with exposure).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Image size (2:1).
    #[arg(long, default_value = "1024x512", value_parser = super::parse_size)]
    pub size: (usize, usize),
    #[command(flatten)]
    pub light: LightArgs,
    #[command(flatten)]
    pub display: DisplayArgs,
    /// Memory the map may take, in MiB: `--size` is checked against it
    /// before any work (some 32 bytes a texel). Default: this machine's
    /// memory.
    #[arg(long, value_name = "MIB")]
    pub memory: Option<usize>,
}

/// About the most memory `sky` takes a texel, bytes: the map in f32 RGB, a
/// copy when it is turned, the writer's buffer (measured at 4096×2048: 15
/// bytes a texel to write an EXR, 24 turned and written as PNG).
const SKY_BYTES_PER_TEXEL: u64 = 32;

/// `eigenlight sky`: the procedural sky as a lat-long map.
pub fn run(mut args: SkyArgs, quiet: bool) -> Result<()> {
    let l = &args.light;
    let unused = [
        (l.env.is_some(), "--env"),
        (l.env_format != "auto", "--env-format"),
        (l.env_scale != 1.0, "--env-scale"),
        (!l.light.is_empty(), "--light"),
        (l.light_color != [1.0; 3], "--light-color"),
        (l.light_radius != 0.0, "--light-radius"),
    ];
    let named: Vec<&str> = unused.iter().filter(|u| u.0).map(|u| u.1).collect();
    if !named.is_empty() {
        bail!(
            "`eigenlight sky` writes the procedural sky alone and does not use {}; \
             to light a model with them use `eigenlight relight`",
            named.join(", ")
        );
    }
    super::check_output_file(&args.output)?;
    super::render_olat::check_size_memory(
        args.size,
        SKY_BYTES_PER_TEXEL,
        (args.memory, true),
        "make the sky map",
    )?;
    args.light.sky = true;
    let params = args.light.sky_recipe()?.expect("sky is on").params(0, 1)?;
    let (w, h) = args.size;
    let mut img = Sky::new(params).latlong(w, h);
    if args.light.env_rotate != 0.0 {
        // Turning by α moves azimuth φ to φ + α: shift the columns.
        let shift = ((args.light.env_rotate / 360.0 * w as f64).round() as isize)
            .rem_euclid(w as isize) as usize;
        let src = img.pixels.clone();
        for row in 0..h {
            for col in 0..w {
                let (a, b) = ((row * w + col) * 3, (row * w + (col + shift) % w) * 3);
                img.pixels[b..b + 3].copy_from_slice(&src[a..a + 3]);
            }
        }
    }
    let opts = args
        .display
        .write_options(&img, Encoding::Srgb, args.light.default_exposure())?;
    imageio::write_rgb(&args.output, &img, &opts)?;
    if !quiet {
        eprintln!(
            "wrote {} ({w}×{h} lat-long, sun at {:.1}° elevation, {:.1}° azimuth, turbidity {})",
            escaped(&args.output),
            params.sun_elevation_deg,
            params.sun_azimuth_deg,
            params.turbidity
        );
    }
    Ok(())
}

/// Parses a decimal field of ASCII digits only.
fn digits<T: std::str::FromStr>(s: &str) -> Option<T> {
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse().ok()
}

/// Parses a date "YYYY-MM-DD" (surrounding white space ignored) into
/// `(year, month, day)`, checking the calendar (month 1–12, the month's
/// days, Gregorian leap years) and the years accepted by
/// [`sun::solar_position`]. Errors quote the text.
pub fn parse_date(s: &str) -> Result<(i32, u32, u32)> {
    let text = s.trim();
    let bad = |why: &str| anyhow!("invalid date \"{s}\": {why}");
    let parts: Vec<&str> = text.split('-').collect();
    let [ys, ms, ds] = parts.as_slice() else {
        return Err(bad("expected YYYY-MM-DD"));
    };
    if ys.len() != 4 || ms.len() != 2 || ds.len() != 2 {
        return Err(bad("expected YYYY-MM-DD"));
    }
    let (Some(year), Some(month), Some(day)) =
        (digits::<i32>(ys), digits::<u32>(ms), digits::<u32>(ds))
    else {
        return Err(bad("expected YYYY-MM-DD with digits only"));
    };
    sun::check_date(year, month, day).map_err(|e| bad(&e.to_string()))?;
    Ok((year, month, day))
}

/// Parses a clock time "HH:MM" or "HH:MM:SS" (seconds may carry a decimal
/// fraction, e.g. "12:07:30.5"; surrounding white space ignored) into
/// fractional hours. Hours 0–23 (and "24:00" for the end of the day),
/// minutes 0–59, seconds in [0, 60). Errors quote the text.
pub fn parse_time(s: &str) -> Result<f64> {
    let text = s.trim();
    let bad = |why: &str| anyhow!("invalid time \"{s}\": {why}");
    let parts: Vec<&str> = text.split(':').collect();
    if !(2..=3).contains(&parts.len()) {
        return Err(bad("expected HH:MM or HH:MM:SS"));
    }
    let field = |p: &str, name: &str| -> Result<u32> {
        if p.is_empty() || p.len() > 2 {
            return Err(bad(&format!("{name} \"{p}\" must have one or two digits")));
        }
        digits(p).ok_or_else(|| bad(&format!("{name} \"{p}\" is not a number")))
    };
    let hours = field(parts[0], "hours")?;
    let minutes = field(parts[1], "minutes")?;
    let seconds = match parts.get(2) {
        None => 0.0,
        Some(p) => {
            let (int, frac) = p.split_once('.').unwrap_or((p, ""));
            let ok = int.len() == 2
                && int.bytes().all(|b| b.is_ascii_digit())
                && frac.bytes().all(|b| b.is_ascii_digit())
                && !(p.contains('.') && frac.is_empty());
            if !ok {
                return Err(bad(&format!("seconds \"{p}\" must be SS or SS.fff")));
            }
            let v: f64 = p
                .parse()
                .map_err(|_| bad(&format!("seconds \"{p}\" is not a number")))?;
            if v >= 60.0 {
                return Err(bad(&format!("seconds {p} is not below 60")));
            }
            v
        }
    };
    if minutes > 59 {
        return Err(bad(&format!("minutes {minutes} is not in 0..=59")));
    }
    if hours > 24 || (hours == 24 && (minutes > 0 || seconds > 0.0)) {
        return Err(bad(&format!(
            "hours {hours} is not in 0..=23 (24:00 is allowed for the end of the day)"
        )));
    }
    Ok(f64::from(hours) + f64::from(minutes) / 60.0 + seconds / 3600.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every text of `bad` is refused by `parse`, with the text quoted.
    fn refused<T: std::fmt::Debug>(parse: impl Fn(&str) -> Result<T>, bad: &[&str]) {
        for bad in bad {
            let e = parse(bad).unwrap_err().to_string();
            assert!(e.contains(&format!("\"{bad}\"")), "{bad}: {e}");
        }
    }

    #[test]
    fn parse_date_accepts_and_names_bad_text() {
        assert_eq!(parse_date("2026-06-21").unwrap(), (2026, 6, 21));
        assert_eq!(parse_date(" 2024-02-29\n").unwrap(), (2024, 2, 29));
        refused(
            parse_date,
            &[
                "2026-13-40",
                "2026-02-30",
                "2026-6-21",
                "21.06.2026",
                "2026-06",
                "2026-0a-01",
                "",
                "+026-01-01",
            ],
        );
        let e = parse_date("2026-13-40").unwrap_err().to_string();
        assert!(e.contains("month 13"), "{e}");
    }

    #[test]
    fn parse_time_accepts_and_names_bad_text() {
        assert_eq!(parse_time("13:20").unwrap(), 13.0 + 20.0 / 60.0);
        assert_eq!(parse_time("00:00").unwrap(), 0.0);
        assert_eq!(parse_time("24:00").unwrap(), 24.0);
        assert!((parse_time("12:07:30").unwrap() - (12.0 + 7.5 / 60.0)).abs() < 1e-12);
        assert!(
            (parse_time("6:05:00.5").unwrap() - (6.0 + 5.0 / 60.0 + 0.5 / 3600.0)).abs() < 1e-12
        );
        refused(
            parse_time,
            &[
                "25:00",
                "12:60",
                "12:00:60",
                "24:01",
                "12",
                "12:00:00:00",
                "ab:cd",
                "12:-1",
                "12:5:3",
                "",
                "12:00:07.",
            ],
        );
        let e = parse_time("25:00").unwrap_err().to_string();
        assert!(e.contains("hours 25"), "{e}");
    }
}
