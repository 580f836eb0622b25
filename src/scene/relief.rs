//! The `relief` scene: a bronze coin on a flat cloth, seen from straight above
//! with an orthographic camera, like a subject under an RTI dome.
//!
//! Units: half the image's shorter side is 1; image x = +x (right), image
//! y = +y (up), the camera looks down −z. The coin (radius 0.85) is a height
//! field z = h(x, y) written once with [`Dual`] numbers, so normals come from
//! its exact analytic gradient. Its features: a raised disc, an embossed rim,
//! a ring of beads, a raised ring, the legends "EIGEN" and "LIGHT" in stroke
//! letters and a faceted five-point star. Cast shadows march a fine grid of
//! the same heights (half a pixel, bilinear between nodes) towards the light,
//! once per light along lines parallel to it ([`ShadowMap`]), so each pixel
//! only looks its shadow up.

use super::dual::Dual;
use super::{PathTracer, Vertex};
use crate::vec3::Vec3;
use rayon::prelude::*;
use std::f64::consts::{PI, TAU};

/// Coin radius.
const R: f64 = 0.85;
/// Width of the coin's bevelled edge.
const EDGE: f64 = 0.012;
/// Height of the coin's field above the cloth.
const H_BASE: f64 = 0.02;
/// Height of the rim above the field.
const H_RIM: f64 = 0.03;
/// Inner radius of the rim (start of its inner bevel).
const RIM_IN: f64 = 0.765;
/// Width of the rim's inner bevel.
const RIM_BEVEL: f64 = 0.02;
/// Beads: count, radius of their circle, bead radius, height.
const BEADS: f64 = 60.0;
const BEAD_RING: f64 = 0.705;
const BEAD_R: f64 = 0.022;
const H_BEAD: f64 = 0.016;
/// Raised ring: centre radius, half width, bevel, height.
const RING_R: f64 = 0.59;
const RING_HALF: f64 = 0.016;
const RING_BEVEL: f64 = 0.01;
const H_RING: f64 = 0.014;
/// Star: outer and inner radius, edge bevel, height at edge and centre.
const STAR_OUT: f64 = 0.3;
const STAR_IN: f64 = 0.13;
const STAR_BEVEL: f64 = 0.012;
const H_STAR_EDGE: f64 = 0.014;
const H_STAR_TOP: f64 = 0.03;
/// Letters: centre radius of the legend, letter height, stroke half width,
/// letter pitch along the circle, height.
const LEGEND_R: f64 = 0.445;
const GLYPH_H: f64 = 0.15;
const STROKE_HALF: f64 = 0.014;
const GLYPH_PITCH: f64 = 0.13;
const H_LETTER: f64 = 0.013;
/// Only points within this radius carry field features (inside the rim).
const FEATURES_MAX_R: f64 = 0.745;

/// Strokes of a tiny stroke font, in glyph units: x in [0, 0.6], y in [0, 1].
type Stroke = [(f64, f64); 2];

fn glyph(c: char) -> &'static [Stroke] {
    match c {
        'E' => &[
            [(0.0, 0.0), (0.0, 1.0)],
            [(0.0, 1.0), (0.6, 1.0)],
            [(0.0, 0.5), (0.45, 0.5)],
            [(0.0, 0.0), (0.6, 0.0)],
        ],
        'I' => &[[(0.3, 0.0), (0.3, 1.0)]],
        'G' => &[
            [(0.6, 1.0), (0.0, 1.0)],
            [(0.0, 1.0), (0.0, 0.0)],
            [(0.0, 0.0), (0.6, 0.0)],
            [(0.6, 0.0), (0.6, 0.45)],
            [(0.6, 0.45), (0.3, 0.45)],
        ],
        'N' => &[
            [(0.0, 0.0), (0.0, 1.0)],
            [(0.0, 1.0), (0.6, 0.0)],
            [(0.6, 0.0), (0.6, 1.0)],
        ],
        'L' => &[[(0.0, 1.0), (0.0, 0.0)], [(0.0, 0.0), (0.6, 0.0)]],
        'H' => &[
            [(0.0, 0.0), (0.0, 1.0)],
            [(0.6, 0.0), (0.6, 1.0)],
            [(0.0, 0.5), (0.6, 0.5)],
        ],
        'T' => &[[(0.0, 1.0), (0.6, 1.0)], [(0.3, 1.0), (0.3, 0.0)]],
        _ => &[],
    }
}

