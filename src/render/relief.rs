//! The `relief` scene: a bronze coin on a flat cloth, seen from straight above
//! with an orthographic camera, like a subject under an RTI dome.
//!
//! Units: half the image's shorter side is 1; image x = +x (right), image
//! y = +y (up), the camera looks down −z. The coin (radius 0.85) is a height
//! field z = h(x, y) written once with [`Dual`] numbers, so normals come from
//! its exact analytic gradient. Its features: a raised disc, an embossed rim,
//! a ring of beads, a raised ring, the legends "EIGEN" and "LIGHT" in stroke
//! letters and a faceted five-point star. Cast shadows trace the light's ray
//! over a fine grid of the same heights (bilinear between nodes, each grid
//! cell tested exactly), skipping empty space with a maximum mipmap.

use super::dual::Dual;
use super::{PathTracer, Vertex};
use crate::vec3::Vec3;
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

/// Heights on a regular grid, bilinear in between, with the maximum of every
/// grid cell and of every block of [`BLOCK`]² cells for skipping empty space.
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
    /// Cells per side (n − 1).
    m: usize,
    /// Per cell (row-major, m²): the maximum of its 4 nodes.
    cmax: Vec<f32>,
    /// Blocks per side.
    nb: usize,
    /// Per block (row-major, nb²): the maximum over its cells.
    bmax: Vec<f32>,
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
        use rayon::prelude::*;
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
        let m = n - 1;
        let mut cmax = vec![0.0f32; m * m];
        for b in 0..m {
            for a in 0..m {
                let i = b * n + a;
                cmax[b * m + a] = h[i].max(h[i + 1]).max(h[i + n]).max(h[i + n + 1]);
            }
        }
        let nb = m.div_ceil(BLOCK);
        let mut bmax = vec![0.0f32; nb * nb];
        for b in 0..m {
            for a in 0..m {
                let k = (b / BLOCK) * nb + a / BLOCK;
                bmax[k] = bmax[k].max(cmax[b * m + a]);
            }
        }
        let hmax = bmax.iter().fold(0.0f32, |v, &w| v.max(w)) as f64;
        HeightGrid {
            n,
            step,
            inv_step: 1.0 / step,
            origin,
            h,
            m,
            cmax,
            nb,
            bmax,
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
        self.bilinear(a, b, fx - a as f64, fy - b as f64)
    }

    /// The bilinear patch of grid cell (a, b) at local coordinates (tx, ty).
    #[inline]
    fn bilinear(&self, a: usize, b: usize, tx: f64, ty: f64) -> f64 {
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

/// Grid cells per block side.
const BLOCK: usize = 8;

/// A 2D digital differential analyser: the cells of a square lattice that a
/// ray crosses, in order, found incrementally.
struct Dda {
    /// Current cell.
    ix: i64,
    iy: i64,
    /// Steps (±1) and ray parameter at the next x / y cell boundary.
    sx: i64,
    sy: i64,
    tx: f64,
    ty: f64,
    /// Parameter increment per cell along x / y.
    dtx: f64,
    dty: f64,
}

impl Dda {
    /// Starts at parameter `t` on the ray, in the lattice of cell `size`
    /// anchored at `origin`, the cell index clamped to [lo, hi] on both axes.
    fn new(
        ray: &ShadowRay,
        t: f64,
        origin: f64,
        size: f64,
        inv_size: f64,
        lo: [i64; 2],
        hi: [i64; 2],
    ) -> Dda {
        let axis = |p0: f64, d: f64, inv_d: f64, lo: i64, hi: i64| {
            let p = p0 + d * t;
            // Truncation is floor here: the argument is clamped to ≥ 0 first.
            let i = (((p - origin) * inv_size).max(0.0) as i64).clamp(lo, hi);
            if d > 0.0 {
                let edge = origin + (i + 1) as f64 * size;
                (i, 1, t + (edge - p) * inv_d, size * inv_d)
            } else if d < 0.0 {
                let edge = origin + i as f64 * size;
                (i, -1, t + (edge - p) * inv_d, -size * inv_d)
            } else {
                (i, 0, f64::INFINITY, f64::INFINITY)
            }
        };
        let (ix, sx, tx, dtx) = axis(ray.x0, ray.dx, ray.inv_dx, lo[0], hi[0]);
        let (iy, sy, ty, dty) = axis(ray.y0, ray.dy, ray.inv_dy, lo[1], hi[1]);
        Dda {
            ix,
            iy,
            sx,
            sy,
            tx,
            ty,
            dtx,
            dty,
        }
    }
    /// Ray parameter where the current cell is left.
    #[inline]
    fn exit(&self) -> f64 {
        self.tx.min(self.ty)
    }
    /// Moves to the next cell.
    #[inline]
    fn advance(&mut self) {
        if self.tx < self.ty {
            self.ix += self.sx;
            self.tx += self.dtx;
        } else {
            self.iy += self.sy;
            self.ty += self.dty;
        }
    }
}

/// A shadow ray over the height grid: horizontal unit direction (dx, dy),
/// parameter t = horizontal distance, height z0 + slope·t.
struct ShadowRay {
    x0: f64,
    y0: f64,
    z0: f64,
    dx: f64,
    dy: f64,
    inv_dx: f64,
    inv_dy: f64,
    slope: f64,
}

impl ShadowRay {
    /// Whether the ray passes below the bilinear patch of grid cell (a, b)
    /// anywhere for t in [t0, t1]. Along the ray the patch is a quadratic in
    /// t, so its difference to the (linear) ray height is tested exactly.
    #[inline]
    fn below_patch(&self, g: &HeightGrid, a: usize, b: usize, t0: f64, t1: f64) -> bool {
        let (ox, oy) = (g.origin + a as f64 * g.step, g.origin + b as f64 * g.step);
        let inv = g.inv_step;
        let f = |t: f64| {
            let tx = (self.x0 + self.dx * t - ox) * inv;
            let ty = (self.y0 + self.dy * t - oy) * inv;
            g.bilinear(a, b, tx, ty) - (self.z0 + self.slope * t)
        };
        let (f0, fm, f1) = (f(t0), f(0.5 * (t0 + t1)), f(t1));
        if f0 > 0.0 || f1 > 0.0 {
            return true;
        }
        // f(s) = f0 + bs + as² on s ∈ [0, 1].
        let qa = 2.0 * (f0 + f1 - 2.0 * fm);
        let qb = f1 - f0 - qa;
        if qa < 0.0 {
            let s = -qb / (2.0 * qa);
            if s > 0.0 && s < 1.0 && f0 + s * (qb + qa * s) > 0.0 {
                return true;
            }
        }
        false
    }
}

/// Lift of a shadow ray's origin above the grid surface.
const SHADOW_BIAS: f64 = 2e-5;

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
}

