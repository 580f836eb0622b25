//! A procedural clear sky with a sun disc, after Preetham, Shirley and Smits,
//! "A Practical Analytic Model for Daylight" (SIGGRAPH 1999). The sun's
//! place for a date, a time and a place on Earth is
//! [`super::sun::solar_position`].
//!
//! # Frame
//!
//! The project's frame (see `docs/design.md`): right-handed, +z the zenith, +x
//! east, +y north. A compass azimuth A (0° north, 90° east, clockwise seen
//! from above) is the frame angle φ = 90° − A, measured from +x towards +y;
//! a direction with polar angle θ from +z is (sinθ cosφ, sinθ sinφ, cosθ).
//!
//! # Units
//!
//! Radiance is linear Rec.709/sRGB RGB (D65 white) in kcd/m² per channel,
//! Preetham's luminance unit: the luminance Y = 0.2126 R + 0.7152 G +
//! 0.0722 B of a returned triple is the model's luminance in kcd/m². The
//! sun's irradiance is that radiance times the disc's solid angle (kcd·sr/m²
//! = klux).
//!
//! # Low and set sun
//!
//! The Preetham fit is unreliable for a sun within ~2° of the horizon and
//! undefined below it. The zenith values and the normalisation use a solar
//! zenith angle clamped to at most [`MAX_MODEL_SUN_ZENITH_DEG`] (88°), while
//! the angle γ to the sun uses the true sun direction (so the twilight glow
//! stays centred on the sun's azimuth). Below a sun elevation of 2° the sky
//! luminance is faded smoothly (C¹, exponential in the elevation): ×0.35 at
//! 0°, ×7·10⁻⁴ at −6° (end of civil twilight) and ×1.1·10⁻⁵ at −10°. The sun disc itself
//! contributes only while its centre is above the horizon.

use crate::image::RgbImage;
use crate::{Error, Result};
use rayon::prelude::*;
use std::f64::consts::PI;

/// Default atmospheric turbidity (a clear day).
pub const DEFAULT_TURBIDITY: f64 = 3.0;
/// Smallest accepted turbidity (a very clear, dry atmosphere).
pub const MIN_TURBIDITY: f64 = 1.7;
/// Largest accepted turbidity (hazy).
pub const MAX_TURBIDITY: f64 = 10.0;
/// Lowest accepted sun elevation in degrees (the sun is set below 0°).
pub const MIN_SUN_ELEVATION_DEG: f64 = -10.0;
/// Largest solar zenith angle (degrees) fed to the Preetham fit; lower suns
/// are modelled as standing at this angle, with the luminance faded.
pub const MAX_MODEL_SUN_ZENITH_DEG: f64 = 88.0;
/// Angular radius of the sun disc in degrees.
pub const SUN_ANGULAR_RADIUS_DEG: f64 = 0.2667;
/// Luminance of the sun disc (kcd/m²) for a sun at the zenith and turbidity
/// 2; other suns scale by the atmospheric transmittance.
pub const SUN_ZENITH_LUMINANCE_T2: f64 = 1.6e6;

/// Elevation (degrees) below which the sky luminance is faded.
const FADE_START_DEG: f64 = 2.0;
/// Fade rate: decades of luminance per degree, once fully engaged.
const FADE_DECADES_PER_DEG: f64 = 0.45;
/// Width (degrees) of the quadratic onset of the fade (keeps it C¹).
const FADE_ONSET_DEG: f64 = 2.0;
/// Lower clamp of cos θ in the Perez gradation term (horizon blow-up).
const MIN_COS_THETA: f64 = 0.01;
/// Wavelengths (µm) standing for the R, G and B channels of the sun.
const SUN_WAVELENGTHS_UM: [f64; 3] = [0.680, 0.550, 0.440];
/// Ångström exponent of the aerosol extinction (Preetham's appendix).
const ANGSTROM_ALPHA: f64 = 1.3;

/// Sun position and atmosphere.
///
/// Build with [`SkyParams::new`], which validates the values; a value
/// constructed directly with out-of-range fields is clamped by [`Sky::new`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SkyParams {
    /// Sun elevation above the horizon in degrees, in [−10, 90]. Below 0 the
    /// sun is set: no sun disc and a dim, fading sky.
    pub sun_elevation_deg: f64,
    /// Sun compass azimuth in degrees: 0 north, 90 east, clockwise seen from
    /// above (frame angle φ = 90° − azimuth from +x towards +y).
    pub sun_azimuth_deg: f64,
    /// Atmospheric turbidity, in [1.7, 10]; 2 very clear, 3 clear (the
    /// default), 6 light haze, 10 hazy.
    pub turbidity: f64,
}

