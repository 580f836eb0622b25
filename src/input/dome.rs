//! Light layouts of RTI domes given as rings of lights: the `rings:` spec of
//! `render-olat --lights`.
//!
//! A spec lists rings as `E×N` (elevation E in degrees above the horizon,
//! N lights), e.g. the 49-light layout of a public synthetic RTI benchmark,
//! `rings:10x18,30x12,50x10,70x8,90x1`, and its 20 held-out lights between
//! the rings, `rings:20x8,40x4,60x4,80x4@half`. Directions follow the
//! project's frame: +z up, azimuth measured from +x towards +y.

use crate::{Error, Result};

/// Most lights a `rings:` spec may hold in all.
pub const MAX_RING_LIGHTS: usize = 10_000;

/// An example spec for error messages.
const EXAMPLE: &str = "rings:10x18,30x12,50x10,70x8,90x1";

/// Unit light directions of a ring spec `rings:E1xN1,E2xN2,...[@half]`.
///
/// Ring k (0-based, in the order written) holds N lights at elevation E
/// degrees (0 < E ≤ 90); its light j sits at azimuth
/// 360°·(j + ½·(k mod 2) + s)/N from +x towards +y, where s = ½ with the
/// suffix `@half` (every ring turned by another half step, for held-out
/// lights between those of a fitting set) and 0 without. A ring at 90° is
/// the zenith and must hold one light; it gives exactly (0, 0, 1). Lights
/// come ring by ring, each ring by rising j.
///
/// Errors ([`Error::Invalid`], naming the spec and what to write): a spec
/// without the `rings:` prefix, no rings, a ring that is not `ExN`, an
/// elevation that is not a number in (0, 90], a count that is not a whole
/// number ≥ 1, a zenith ring with more than one light, the same elevation
/// twice, an unknown `@` suffix, more than [`MAX_RING_LIGHTS`] lights.
pub fn ring_directions(spec: &str) -> Result<Vec<[f64; 3]>> {
    let bad = |what: String| {
        Error::Invalid(format!(
            "ring spec {spec:?}: {what}; write rings:ExN,ExN,... with elevation \
             0 < E ≤ 90 degrees above the horizon and N ≥ 1 lights a ring \
             (90x1 for the zenith), optionally @half, e.g. {EXAMPLE}"
        ))
    };
    let body = spec
        .trim()
        .strip_prefix("rings:")
        .ok_or_else(|| bad("it does not start with rings:".into()))?;
    let (body, half) = match body.split_once('@') {
        None => (body, false),
        Some((b, "half")) => (b, true),
        Some((_, s)) => return Err(bad(format!("unknown suffix @{s} (only @half is known)"))),
    };
    if body.trim().is_empty() {
        return Err(bad("it lists no rings".into()));
    }
    let mut rings: Vec<(f64, usize)> = Vec::new();
    let mut total = 0usize;
    for item in body.split(',') {
        let item = item.trim();
        let (e, n) = item
            .split_once(['x', 'X'])
            .ok_or_else(|| bad(format!("ring {item:?} is not ExN")))?;
        let elevation: f64 = e
            .trim()
            .parse()
            .ok()
            .filter(|v: &f64| v.is_finite())
            .ok_or_else(|| bad(format!("elevation {e:?} of ring {item:?} is not a number")))?;
        if !(elevation > 0.0 && elevation <= 90.0) {
            return Err(bad(format!(
                "elevation {elevation} of ring {item:?} is not in (0, 90]"
            )));
        }
        let count: usize = n.trim().parse().ok().filter(|&c| c >= 1).ok_or_else(|| {
            bad(format!(
                "count {n:?} of ring {item:?} is not a whole number ≥ 1"
            ))
        })?;
        if elevation == 90.0 && count != 1 {
            return Err(bad(format!(
                "ring {item:?} at the zenith must hold one light (90x1)"
            )));
        }
        if rings.iter().any(|&(e, _)| e == elevation) {
            return Err(bad(format!(
                "elevation {elevation} appears in more than one ring"
            )));
        }
        total = total.saturating_add(count);
        if total > MAX_RING_LIGHTS {
            return Err(bad(format!("more than {MAX_RING_LIGHTS} lights in all")));
        }
        rings.push((elevation, count));
    }
    let mut out = Vec::with_capacity(total);
    for (k, &(elevation, count)) in rings.iter().enumerate() {
        if elevation == 90.0 {
            out.push([0.0, 0.0, 1.0]);
            continue;
        }
        let e = elevation.to_radians();
        let shift = 0.5 * (k % 2) as f64 + if half { 0.5 } else { 0.0 };
        for j in 0..count {
            let a = std::f64::consts::TAU * (j as f64 + shift) / count as f64;
            out.push([e.cos() * a.cos(), e.cos() * a.sin(), e.sin()]);
        }
    }
    Ok(out)
}