/// A legend written along the circle of radius [`LEGEND_R`], centred on the
/// polar angle `centre`; `top` writes clockwise with letter tops outwards,
/// otherwise counter-clockwise with tops towards the centre.
struct Legend {
    text: &'static str,
    centre: f64,
    top: bool,
}

const LEGENDS: [Legend; 2] = [
    Legend {
        text: "EIGEN",
        centre: PI / 2.0,
        top: true,
    },
    Legend {
        text: "LIGHT",
        centre: -PI / 2.0,
        top: false,
    },
];

/// Height of the letters at (x, y) whose polar angle is `phi`.
fn letters(x: Dual, y: Dual, phi: f64) -> Dual {
    let step = GLYPH_PITCH / LEGEND_R;
    let mut best = Dual::c(0.0);
    for legend in &LEGENDS {
        let n = legend.text.chars().count() as f64;
        // Angular offset from the legend's centre along the writing direction.
        let rel = (phi - legend.centre + PI).rem_euclid(TAU) - PI;
        let along = if legend.top { -rel } else { rel };
        let centre_slot = (along / step + 0.5 * n).floor();
        for slot in [centre_slot - 1.0, centre_slot, centre_slot + 1.0] {
            if slot < 0.0 || slot >= n {
                continue;
            }
            let Some(ch) = legend.text.chars().nth(slot as usize) else {
                continue;
            };
            let a_rel = (slot + 0.5 - 0.5 * n) * step;
            let a = legend.centre + if legend.top { -a_rel } else { a_rel };
            let (ca, sa) = (a.cos(), a.sin());
            // Glyph frame: `e_t` to the right of the letter, `e_u` its up.
            let (e_t, e_u) = if legend.top {
                ((sa, -ca), (ca, sa))
            } else {
                ((-sa, ca), (-ca, -sa))
            };
            let (dx, dy) = (x - LEGEND_R * ca, y - LEGEND_R * sa);
            let u = (dx * e_t.0 + dy * e_t.1) * (1.0 / GLYPH_H) + 0.3;
            let v = (dx * e_u.0 + dy * e_u.1) * (1.0 / GLYPH_H) + 0.5;
            for s in glyph(ch) {
                let (ax, ay) = s[0];
                let (bx, by) = s[1];
                let (bax, bay) = (bx - ax, by - ay);
                let (pax, pay) = (u - ax, v - ay);
                let t = ((pax * bax + pay * bay) * (1.0 / (bax * bax + bay * bay))).clamp01();
                let d = ((pax - t * bax).sq() + (pay - t * bay).sq()).sqrt() * GLYPH_H;
                let h = (Dual::c(1.0)
                    - ((d - 0.45 * STROKE_HALF) * (1.0 / (0.55 * STROKE_HALF))).smooth01())
                    * H_LETTER;
                best = best.max(h);
            }
        }
    }
    best
}