impl Default for SkyParams {
    /// A sun 45° high in the south, turbidity 3.
    fn default() -> Self {
        SkyParams {
            sun_elevation_deg: 45.0,
            sun_azimuth_deg: 180.0,
            turbidity: DEFAULT_TURBIDITY,
        }
    }
}

impl SkyParams {
    /// Validated parameters: `elevation_deg` in [−10, 90] degrees,
    /// `azimuth_deg` any finite compass angle in degrees (wrapped into
    /// [0, 360)), `turbidity` in [1.7, 10]. Errors name the value and the
    /// valid range.
    pub fn new(elevation_deg: f64, azimuth_deg: f64, turbidity: f64) -> Result<Self> {
        if !(elevation_deg.is_finite() && (MIN_SUN_ELEVATION_DEG..=90.0).contains(&elevation_deg)) {
            return Err(Error::Invalid(format!(
                "sun elevation {elevation_deg}° is outside the valid range \
                 [{MIN_SUN_ELEVATION_DEG}, 90] degrees"
            )));
        }
        if !azimuth_deg.is_finite() {
            return Err(Error::Invalid(format!(
                "sun azimuth {azimuth_deg}° is not a finite angle (use compass degrees, \
                 0 = north, 90 = east)"
            )));
        }
        if !(turbidity.is_finite() && (MIN_TURBIDITY..=MAX_TURBIDITY).contains(&turbidity)) {
            return Err(Error::Invalid(format!(
                "turbidity {turbidity} is outside the valid range \
                 [{MIN_TURBIDITY}, {MAX_TURBIDITY}] (2 very clear, 3 clear, 10 hazy)"
            )));
        }
        Ok(SkyParams {
            sun_elevation_deg: elevation_deg,
            sun_azimuth_deg: azimuth_deg.rem_euclid(360.0),
            turbidity,
        })
    }

    /// Unit vector from the scene towards the sun's centre, in the frame
    /// (+x east, +y north, +z zenith).
    pub fn sun_direction(&self) -> [f64; 3] {
        direction_from(self.sun_elevation_deg, self.sun_azimuth_deg)
    }
}

/// The built-in skies of `demo`, `eval` (`sky:NAME`) and the web viewer:
/// name, sun elevation and compass azimuth in degrees; turbidity
/// [`DEFAULT_TURBIDITY`].
pub const BUILT_IN_SKIES: [(&str, f64, f64); 3] = [
    ("morning", 12.0, 100.0),
    ("noon", 62.0, 180.0),
    ("sunset", 3.0, 265.0),
];

/// [`BUILT_IN_SKIES`] as parameters, in their order.
pub fn built_in_skies() -> impl Iterator<Item = (&'static str, SkyParams)> {
    BUILT_IN_SKIES
        .into_iter()
        .map(|(name, elevation, azimuth)| {
            (
                name,
                SkyParams {
                    sun_elevation_deg: elevation,
                    sun_azimuth_deg: azimuth,
                    turbidity: DEFAULT_TURBIDITY,
                },
            )
        })
}

impl SkyParams {
    /// The built-in sky `name` of [`BUILT_IN_SKIES`]; None for another name.
    pub fn built_in(name: &str) -> Option<SkyParams> {
        built_in_skies().find(|s| s.0 == name).map(|s| s.1)
    }
}

/// Unit direction for an elevation and a compass azimuth, both in degrees.
fn direction_from(elevation_deg: f64, azimuth_deg: f64) -> [f64; 3] {
    let el = elevation_deg.to_radians();
    let phi = (90.0 - azimuth_deg).to_radians();
    [el.cos() * phi.cos(), el.cos() * phi.sin(), el.sin()]
}

/// Five Perez coefficients A..E.
type Perez = [f64; 5];

/// A precomputed Preetham sky: Perez coefficients, zenith values and the
/// sun's colour for one [`SkyParams`].
#[derive(Debug, Clone)]
pub struct Sky {
    params: SkyParams,
    /// True sun direction (unit).
    sun_dir: [f64; 3],
    /// Perez coefficients for Y, x and y.
    perez: [Perez; 3],
    /// Zenith luminance (kcd/m², unfaded) and chromaticities x, y.
    zenith: [f64; 3],
    /// F(0, θs) for Y, x and y (normalisation), θs the clamped sun zenith.
    norm: [f64; 3],
    /// Luminance fade factor for a low or set sun (1 above 2°).
    fade: f64,
    /// Sun irradiance at normal incidence, RGB (kcd·sr/m²); zero when set.
    sun_irradiance: [f64; 3],
}