/// Directions of an RTI-like dome: `n` lights in rings of rising elevation
/// (from 15° to the zenith), roughly evenly spread, staggered between rings.
pub fn dome_directions(n: usize) -> Vec<[f64; 3]> {
    if n == 0 {
        return Vec::new();
    }
    if n == 1 {
        return vec![[0.0, 0.0, 1.0]];
    }
    // About √(n/4) rings (50 lights: 4 rings and the zenith), at least three
    // once there are enough lights, as on real domes.
    let rings = ((n as f64 / 4.0).sqrt().round() as usize).max(if n >= 12 { 3 } else { 1 });
    let (lo, hi) = (15f64.to_radians(), 80f64.to_radians());
    let elevations: Vec<f64> = (0..rings)
        .map(|k| lo + (hi - lo) * k as f64 / (rings.max(2) - 1) as f64)
        .collect();
    // Share lights among rings in proportion to the ring's circumference.
    let weights: Vec<f64> = elevations.iter().map(|e| e.cos()).collect();
    let total: f64 = weights.iter().sum();
    let budget = n - 1; // one light at the zenith
    let mut counts: Vec<usize> = weights
        .iter()
        .map(|w| ((w / total) * budget as f64).floor() as usize)
        .collect();
    let mut left = budget - counts.iter().sum::<usize>();
    let mut k = 0;
    while left > 0 {
        counts[k % rings] += 1;
        left -= 1;
        k += 1;
    }
    let mut out = Vec::with_capacity(n);
    for (k, (&e, &count)) in elevations.iter().zip(&counts).enumerate() {
        for j in 0..count {
            let az = 2.0 * std::f64::consts::PI * (j as f64 + 0.5 * (k % 2) as f64) / count as f64;
            out.push([e.cos() * az.cos(), e.cos() * az.sin(), e.sin()]);
        }
    }
    out.push([0.0, 0.0, 1.0]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Elevation and azimuth (degrees, azimuth in [0, 360)) of a direction.
    fn angles(d: [f64; 3]) -> (f64, f64) {
        let e = d[2].asin().to_degrees();
        let a = d[1].atan2(d[0]).to_degrees().rem_euclid(360.0);
        (e, a)
    }

    /// Whether two azimuths agree modulo 360°.
    fn same_azimuth(a: f64, b: f64) -> bool {
        let d = (a - b).rem_euclid(360.0);
        d.min(360.0 - d) < 1e-9
    }

    #[test]
    fn benchmark_layout_has_its_rings() {
        let d = ring_directions("rings:10x18,30x12,50x10,70x8,90x1").unwrap();
        assert_eq!(d.len(), 49);
        let rings = [(10.0, 18), (30.0, 12), (50.0, 10), (70.0, 8), (90.0, 1)];
        let mut i = 0;
        for (k, &(elevation, n)) in rings.iter().enumerate() {
            for j in 0..n {
                let v = d[i];
                let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                assert!((len - 1.0).abs() < 1e-12, "light {i}: length {len}");
                let (e, a) = angles(v);
                assert!((e - elevation).abs() < 1e-9, "light {i}: elevation {e}");
                if elevation < 90.0 {
                    let want = 360.0 * (j as f64 + 0.5 * (k % 2) as f64) / n as f64;
                    assert!(same_azimuth(a, want), "light {i}: azimuth {a}, want {want}");
                }
                i += 1;
            }
        }
        assert_eq!(d[48], [0.0, 0.0, 1.0]);
        // Ring 0 starts on +x, ring 1 half a step (15°) past it.
        assert!((d[0][1]).abs() < 1e-15 && d[0][0] > 0.0);
        assert!(same_azimuth(angles(d[18]).1, 15.0));
    }

    #[test]
    fn held_out_layout_is_offset_half_a_step() {
        let plain = ring_directions("rings:20x8,40x4,60x4,80x4").unwrap();
        let held = ring_directions("rings:20x8,40x4,60x4,80x4@half").unwrap();
        assert_eq!((plain.len(), held.len()), (20, 20));
        let rings = [(20.0, 8), (40.0, 4), (60.0, 4), (80.0, 4)];
        let mut i = 0;
        for (k, &(elevation, n)) in rings.iter().enumerate() {
            let step = 360.0 / n as f64;
            for j in 0..n {
                let (e, a) = angles(held[i]);
                let (_, a0) = angles(plain[i]);
                assert!((e - elevation).abs() < 1e-9, "light {i}: elevation {e}");
                let want = step * (j as f64 + 0.5 * (k % 2) as f64 + 0.5);
                assert!(same_azimuth(a, want), "light {i}: azimuth {a}, want {want}");
                assert!(same_azimuth(a, a0 + 0.5 * step), "light {i}: {a} vs {a0}");
                i += 1;
            }
        }
        // The first held-out light sits between lights 0 and 1 of 20x8.
        assert!(same_azimuth(angles(held[0]).1, 22.5));
        // No held-out light coincides with a light of the fitting set.
        let fit = ring_directions("rings:10x18,30x12,50x10,70x8,90x1").unwrap();
        for h in &held {
            for f in &fit {
                let dot = h[0] * f[0] + h[1] * f[1] + h[2] * f[2];
                assert!(dot < 0.999, "{h:?} on {f:?}");
            }
        }
    }

    #[test]
    fn spaces_and_capital_x_are_accepted() {
        let d = ring_directions(" rings: 45X3 , 90x1 ").unwrap();
        assert_eq!(d.len(), 4);
        assert!((angles(d[1]).1 - 120.0).abs() < 1e-9);
        let z = ring_directions("rings:90x1@half").unwrap();
        assert_eq!(z, vec![[0.0, 0.0, 1.0]]);
    }

    #[test]
    fn bad_specs_name_the_spec_and_say_what_to_write() {
        for (spec, needle) in [
            ("rings:", "no rings"),
            ("rings:10", "\"10\" is not ExN"),
            ("rings:0x5", "elevation 0"),
            ("rings:-10x5", "elevation -10"),
            ("rings:95x3", "elevation 95"),
            ("rings:90x2", "zenith"),
            ("rings:10x0", "count \"0\""),
            ("rings:10x-1", "count \"-1\""),
            ("rings:10x2.5", "count \"2.5\""),
            ("rings:nanx3", "elevation \"nan\""),
            ("rings:infx3", "elevation \"inf\""),
            ("rings:10x3,", "\"\" is not ExN"),
            ("rings:10x3,10x4", "more than one ring"),
            ("rings:10x3@quarter", "@quarter"),
            ("rings:10x5000,20x5001", "more than 10000"),
            ("rings:10x99999999999999999999999", "count"),
            ("dome:10x3", "rings:"),
        ] {
            let e = ring_directions(spec).unwrap_err().to_string();
            assert!(e.contains(&format!("{spec:?}")), "{spec}: {e}");
            assert!(e.contains(needle), "{spec}: {e}");
            assert!(e.contains("e.g. rings:10x18"), "{spec}: {e}");
        }
        assert_eq!(ring_directions("rings:10x10000").unwrap().len(), 10_000);
    }
}