/// The height field z = h(x, y) with its gradient.
fn height(x: Dual, y: Dual) -> Dual {
    let r = (x.sq() + y.sq() + 1e-18).sqrt();
    if r.v >= R {
        return Dual::c(0.0);
    }
    let mask = Dual::c(1.0) - r.smoothstep(R - EDGE, R);
    let rim = r.smoothstep(RIM_IN, RIM_IN + RIM_BEVEL) * H_RIM;
    let mut features = Dual::c(0.0);
    if r.v < FEATURES_MAX_R {
        let phi = y.atan2(x);
        // Beads.
        let k = (phi.v * BEADS / TAU).round();
        let a = k * TAU / BEADS;
        let d2 = (x - BEAD_RING * a.cos()).sq() + (y - BEAD_RING * a.sin()).sq();
        if d2.v < BEAD_R * BEAD_R {
            let s = Dual::c(1.0) - d2 * (1.0 / (BEAD_R * BEAD_R));
            features = features.max(s * H_BEAD);
        }
        // Raised ring.
        let dr = (r - RING_R).abs();
        if dr.v < RING_HALF {
            let e = ((dr - (RING_HALF - RING_BEVEL)) * (1.0 / RING_BEVEL)).smooth01();
            features = features.max((Dual::c(1.0) - e) * H_RING);
        }
        // Legends.
        if (r.v - LEGEND_R).abs() < 0.6 * GLYPH_H {
            features = features.max(letters(x, y, phi.v));
        }
        // Faceted star, one tip pointing up (+y).
        if r.v < STAR_OUT {
            let u = (phi - PI / 2.0) * (5.0 / TAU);
            let f = u - u.floor();
            let tri = (f * 2.0 - 1.0).abs();
            // Straight edges from each tip (sector angle 0) to the inner
            // corner (sector angle π/5): ρ(s) = (N·P1) / (N·(cos s, sin s)).
            let s = (Dual::c(1.0) - tri) * (PI / 5.0);
            let (ca, sa) = ((PI / 5.0).cos(), (PI / 5.0).sin());
            let (nx, ny) = (STAR_IN * sa, STAR_OUT - STAR_IN * ca);
            let rho = (s.cos() * nx + s.sin() * ny).recip() * (nx * STAR_OUT);
            let q = r * rho.recip();
            if q.v < 1.0 {
                let edge = Dual::c(1.0) - ((r - rho + STAR_BEVEL) * (1.0 / STAR_BEVEL)).smooth01();
                let h = (Dual::c(1.0) - q) * (H_STAR_TOP - H_STAR_EDGE) + H_STAR_EDGE;
                features = features.max(h * edge);
            }
        }
    }
    (rim.max(features) + H_BASE) * mask
}

/// Diffuse albedo of the cloth background.
pub(super) const CLOTH_ALBEDO: [f64; 3] = [0.30, 0.31, 0.34];
/// Bronze: diffuse albedo, specular reflectance and exponent.
const BRONZE_DIFFUSE: [f64; 3] = [0.42, 0.25, 0.12];
const BRONZE_SPEC: [f64; 3] = [0.40, 0.30, 0.20];
const BRONZE_EXP: f64 = 40.0;

/// Heights on a regular grid, bilinear in between.
#[derive(Debug, Clone)]
struct HeightGrid {
    /// Nodes per side.
    n: usize,
    /// Node spacing and its reciprocal.
    step: f64,
    inv_step: f64,
    /// World coordinate of node 0 (both axes).
    origin: f64,
    /// Node heights, row-major (index b·n + a for node (a, b)).
    h: Vec<f32>,
    /// The maximum height.
    hmax: f64,
}

impl HeightGrid {
    fn new(pixel: f64) -> HeightGrid {
        let half = R + 0.02;
        // Half a pixel, at most 4096 nodes a side.
        let n = ((2.0 * half / (0.5 * pixel)).ceil() as usize + 1).clamp(64, 4096);
        let step = 2.0 * half / (n - 1) as f64;
        let origin = -half;
        let h: Vec<f32> = (0..n)
            .into_par_iter()
            .flat_map_iter(|b| {
                (0..n).map(move |a| {
                    let x = origin + a as f64 * step;
                    let y = origin + b as f64 * step;
                    height(Dual::c(x), Dual::c(y)).v as f32
                })
            })
            .collect();
        let hmax = h.iter().fold(0.0f32, |m, &v| m.max(v)) as f64;
        HeightGrid {
            n,
            step,
            inv_step: 1.0 / step,
            origin,
            h,
            hmax,
        }
    }

    /// World extent of the grid: [lo, hi] on both axes.
    fn bounds(&self) -> (f64, f64) {
        (self.origin, self.origin + (self.n - 1) as f64 * self.step)
    }