impl Sky {
    /// Precomputes the sky for `params`. Out-of-range fields (possible only
    /// when `SkyParams` is built directly) are clamped to the ranges of
    /// [`SkyParams::new`]; non-finite ones take the [`SkyParams::default`]
    /// values.
    pub fn new(params: SkyParams) -> Sky {
        let def = SkyParams::default();
        let sane = |v: f64, lo: f64, hi: f64, fallback: f64| {
            if v.is_finite() {
                v.clamp(lo, hi)
            } else {
                fallback
            }
        };
        let params = SkyParams {
            sun_elevation_deg: sane(
                params.sun_elevation_deg,
                MIN_SUN_ELEVATION_DEG,
                90.0,
                def.sun_elevation_deg,
            ),
            sun_azimuth_deg: if params.sun_azimuth_deg.is_finite() {
                params.sun_azimuth_deg.rem_euclid(360.0)
            } else {
                def.sun_azimuth_deg
            },
            turbidity: sane(
                params.turbidity,
                MIN_TURBIDITY,
                MAX_TURBIDITY,
                def.turbidity,
            ),
        };
        let t = params.turbidity;
        let elev = params.sun_elevation_deg;
        let theta_s = (90.0 - elev).min(MAX_MODEL_SUN_ZENITH_DEG).to_radians();

        let perez = perez_coefficients(t);
        let zenith = [
            zenith_luminance(t, theta_s),
            zenith_chromaticity(t, theta_s, &ZENITH_X),
            zenith_chromaticity(t, theta_s, &ZENITH_Y),
        ];
        let norm = [0, 1, 2].map(|i| perez_f(&perez[i], 1.0, theta_s, theta_s.cos()));

        Sky {
            params,
            sun_dir: params.sun_direction(),
            perez,
            zenith,
            norm,
            fade: luminance_fade(elev),
            sun_irradiance: sun_irradiance(elev, t),
        }
    }

    /// The (sanitised) parameters this sky was built from.
    pub fn params(&self) -> SkyParams {
        self.params
    }

    /// Sky radiance (no sun disc) for a unit direction `d` in the frame
    /// (+x east, +y north, +z zenith): linear Rec.709 RGB in kcd/m² per
    /// channel, so that the luminance Y of the returned RGB equals the
    /// model's luminance (exactly, unless a negative channel of an
    /// out-of-gamut colour was clamped to 0). Below the horizon (z ≤ 0) the
    /// result is 0: below-horizon radiance does not light the scene. A
    /// non-unit `d` is normalised; a zero or non-finite one gives 0.
    pub fn radiance(&self, d: [f64; 3]) -> [f32; 3] {
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if !(n.is_finite() && n > 0.0) {
            return [0.0; 3];
        }
        let d = [d[0] / n, d[1] / n, d[2] / n];
        if d[2] <= 0.0 {
            return [0.0; 3];
        }
        let cos_gamma = (d[0] * self.sun_dir[0] + d[1] * self.sun_dir[1] + d[2] * self.sun_dir[2])
            .clamp(-1.0, 1.0);
        let gamma = cos_gamma.acos();
        let rel = |i: usize| perez_f(&self.perez[i], d[2], gamma, cos_gamma) / self.norm[i];
        let lum = self.zenith[0] * rel(0) * self.fade;
        let x = self.zenith[1] * rel(1);
        let y = self.zenith[2] * rel(2);
        let rgb = xyy_to_rgb(x, y, lum);
        rgb.map(|c| {
            if c.is_finite() {
                c.max(0.0) as f32
            } else {
                0.0
            }
        })
    }

    /// The sun: its unit direction and its irradiance at normal incidence,
    /// RGB in kcd·sr/m² (klux in luminance): the disc's radiance times its
    /// solid angle (angular radius [`SUN_ANGULAR_RADIUS_DEG`]).
    ///
    /// The disc radiance is extraterrestrial white (equal RGB, D65) times a
    /// per-channel transmittance exp(−m·(τ_R + τ_A)) at 680/550/440 nm, with
    /// Rayleigh depth τ_R = 0.008735 λ^−4.08 and Ångström aerosol depth
    /// τ_A = β λ^−1.3, β = 0.04608 T − 0.04586 (Preetham's appendix), and the
    /// Kasten–Young air mass m. The absolute level is set so that the zenith
    /// sun at T = 2 has luminance [`SUN_ZENITH_LUMINANCE_T2`] (≈ 109 klux of
    /// irradiance). Zero when the sun's centre is on or below the horizon.
    pub fn sun(&self) -> ([f64; 3], [f32; 3]) {
        (self.sun_dir, self.sun_irradiance.map(|c| c as f32))
    }