impl PathTracer for ReliefScene {
    fn trace(&self, px: f64, py: f64, weight: f64, out: &mut Vec<Vertex>) {
        let (x, y) = self.world(px, py);
        let h = height(Dual::x(x), Dual::y(y));
        let n = Vec3::new(-h.dx, -h.dy, 1.0).normalized();
        // The grid's height, so shadow marching starts on its own surface.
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

/// A light direction prepared for marching: horizontal unit direction,
/// rise per unit horizontal distance, and reciprocals.
#[derive(Debug, Clone, Copy)]
pub(super) struct ShadowDir {
    dx: f64,
    dy: f64,
    inv_dx: f64,
    inv_dy: f64,
    slope: f64,
    inv_slope: f64,
    /// The light is (numerically) straight up: no shadows.
    zenith: bool,
}

impl super::Occluder for ReliefScene {
    type Prepared = ShadowDir;

    fn prepare(&self, l: Vec3) -> ShadowDir {
        let lh = (l.x * l.x + l.y * l.y).sqrt();
        let zenith = lh < 1e-9;
        let lh = lh.max(1e-9);
        let (dx, dy, slope) = (l.x / lh, l.y / lh, l.z / lh);
        let inv = |v: f64| if v == 0.0 { f64::INFINITY } else { 1.0 / v };
        ShadowDir {
            dx,
            dy,
            inv_dx: inv(dx),
            inv_dy: inv(dy),
            slope,
            inv_slope: 1.0 / slope,
            zenith,
        }
    }

    fn occluded(&self, l: &ShadowDir, v: &Vertex) -> bool {
        self.march(l, super::to_vec(v.pos))
    }
}

impl ReliefScene {
    /// Whether the ray from `pos` (on the grid surface) towards `l` passes
    /// below the height grid anywhere.
    fn march(&self, l: &ShadowDir, pos: Vec3) -> bool {
        let g = &self.grid;
        let z0 = pos.z + SHADOW_BIAS;
        if l.zenith || z0 >= g.hmax {
            return false; // a height field cannot shadow itself from straight up
        }
        let ray = ShadowRay {
            x0: pos.x,
            y0: pos.y,
            z0,
            dx: l.dx,
            dy: l.dy,
            inv_dx: l.inv_dx,
            inv_dy: l.inv_dy,
            slope: l.slope,
        };
        // The t range inside the grid and below its highest point.
        let mut t_end = (g.hmax - z0) * l.inv_slope;
        let mut t = 0.0f64;
        let (lo, hi) = g.bounds();
        for (o, d, inv) in [(ray.x0, ray.dx, ray.inv_dx), (ray.y0, ray.dy, ray.inv_dy)] {
            if d == 0.0 {
                if o < lo || o > hi {
                    return false;
                }
                continue;
            }
            let (a, b) = ((lo - o) * inv, (hi - o) * inv);
            let (a, b) = if a < b { (a, b) } else { (b, a) };
            t = t.max(a);
            t_end = t_end.min(b);
        }
        if t >= t_end {
            return false;
        }
        // Walk the blocks the ray crosses; inside a block that rises above
        // the ray's entry height walk its cells, skipping those lower than the
        // ray (it only rises) and testing the others exactly.
        let (m, nb) = (g.m as i64, g.nb as i64);
        let bsize = g.step * BLOCK as f64;
        let inv_bsize = 1.0 / bsize;
        let inv_step = g.inv_step;
        let mut blocks = Dda::new(
            &ray,
            t,
            g.origin,
            bsize,
            inv_bsize,
            [0, 0],
            [nb - 1, nb - 1],
        );
        while t < t_end {
            let (bx, by) = (blocks.ix, blocks.iy);
            if bx < 0 || by < 0 || bx >= nb || by >= nb {
                break;
            }
            let t_out = blocks.exit().min(t_end);
            if ray.z0 + ray.slope * t <= g.bmax[(by * nb + bx) as usize] as f64 {
                let b = BLOCK as i64;
                let lo = [bx * b, by * b];
                let hi = [(bx * b + b - 1).min(m - 1), (by * b + b - 1).min(m - 1)];
                let mut cells = Dda::new(&ray, t, g.origin, g.step, inv_step, lo, hi);
                let mut tc = t;
                loop {
                    let (cx, cy) = (cells.ix, cells.iy);
                    if cx < lo[0] || cy < lo[1] || cx > hi[0] || cy > hi[1] {
                        break;
                    }
                    let tc_out = cells.exit().min(t_out).max(tc);
                    let k = (cy * m + cx) as usize;
                    if ray.z0 + ray.slope * tc <= g.cmax[k] as f64
                        && ray.below_patch(g, cx as usize, cy as usize, tc, tc_out)
                    {
                        return true;
                    }
                    if tc_out >= t_out {
                        break;
                    }
                    tc = tc_out;
                    cells.advance();
                }
            }
            t = blocks.exit();
            blocks.advance();
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute force: samples the ray every step/8 until it clears the grid.
    fn reference_march(g: &HeightGrid, l: &ShadowDir, pos: Vec3) -> bool {
        let z0 = pos.z + SHADOW_BIAS;
        if l.zenith {
            return false;
        }
        let dt = g.step / 8.0;
        let mut t = dt;
        while z0 + l.slope * t < g.hmax && t < 4.0 {
            if z0 + l.slope * t < g.at(pos.x + l.dx * t, pos.y + l.dy * t) {
                return true;
            }
            t += dt;
        }
        false
    }

    #[test]
    fn exact_march_agrees_with_brute_force() {
        use crate::render::Occluder;
        let scene = ReliefScene::new(48, 36);
        let mut verts = Vec::new();
        for j in 0..36 {
            for i in 0..48 {
                scene.trace(i as f64 + 0.3, j as f64 + 0.6, 1.0, &mut verts);
            }
        }
        let (mut both, mut exact_only, mut pairs) = (0, 0, 0);
        for k in 0..40 {
            let e = (2.0 + 60.0 * (k as f64 / 39.0).powi(2)).to_radians();
            let a = (k as f64 * 137.5).to_radians();
            let l = scene.prepare(Vec3::new(e.cos() * a.cos(), e.cos() * a.sin(), e.sin()));
            for v in &verts {
                let p = crate::render::to_vec(v.pos);
                let (exact, brute) = (scene.march(&l, p), reference_march(&scene.grid, &l, p));
                assert!(
                    exact || !brute,
                    "brute force finds a blocker the march missed at {p:?}"
                );
                both += usize::from(exact && brute);
                exact_only += usize::from(exact && !brute);
                pairs += 1;
            }
        }
        assert!(both > pairs / 50, "{both} of {pairs} blocked");
        assert!(
            exact_only * 200 < pairs,
            "{exact_only} of {pairs} only found exactly"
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