    /// Bilinear height at (x, y); 0 outside the grid.
    #[inline]
    fn at(&self, x: f64, y: f64) -> f64 {
        let fx = (x - self.origin) * self.inv_step;
        let fy = (y - self.origin) * self.inv_step;
        let last = (self.n - 1) as f64;
        if !(fx >= 0.0 && fy >= 0.0 && fx <= last && fy <= last) {
            return 0.0;
        }
        let a = (fx as usize).min(self.n - 2);
        let b = (fy as usize).min(self.n - 2);
        let (tx, ty) = (fx - a as f64, fy - b as f64);
        let i = b * self.n + a;
        let h00 = self.h[i] as f64;
        let h10 = self.h[i + 1] as f64;
        let h01 = self.h[i + self.n] as f64;
        let h11 = self.h[i + self.n + 1] as f64;
        let top = h00 + (h10 - h00) * tx;
        let bot = h01 + (h11 - h01) * tx;
        top + (bot - top) * ty
    }
}

/// Shadow excess above which a point counts as shadowed (guards lit
/// surfaces against rounding).
const SHADOW_BIAS: f64 = 2e-5;

/// Excess stored for "nothing ahead" (any negative value would do).
const NOTHING_AHEAD: f32 = -1.0;

/// The shadows of one distant light, found by marching the height grid along
/// lines parallel to the light's horizontal direction.
///
/// Coordinates: u along the horizontal direction towards the light, w across
/// it. On each line (fixed w, spacing = the grid's) the heights are sampled
/// every grid step; with G = h − slope·u, a sample is shadowed when some
/// sample further towards the light has a larger G, i.e. the ray towards the
/// light passes below the surface there. The map keeps that *excess*
/// max_{u' > u} G(u') − G(u) (relative to each line's own surface, so steep
/// slopes across the light do not shadow themselves) and a point is shadowed
/// where the bilinear interpolation of the excess is positive. Lines cover
/// the image only where shadows are possible: across the height grid, from
/// where a ray from the cloth could still reach its highest point up to
/// where it leaves the grid.
#[derive(Debug, Clone)]
pub(super) struct ShadowMap {
    /// Horizontal unit direction towards the light.
    dx: f64,
    dy: f64,
    /// u and w of sample (0, 0), reciprocal spacing, samples per line, lines.
    u0: f64,
    w0: f64,
    inv_spacing: f64,
    nu: usize,
    nw: usize,
    /// Excess per sample, line by line.
    excess: Vec<f32>,
}

impl ShadowMap {
    /// Whether the point (x, y) is in shadow.
    #[inline]
    fn shadowed(&self, x: f64, y: f64) -> bool {
        let u = x * self.dx + y * self.dy;
        let w = y * self.dx - x * self.dy;
        let fu = (u - self.u0) * self.inv_spacing;
        let fw = (w - self.w0) * self.inv_spacing;
        let (lu, lw) = ((self.nu - 1) as f64, (self.nw - 1) as f64);
        if !(fu >= 0.0 && fw >= 0.0 && fu <= lu && fw <= lw) {
            return false; // outside the lines: no blocker can reach it
        }
        let a = (fu as usize).min(self.nu - 2);
        let b = (fw as usize).min(self.nw - 2);
        let (tu, tw) = (fu - a as f64, fw - b as f64);
        let i = b * self.nu + a;
        let e = &self.excess;
        let (e00, e10) = (e[i] as f64, e[i + 1] as f64);
        let (e01, e11) = (e[i + self.nu] as f64, e[i + self.nu + 1] as f64);
        let near = e00 + (e10 - e00) * tu;
        let far = e01 + (e11 - e01) * tu;
        near + (far - near) * tw > SHADOW_BIAS
    }
}

/// The `relief` scene.
#[derive(Debug, Clone)]
pub(super) struct ReliefScene {
    /// World units per pixel.
    pixel: f64,
    width: f64,
    height: f64,
    grid: HeightGrid,
}

impl ReliefScene {
    /// The scene for an image of `width` × `height` pixels.
    pub(super) fn new(width: usize, height: usize) -> ReliefScene {
        let pixel = 2.0 / width.min(height) as f64;
        let grid = HeightGrid::new(pixel);
        ReliefScene {
            pixel,
            width: width as f64,
            height: height as f64,
            grid,
        }
    }

    /// World (x, y) of image point (`px`, `py`) in pixels.
    pub(super) fn world(&self, px: f64, py: f64) -> (f64, f64) {
        (
            (px - 0.5 * self.width) * self.pixel,
            (0.5 * self.height - py) * self.pixel,
        )
    }