    /// Lat-long picture of sky + sun, `width` × `height`, in the `docs/design.md`
    /// convention: row v (0 at the top) is the polar angle
    /// θ = π(v + ½)/height from +z, column u the azimuth
    /// φ = 2π(u + ½)/width from +x towards +y. Each texel holds the sky
    /// radiance at its centre direction. The sun is drawn energy-conserving:
    /// its whole irradiance goes into the texel holding its centre (radiance
    /// = irradiance / that texel's solid angle (2π/width)·(cos θ_top −
    /// cos θ_bottom)), added to the sky there. Rows whose centres lie on or
    /// below the horizon are 0 (apart from the sun's texel, should a sun just
    /// above the horizon fall into an odd-height map's middle row). An empty
    /// size gives an empty picture.
    pub fn latlong(&self, width: usize, height: usize) -> RgbImage {
        let mut img = RgbImage::new(width, height);
        if width == 0 || height == 0 {
            return img;
        }
        let (w, h) = (width as f64, height as f64);
        img.pixels
            .par_chunks_mut(width * 3)
            .enumerate()
            .for_each(|(v, row)| {
                let theta = PI * (v as f64 + 0.5) / h;
                let (st, ct) = theta.sin_cos();
                if ct <= 0.0 {
                    return;
                }
                for (u, px) in row.chunks_exact_mut(3).enumerate() {
                    let phi = 2.0 * PI * (u as f64 + 0.5) / w;
                    let (sp, cp) = phi.sin_cos();
                    px.copy_from_slice(&self.radiance([st * cp, st * sp, ct]));
                }
            });
        let (dir, e) = self.sun();
        if e.iter().any(|&c| c > 0.0) {
            let theta = dir[2].clamp(-1.0, 1.0).acos();
            let phi = dir[1].atan2(dir[0]).rem_euclid(2.0 * PI);
            let v = ((theta / PI * h).floor() as usize).min(height - 1);
            let u = ((phi / (2.0 * PI) * w).floor() as usize).min(width - 1);
            let omega = latlong_texel_solid_angle(v, width, height);
            let i = (v * width + u) * 3;
            for (px, &ec) in img.pixels[i..i + 3].iter_mut().zip(&e) {
                *px += (f64::from(ec) / omega) as f32;
            }
        }
        img
    }
}

/// Exact solid angle (sr) of a texel in row `v` of a `width` × `height`
/// lat-long map: (2π/width)·(cos θ_top − cos θ_bottom).
fn latlong_texel_solid_angle(v: usize, width: usize, height: usize) -> f64 {
    let t0 = PI * v as f64 / height as f64;
    let t1 = PI * (v + 1) as f64 / height as f64;
    2.0 * PI / width as f64 * (t0.cos() - t1.cos())
}

/// Perez coefficients A..E for Y, x and y, linear in turbidity `t`
/// (Preetham et al. 1999, appendix A.2).
fn perez_coefficients(t: f64) -> [Perez; 3] {
    [
        [
            0.1787 * t - 1.4630,
            -0.3554 * t + 0.4275,
            -0.0227 * t + 5.3251,
            0.1206 * t - 2.5771,
            -0.0670 * t + 0.3703,
        ],
        [
            -0.0193 * t - 0.2592,
            -0.0665 * t + 0.0008,
            -0.0004 * t + 0.2125,
            -0.0641 * t - 0.8989,
            -0.0033 * t + 0.0452,
        ],
        [
            -0.0167 * t - 0.2608,
            -0.0950 * t + 0.0092,
            -0.0079 * t + 0.2102,
            -0.0441 * t - 1.6537,
            -0.0109 * t + 0.0529,
        ],
    ]
}

/// The Perez function F(θ, γ) = (1 + A e^{B/cos θ})(1 + C e^{Dγ} + E cos²γ),
/// with cos θ clamped to at least [`MIN_COS_THETA`].
fn perez_f(p: &Perez, cos_theta: f64, gamma: f64, cos_gamma: f64) -> f64 {
    let ct = cos_theta.max(MIN_COS_THETA);
    (1.0 + p[0] * (p[1] / ct).exp())
        * (1.0 + p[2] * (p[3] * gamma).exp() + p[4] * cos_gamma * cos_gamma)
}

/// Zenith luminance (kcd/m²) for turbidity `t` and sun zenith angle
/// `theta_s` (radians): Yz = (4.0453 T − 4.9710) tan χ − 0.2155 T + 2.4192,
/// χ = (4/9 − T/120)(π − 2θs).
fn zenith_luminance(t: f64, theta_s: f64) -> f64 {
    let chi = (4.0 / 9.0 - t / 120.0) * (PI - 2.0 * theta_s);
    (4.0453 * t - 4.9710) * chi.tan() - 0.2155 * t + 2.4192
}

