//! SVG plots of an evaluation: lines with markers (plotters), and the
//! report's three plots of PSNR against components, bytes per pixel and
//! held-out lights.

use crate::eval::experiment::{Results, Row};
use crate::{Error, Result};
use std::path::Path;

/// One line of a plot.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// (x, y) points, drawn in order.
    pub points: Vec<(f64, f64)>,
}

/// Draws `series` as lines with markers into an SVG file (atomic write).
pub fn plot_svg(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    log_x: bool,
) -> Result<()> {
    use plotters::prelude::*;
    let pts: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|p| p.0.is_finite() && p.1.is_finite())
        .collect();
    if pts.is_empty() {
        return Err(Error::Invalid(format!(
            "nothing to plot in {}",
            path.display()
        )));
    }
    let (mut x0, mut x1, mut y0, mut y1) = pts.iter().fold(
        (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ),
        |(a, b, c, d), p| (a.min(p.0), b.max(p.0), c.min(p.1), d.max(p.1)),
    );
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.08).max(0.5);
    y0 -= pad;
    y1 += pad;
    if log_x {
        x0 = x0.max(1e-3);
    }
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (720, 460)).into_drawing_area();
        let err =
            |e: &dyn std::fmt::Display| Error::Invalid(format!("plot {}: {e}", path.display()));
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let colors = [
            RGBColor(31, 119, 180),
            RGBColor(214, 39, 40),
            RGBColor(44, 160, 44),
            RGBColor(148, 103, 189),
            RGBColor(255, 127, 14),
            RGBColor(140, 86, 75),
            RGBColor(23, 190, 207),
        ];
        macro_rules! draw {
            ($chart:expr) => {{
                let mut chart = $chart;
                chart
                    .configure_mesh()
                    .x_desc(x_label)
                    .y_desc(y_label)
                    .draw()
                    .map_err(|e| err(&e))?;
                for (i, s) in series.iter().enumerate() {
                    let c = colors[i % colors.len()];
                    let p: Vec<(f64, f64)> = s
                        .points
                        .iter()
                        .copied()
                        .filter(|p| p.1.is_finite())
                        .collect();
                    chart
                        .draw_series(LineSeries::new(p.clone(), c.stroke_width(2)))
                        .map_err(|e| err(&e))?
                        .label(s.name.clone())
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                        });
                    chart
                        .draw_series(p.iter().map(|&q| Circle::new(q, 3, c.filled())))
                        .map_err(|e| err(&e))?;
                }
                chart
                    .configure_series_labels()
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .position(SeriesLabelPosition::LowerRight)
                    .draw()
                    .map_err(|e| err(&e))?;
            }};
        }
        let mut builder = ChartBuilder::on(&root);
        builder
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(56);
        if log_x {
            draw!(
                builder
                    .build_cartesian_2d((x0 * 0.8..x1 * 1.25).log_scale(), y0..y1)
                    .map_err(|e| err(&e))?
            );
        } else {
            draw!(
                builder
                    .build_cartesian_2d(x0..x1, y0..y1)
                    .map_err(|e| err(&e))?
            );
        }
        root.present().map_err(|e| err(&e))?;
    }
    crate::atomic::write_bytes_atomic(path, svg.as_bytes())
}

/// The plots of an evaluation into the folder `dir`: psnr_vs_components.svg
/// and psnr_vs_bytes.svg (PSNR eq. 17, mean over the lightings) and, when
/// lights were held out, holdout_psnr.svg; a line a variant.
pub fn write_plots(results: &Results, dir: &Path) -> Result<()> {
    // Lightings whose PSNR JSON cannot hold (infinite) count as 0 dB, as
    // the plots were always drawn from results.json.
    let mean_psnr = |r: &Row| -> f64 {
        r.lightings
            .iter()
            .map(|e| e.score.psnr_eq17)
            .filter(|x| x.is_finite())
            .sum::<f64>()
            / r.lightings.len().max(1) as f64
    };
    let components = |r: &Row| r.components as f64;
    let bytes = |r: &Row| {
        if r.bytes_per_pixel.is_finite() {
            r.bytes_per_pixel
        } else {
            0.0
        }
    };
    let held_out = |r: &Row| crate::eval::report::holdout_psnr(r).unwrap_or(f64::NAN);
    type Of<'a> = &'a dyn Fn(&Row) -> f64;
    let mut plots: Vec<(&str, &str, &str, Of, Of)> = vec![
        (
            "psnr_vs_components.svg",
            "PSNR (eq. 17, mean over the lightings) against components",
            "components P (per colour channel)",
            &components,
            &mean_psnr,
        ),
        (
            "psnr_vs_bytes.svg",
            "PSNR (eq. 17, mean over the lightings) against stored bytes per pixel",
            "bytes per pixel",
            &bytes,
            &mean_psnr,
        ),
    ];
    if results.lights_held_out > 0 {
        plots.push((
            "holdout_psnr.svg",
            "Leave-lights-out PSNR (eq. 17) against stored bytes per pixel",
            "bytes per pixel",
            &bytes,
            &held_out,
        ));
    }
    for (file, title, x_label, x, y) in plots {
        let series: Vec<Series> = results
            .variants
            .iter()
            .map(|&v| Series {
                name: v.name(),
                points: results
                    .rows
                    .iter()
                    .filter(|r| r.variant.name() == v.name())
                    .map(|r| (x(r), y(r)))
                    .collect(),
            })
            .collect();
        plot_svg(&dir.join(file), title, x_label, "PSNR [dB]", &series, true)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_are_svg() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("p.svg");
        let s = vec![
            Series {
                name: "a".into(),
                points: vec![(1.0, 20.0), (5.0, 30.0), (25.0, 35.0)],
            },
            Series {
                name: "b".into(),
                points: vec![(6.0, 28.0)],
            },
        ];
        plot_svg(&p, "PSNR", "P", "dB", &s, true).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.starts_with("<svg") && text.contains("PSNR"));
    }
}