    /// Half the image's world extent in x and y, plus a pixel.
    fn half_extent(&self) -> (f64, f64) {
        (
            (0.5 * self.width + 1.0) * self.pixel,
            (0.5 * self.height + 1.0) * self.pixel,
        )
    }
}

impl PathTracer for ReliefScene {
    fn trace(&self, px: f64, py: f64, weight: f64, out: &mut Vec<Vertex>) {
        let (x, y) = self.world(px, py);
        let h = height(Dual::x(x), Dual::y(y));
        let n = Vec3::new(-h.dx, -h.dy, 1.0).normalized();
        let p = Vec3::new(x, y, self.grid.at(x, y));
        let view = Vec3::new(0.0, 0.0, 1.0);
        let tp = [weight; 3];
        let v = if x * x + y * y < R * R {
            // Polished highs, duller field.
            let f = ((h.v - H_BASE) / 0.02).clamp(0.0, 1.0);
            let ks = BRONZE_SPEC.map(|k| k * (0.7 + 0.3 * f));
            Vertex::new(p, n, view, BRONZE_DIFFUSE, ks, BRONZE_EXP, tp)
        } else {
            Vertex::new(p, n, view, CLOTH_ALBEDO, [0.0; 3], 0.0, tp)
        };
        out.push(v);
    }
}

impl super::Occluder for ReliefScene {
    /// `None`: the light casts no shadow inside the image (it is straight
    /// up, or no line from the image towards it meets raised ground).
    type Prepared = Option<ShadowMap>;

    fn prepare(&self, l: Vec3) -> Option<ShadowMap> {
        let g = &self.grid;
        let lh = (l.x * l.x + l.y * l.y).sqrt();
        if lh < 1e-9 || g.hmax <= 0.0 {
            return None; // a height field cannot shadow itself from straight up
        }
        let (dx, dy, slope) = (l.x / lh, l.y / lh, l.z / lh);
        let rot = |x: f64, y: f64| (x * dx + y * dy, y * dx - x * dy);
        let range = |pts: [(f64, f64); 4]| {
            pts.iter().fold(
                [
                    f64::INFINITY,
                    f64::NEG_INFINITY,
                    f64::INFINITY,
                    f64::NEG_INFINITY,
                ],
                |r, &(x, y)| {
                    let (u, w) = rot(x, y);
                    [r[0].min(u), r[1].max(u), r[2].min(w), r[3].max(w)]
                },
            )
        };
        let (lo, hi) = g.bounds();
        let grid_r = range([(lo, lo), (hi, lo), (lo, hi), (hi, hi)]);
        let (ex, ey) = self.half_extent();
        let image_r = range([(-ex, -ey), (ex, -ey), (-ex, ey), (ex, ey)]);
        // A point further than hmax/slope before the grid cannot be reached
        // by anything; beyond the grid nothing lies ahead.
        let reach = g.hmax / slope;
        let u_lo = (grid_r[0] - reach).max(image_r[0]);
        let u_hi = grid_r[1].min(image_r[1]);
        let w_lo = grid_r[2].max(image_r[2]);
        let w_hi = grid_r[3].min(image_r[3]);
        if !(u_lo < u_hi && w_lo < w_hi) {
            return None;
        }
        let spacing = g.step;
        let nu = ((u_hi - u_lo) / spacing).ceil() as usize + 2;
        let nw = ((w_hi - w_lo) / spacing).ceil() as usize + 2;
        let mut excess = vec![0.0f32; nu * nw];
        excess.par_chunks_mut(nu).enumerate().for_each(|(k, line)| {
            let w = w_lo + k as f64 * spacing;
            let mut ahead = f64::NEG_INFINITY;
            for (i, e) in line.iter_mut().enumerate().rev() {
                let u = u_lo + i as f64 * spacing;
                let gi = g.at(u * dx - w * dy, u * dy + w * dx) - slope * u;
                *e = if ahead == f64::NEG_INFINITY {
                    NOTHING_AHEAD
                } else {
                    ((ahead - gi) as f32).max(NOTHING_AHEAD)
                };
                ahead = ahead.max(gi);
            }
        });
        Some(ShadowMap {
            dx,
            dy,
            u0: u_lo,
            w0: w_lo,
            inv_spacing: 1.0 / spacing,
            nu,
            nw,
            excess,
        })
    }