/// Preetham's zenith chromaticity matrix for x: rows T², T, 1; columns
/// θs³, θs², θs, 1.
const ZENITH_X: [[f64; 4]; 3] = [
    [0.00166, -0.00375, 0.00209, 0.0],
    [-0.02903, 0.06377, -0.03202, 0.00394],
    [0.11693, -0.21196, 0.06052, 0.25886],
];
/// Preetham's zenith chromaticity matrix for y (layout as [`ZENITH_X`]).
const ZENITH_Y: [[f64; 4]; 3] = [
    [0.00275, -0.00610, 0.00317, 0.0],
    [-0.04214, 0.08970, -0.04153, 0.00516],
    [0.15346, -0.26756, 0.06670, 0.26688],
];

/// Zenith chromaticity [T² T 1] · M · [θs³ θs² θs 1]ᵀ.
fn zenith_chromaticity(t: f64, theta_s: f64, m: &[[f64; 4]; 3]) -> f64 {
    let tv = [t * t, t, 1.0];
    let sv = [theta_s.powi(3), theta_s * theta_s, theta_s, 1.0];
    (0..3)
        .map(|i| tv[i] * (0..4).map(|j| m[i][j] * sv[j]).sum::<f64>())
        .sum()
}

/// CIE xyY → linear Rec.709 RGB (D65), unclamped.
fn xyy_to_rgb(x: f64, y: f64, lum: f64) -> [f64; 3] {
    if y <= 1e-9 || lum <= 0.0 {
        return [0.0; 3];
    }
    let cx = x * lum / y;
    let cz = (1.0 - x - y) * lum / y;
    [
        3.2404542 * cx - 1.5371385 * lum - 0.4985314 * cz,
        -0.9692660 * cx + 1.8760108 * lum + 0.0415560 * cz,
        0.0556434 * cx - 0.2040259 * lum + 1.0572252 * cz,
    ]
}

/// Luminance (Y) of linear Rec.709 RGB.
fn luminance(c: [f64; 3]) -> f64 {
    0.2126729 * c[0] + 0.7151522 * c[1] + 0.0721750 * c[2]
}

/// Sky luminance fade for a low or set sun: 1 at and above 2° elevation,
/// then log10(fade) = −0.45·s(2° − e), s quadratic over the first 2° and
/// linear after (C¹).
fn luminance_fade(elevation_deg: f64) -> f64 {
    let x = FADE_START_DEG - elevation_deg;
    if x <= 0.0 {
        return 1.0;
    }
    let s = if x < FADE_ONSET_DEG {
        x * x / (2.0 * FADE_ONSET_DEG)
    } else {
        x - FADE_ONSET_DEG / 2.0
    };
    10f64.powf(-FADE_DECADES_PER_DEG * s)
}

/// Kasten–Young (1989) relative optical air mass for a solar zenith angle in
/// degrees (≈ 1 at the zenith, ≈ 38 at the horizon).
fn air_mass(zenith_deg: f64) -> f64 {
    let z = zenith_deg.clamp(0.0, 90.0);
    1.0 / (z.to_radians().cos() + 0.50572 * (96.07995 - z).powf(-1.6364))
}

/// Per-channel atmospheric transmittance of the direct sun.
fn sun_transmittance(air_mass: f64, turbidity: f64) -> [f64; 3] {
    let beta = 0.04608 * turbidity - 0.04586;
    SUN_WAVELENGTHS_UM.map(|l| {
        let tau_r = 0.008735 * l.powf(-4.08);
        let tau_a = beta * l.powf(-ANGSTROM_ALPHA);
        (-air_mass * (tau_r + tau_a)).exp()
    })
}

/// Solid angle (sr) of the sun disc.
fn sun_solid_angle() -> f64 {
    2.0 * PI * (1.0 - SUN_ANGULAR_RADIUS_DEG.to_radians().cos())
}

/// Sun irradiance at normal incidence (RGB, kcd·sr/m²) for an elevation in
/// degrees and a turbidity; zero for a sun on or below the horizon.
fn sun_irradiance(elevation_deg: f64, turbidity: f64) -> [f64; 3] {
    if elevation_deg <= 0.0 {
        return [0.0; 3];
    }
    let reference = luminance(sun_transmittance(air_mass(0.0), 2.0));
    let scale = SUN_ZENITH_LUMINANCE_T2 / reference * sun_solid_angle();
    sun_transmittance(air_mass(90.0 - elevation_deg), turbidity).map(|t| t * scale)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lum(c: [f32; 3]) -> f64 {
        luminance(c.map(f64::from))
    }

    fn sky(elev: f64, az: f64, t: f64) -> Sky {
        Sky::new(SkyParams::new(elev, az, t).unwrap())
    }

    /// Direction for polar angle θ and frame azimuth φ, degrees.
    fn dir(theta_deg: f64, phi_deg: f64) -> [f64; 3] {
        let (t, p) = (theta_deg.to_radians(), phi_deg.to_radians());
        [t.sin() * p.cos(), t.sin() * p.sin(), t.cos()]
    }

    /// ∫ sky radiance dω over the upper hemisphere, midpoint rule in
    /// (cos θ, φ), per channel.
    fn integrate_sky(s: &Sky, n_mu: usize, n_phi: usize) -> [f64; 3] {
        let mut acc = [0.0; 3];
        let d_omega = (1.0 / n_mu as f64) * (2.0 * PI / n_phi as f64);
        for i in 0..n_mu {
            let mu = (i as f64 + 0.5) / n_mu as f64;
            let st = (1.0 - mu * mu).sqrt();
            for j in 0..n_phi {
                let phi = 2.0 * PI * (j as f64 + 0.5) / n_phi as f64;
                let r = s.radiance([st * phi.cos(), st * phi.sin(), mu]);
                for (a, &rc) in acc.iter_mut().zip(&r) {
                    *a += f64::from(rc) * d_omega;
                }
            }
        }
        acc
    }

    fn integrate_latlong(img: &RgbImage) -> [f64; 3] {
        let mut acc = [0.0; 3];
        for v in 0..img.height {
            let om = latlong_texel_solid_angle(v, img.width, img.height);
            for u in 0..img.width {
                let i = (v * img.width + u) * 3;
                for (a, &p) in acc.iter_mut().zip(&img.pixels[i..i + 3]) {
                    *a += f64::from(p) * om;
                }
            }
        }
        acc
    }

    #[test]
    fn params_validate_and_name_the_value() {
        let e = SkyParams::new(95.0, 0.0, 3.0).unwrap_err().to_string();
        assert!(e.contains("95") && e.contains("[-10, 90]"), "{e}");
        let e = SkyParams::new(30.0, 0.0, 12.5).unwrap_err().to_string();
        assert!(e.contains("12.5") && e.contains("[1.7, 10]"), "{e}");
        let e = SkyParams::new(-11.0, 0.0, 3.0).unwrap_err().to_string();
        assert!(e.contains("-11"), "{e}");
        assert!(SkyParams::new(f64::NAN, 0.0, 3.0).is_err());
        assert!(SkyParams::new(10.0, f64::INFINITY, 3.0).is_err());
        let p = SkyParams::new(-10.0, -90.0, 1.7).unwrap();
        assert_eq!(p.sun_azimuth_deg, 270.0);
        assert!(SkyParams::new(90.0, 0.0, 10.0).is_ok());
    }

    #[test]
    fn sun_direction_follows_the_compass() {
        let close = |a: [f64; 3], b: [f64; 3]| (0..3).all(|i| (a[i] - b[i]).abs() < 1e-12);
        let p = |az| SkyParams::new(0.0, az, 3.0).unwrap().sun_direction();
        assert!(close(p(0.0), [0.0, 1.0, 0.0]), "north = +y");
        assert!(close(p(90.0), [1.0, 0.0, 0.0]), "east = +x");
        assert!(close(p(180.0), [0.0, -1.0, 0.0]), "south = -y");
        assert!(close(p(270.0), [-1.0, 0.0, 0.0]), "west = -x");
        let z = SkyParams::new(90.0, 123.0, 3.0).unwrap().sun_direction();
        assert!((z[2] - 1.0).abs() < 1e-12);
        let d = SkyParams::new(30.0, 45.0, 3.0).unwrap().sun_direction();
        assert!((d[2] - 0.5).abs() < 1e-12 && (d[0] - d[1]).abs() < 1e-12 && d[0] > 0.0);
    }

    #[test]
    fn radiance_is_finite_nonnegative_and_zero_below() {
        for &(elev, t) in &[
            (90.0, 1.7),
            (60.0, 3.0),
            (20.0, 6.0),
            (3.0, 10.0),
            (0.5, 2.0),
            (-4.0, 3.0),
            (-10.0, 10.0),
        ] {
            let s = sky(elev, 200.0, t);
            for i in 0..=45 {
                for j in 0..72 {
                    let theta = i as f64 * 2.0;
                    let r = s.radiance(dir(theta, j as f64 * 5.0));
                    assert!(
                        r.iter().all(|c| c.is_finite() && *c >= 0.0),
                        "elev {elev} T {t} θ {theta}: {r:?}"
                    );
                    if theta < 89.0 {
                        assert!(lum(r) > 0.0, "elev {elev} T {t} θ {theta}: {r:?}");
                    }
                    let below = s.radiance(dir(90.0 + 1.0 + theta, j as f64 * 5.0));
                    assert_eq!(below, [0.0; 3]);
                }
            }
            assert_eq!(s.radiance([0.3, 0.2, 0.0]), [0.0; 3]);
            assert_eq!(s.radiance([0.0, 0.0, 0.0]), [0.0; 3]);
            assert_eq!(s.radiance([f64::NAN, 0.0, 1.0]), [0.0; 3]);
        }
    }

    #[test]
    fn circumsolar_region_is_brighter_than_the_opposite_sky() {
        for &(elev, t) in &[(60.0, 3.0), (30.0, 2.0), (10.0, 6.0)] {
            let s = sky(elev, 135.0, t);
            let phi = 90.0 - 135.0;
            let theta_s = 90.0 - elev;
            let near = lum(s.radiance(dir(theta_s + 5.0, phi)));
            let opposite = lum(s.radiance(dir(theta_s, phi + 180.0)));
            assert!(near > 2.0 * opposite, "elev {elev}: {near} vs {opposite}");
        }
    }

    #[test]
    fn horizon_brightening_for_a_high_sun() {
        // Sun 70° high: the horizon point below the sun and the point 50°
        // from the zenith on the far side both lie γ = 70° from the sun, so
        // only the gradation term differs: the horizon must be brighter.
        let s = sky(70.0, 180.0, 3.0);
        let phi_sun = 90.0 - 180.0;
        let horizon = lum(s.radiance(dir(89.5, phi_sun)));
        let far = lum(s.radiance(dir(50.0, phi_sun + 180.0)));
        assert!(horizon > 1.3 * far, "{horizon} vs {far}");
        // Likewise on the γ = 90° circle: the horizon 90° in azimuth from
        // the sun outshines the anti-solar point 70° from the zenith.
        let side = lum(s.radiance(dir(89.5, phi_sun + 90.0)));
        let anti = lum(s.radiance(dir(70.0, phi_sun + 180.0)));
        assert!(side > anti, "{side} vs {anti}");
    }

    #[test]
    fn low_sun_zenith_is_bluer_than_the_horizon_at_the_sun() {
        for &t in &[2.0, 3.0, 5.0] {
            let s = sky(5.0, 270.0, t);
            let z = s.radiance([0.0, 0.0, 1.0]);
            let h = s.radiance(dir(87.0, 90.0 - 270.0 + 3.0));
            let br = |c: [f32; 3]| f64::from(c[2]) / f64::from(c[0]).max(1e-9);
            assert!(br(z) > 1.2 * br(h), "T {t}: zenith {z:?} horizon {h:?}");
        }
    }

    #[test]
    fn zenith_luminance_matches_preetham() {
        // T = 3, θs = 30°: χ = (4/9 − 3/120)(π − π/3), Yz ≈ 10.413 kcd/m².
        let t: f64 = 3.0;
        let chi = (4.0 / 9.0 - t / 120.0) * (PI - PI / 3.0);
        let expect = (4.0453 * t - 4.9710) * chi.tan() - 0.2155 * t + 2.4192;
        assert!((expect - 10.413).abs() < 0.001, "{expect}");
        let s = sky(60.0, 10.0, t);
        let got = lum(s.radiance([0.0, 0.0, 1.0]));
        assert!((got - expect).abs() < 1e-4 * expect, "{got} vs {expect}");
        // Zenith chromaticity of a clear sky is bluish-white.
        let (x, y) = (s.zenith[1], s.zenith[2]);
        assert!(
            (0.22..0.32).contains(&x) && (0.22..0.34).contains(&y),
            "{x} {y}"
        );
    }

    #[test]
    fn set_sun_dims_the_sky_smoothly() {
        let z = |e: f64| lum(sky(e, 180.0, 3.0).radiance([0.0, 0.0, 1.0]));
        assert!(z(0.0) < z(2.0) && z(-3.0) < z(0.0) && z(-10.0) < z(-3.0));
        assert!(z(-10.0) < 1e-3 * z(2.0) && z(-10.0) > 0.0);
        // No jump across 2°.
        assert!((z(2.001) / z(1.999) - 1.0).abs() < 1e-3);
        assert_eq!(luminance_fade(2.0), 1.0);
        assert!((luminance_fade(0.0) - 10f64.powf(-0.45)).abs() < 1e-12);
    }

    #[test]
    fn sun_direction_level_and_colour() {
        let s = sky(37.0, 222.0, 3.0);
        let (d, _) = s.sun();
        assert_eq!(d, s.params().sun_direction());
        assert!(((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() - 1.0).abs() < 1e-12);

        let (_, e) = sky(90.0, 0.0, 2.0).sun();
        let klux = lum(e);
        assert!((60.0..=140.0).contains(&klux), "{klux}");
        let disc = klux / sun_solid_angle();
        assert!(
            (disc / SUN_ZENITH_LUMINANCE_T2 - 1.0).abs() < 1e-3,
            "{disc}"
        );

        let (_, noon) = sky(60.0, 180.0, 3.0).sun();
        let (_, sunset) = sky(2.0, 270.0, 3.0).sun();
        let rb = |c: [f32; 3]| f64::from(c[0]) / f64::from(c[2]);
        assert!(rb(sunset) > 2.0 * rb(noon), "{sunset:?} vs {noon:?}");
        assert!(lum(sunset) < 0.5 * lum(noon));
        // Hazier air dims the sun.
        assert!(lum(sky(60.0, 180.0, 8.0).sun().1) < lum(noon));
        // Set sun: none.
        assert_eq!(sky(-1.0, 270.0, 3.0).sun().1, [0.0; 3]);
        assert_eq!(sky(0.0, 270.0, 3.0).sun().1, [0.0; 3]);
    }

    #[test]
    fn sky_illuminance_is_plausible() {
        // Horizontal illuminance from the sky alone, zenith sun, T = 2.
        let s = sky(90.0, 0.0, 2.0);
        let n = 200;
        let mut e = 0.0;
        for i in 0..n {
            let mu = (i as f64 + 0.5) / n as f64;
            let st = (1.0 - mu * mu).sqrt();
            for j in 0..2 * n {
                let phi = PI * (j as f64 + 0.5) / n as f64;
                e += lum(s.radiance([st * phi.cos(), st * phi.sin(), mu])) * mu;
            }
        }
        e *= (1.0 / n as f64) * (PI / n as f64);
        assert!((5.0..40.0).contains(&e), "sky illuminance {e} klux");
    }

    #[test]
    fn latlong_conserves_energy_and_puts_the_sun_at_its_texel() {
        for &(elev, az, t, w, h) in &[
            (40.0, 150.0, 3.0, 256, 128),
            (8.0, 300.0, 5.0, 200, 100),
            (75.0, 10.0, 2.0, 128, 64),
        ] {
            let s = sky(elev, az, t);
            let img = s.latlong(w, h);
            assert_eq!((img.width, img.height, img.pixels.len()), (w, h, w * h * 3));
            let total = integrate_latlong(&img);
            let fine = integrate_sky(&s, 400, 800);
            let (_, e) = s.sun();
            for c in 0..3 {
                let expect = fine[c] + f64::from(e[c]);
                assert!(
                    (total[c] / expect - 1.0).abs() < 0.02,
                    "elev {elev} ch {c}: {} vs {expect}",
                    total[c]
                );
                // The sky alone, too (the sun dominates the sum).
                let sky_only = total[c] - f64::from(e[c]);
                assert!(
                    (sky_only / fine[c] - 1.0).abs() < 0.02,
                    "elev {elev} ch {c}"
                );
            }
            // Brightest texel is the sun's.
            let (best, _) = img
                .pixels
                .chunks_exact(3)
                .enumerate()
                .map(|(i, p)| (i, lum([p[0], p[1], p[2]])))
                .fold((0, f64::MIN), |a, b| if b.1 > a.1 { b } else { a });
            let (v, u) = (best / w, best % w);
            let theta = PI * (v as f64 + 0.5) / h as f64;
            let phi = 2.0 * PI * (u as f64 + 0.5) / w as f64;
            let td = [
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            ];
            let sd = s.params().sun_direction();
            let cos = td[0] * sd[0] + td[1] * sd[1] + td[2] * sd[2];
            let texel_diag = (PI / h as f64).hypot(2.0 * PI / w as f64);
            assert!(
                cos.clamp(-1.0, 1.0).acos() < texel_diag,
                "elev {elev}: texel {u},{v}"
            );
            // Lower half black.
            assert!(img.pixels[w * h / 2 * 3..].iter().all(|&c| c == 0.0));
        }
        assert!(sky(30.0, 0.0, 3.0).latlong(0, 0).pixels.is_empty());
    }

    #[test]
    fn latlong_texels_hold_the_radiance_at_their_centres() {
        let s = sky(25.0, 80.0, 4.0);
        let (w, h) = (64, 32);
        let img = s.latlong(w, h);
        let (v, u) = (5, 40);
        let theta = PI * (v as f64 + 0.5) / h as f64;
        let phi = 2.0 * PI * (u as f64 + 0.5) / w as f64;
        let r = s.radiance([
            theta.sin() * phi.cos(),
            theta.sin() * phi.sin(),
            theta.cos(),
        ]);
        let i = (v * w + u) * 3;
        assert_eq!(&img.pixels[i..i + 3], &r);
    }

    #[test]
    fn texel_solid_angles_sum_to_the_sphere() {
        let sum: f64 = (0..37)
            .map(|v| latlong_texel_solid_angle(v, 50, 37) * 50.0)
            .sum();
        assert!((sum - 4.0 * PI).abs() < 1e-9);
    }
}