    fn prepared_bytes(&self) -> usize {
        let (ex, ey) = self.half_extent();
        let side = (2.0 * (ex * ex + ey * ey).sqrt() / self.grid.step) as usize + 2;
        side * side * std::mem::size_of::<f32>()
    }

    #[inline]
    fn occluded(&self, map: &Option<ShadowMap>, v: &Vertex) -> bool {
        map.as_ref()
            .is_some_and(|m| m.shadowed(v.pos[0] as f64, v.pos[1] as f64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute force: samples the ray from `pos` (on the grid surface) every
    /// step/8 until it clears the grid's highest point.
    fn reference_march(g: &HeightGrid, l: Vec3, pos: Vec3) -> bool {
        let lh = (l.x * l.x + l.y * l.y).sqrt();
        let (dx, dy, slope) = (l.x / lh, l.y / lh, l.z / lh);
        let z0 = pos.z + SHADOW_BIAS;
        let dt = g.step / 8.0;
        let mut t = dt;
        while z0 + slope * t < g.hmax && t < 4.0 {
            if z0 + slope * t < g.at(pos.x + dx * t, pos.y + dy * t) {
                return true;
            }
            t += dt;
        }
        false
    }

    #[test]
    fn shadow_map_agrees_with_brute_force_marching() {
        use crate::scene::Occluder;
        let scene = ReliefScene::new(160, 120);
        let mut verts = Vec::new();
        for j in (0..120).step_by(3) {
            for i in (0..160).step_by(3) {
                scene.trace(i as f64 + 0.3, j as f64 + 0.6, 1.0, &mut verts);
            }
        }
        let (mut blocked, mut differ, mut pairs, mut fp) = (0, 0, 0, 0);
        for k in 0..40 {
            let e = (2.0 + 60.0 * (k as f64 / 39.0).powi(2)).to_radians();
            let a = (k as f64 * 137.5).to_radians();
            let l = Vec3::new(e.cos() * a.cos(), e.cos() * a.sin(), e.sin());
            let map = scene.prepare(l);
            for v in &verts {
                let brute = reference_march(&scene.grid, l, crate::scene::to_vec(v.pos));
                let fast = scene.occluded(&map, v);
                blocked += usize::from(brute);
                if brute != fast {
                    // Accept a difference only at a shadow boundary: within a
                    // grid step some point gives the map's answer.
                    let p = crate::scene::to_vec(v.pos);
                    let d = scene.grid.step;
                    let near = (0..9).any(|q| {
                        let (x, y) = (
                            p.x + d * ((q % 3) as f64 - 1.0),
                            p.y + d * ((q / 3) as f64 - 1.0),
                        );
                        let z = scene.grid.at(x, y);
                        reference_march(&scene.grid, l, Vec3::new(x, y, z)) == fast
                    });
                    differ += usize::from(!near);
                    fp += usize::from(fast && !brute && !near);
                }
                pairs += 1;
            }
        }
        assert!(blocked > pairs / 50, "{blocked} of {pairs} blocked");
        // Only shadow boundaries (within a grid step) may differ.
        assert!(
            differ * 500 < blocked,
            "{differ} of {blocked} differ ({fp} false shadows)"
        );
    }

    #[test]
    fn heights_are_small_and_bounded() {
        let g = HeightGrid::new(2.0 / 120.0);
        assert!(g.hmax > 0.04 && g.hmax < 0.07, "hmax {}", g.hmax);
        // Cloth is flat; the field of the coin sits at H_BASE.
        assert_eq!(height(Dual::c(0.9), Dual::c(0.0)).v, 0.0);
        let field = height(Dual::c(0.0), Dual::c(-0.2));
        assert!((field.v - H_BASE).abs() < 1e-12);
        assert!(height(Dual::c(0.0), Dual::c(0.8)).v > H_BASE + H_RIM * 0.9);
    }
}
