//! The `tabletop` scene: a few objects standing on a flat matte table, seen
//! from straight above with an orthographic camera, like a subject under an
//! RTI dome — with what the `relief` coin lacks: hard cast shadows that run
//! far under low lights, a sharp specular highlight and a textured area.
//!
//! Units and frame as in `relief`: half the image's shorter side is 1;
//! image x = +x (right), image y = +y (up), the camera looks down −z, the
//! table is the plane z = 0. On the table (a 4:3 image spans x ∈ ±4/3,
//! y ∈ ±1):
//!
//! - a red glossy ball (diffuse plus a sharp normalized Blinn-Phong lobe),
//!   upper left;
//! - a tall ivory pillar (a vertical cylinder, 0.75 high), upper middle;
//! - a tall wooden block (a box turned 20°, 0.6 high), right;
//! - a thin satin-steel disc (metal: a lobe and no diffuse part), lower
//!   middle; its mirror reflection sees the black sky straight above, so
//!   no bounce is traced;
//! - a printed card lying flat (checks of cream and navy), lower left.
//!
//! Shadow rays are exact (analytic spheres, boxes and cylinders), shared
//! with the `spheres` scene; materials are those of `spheres`.

use super::spheres::{self, Material, OrientedBox, Rgb};
use super::{PathTracer, Vertex};
use crate::vec3::Vec3;

/// Diffuse albedo of the table.
pub(super) const TABLE_ALBEDO: Rgb = [0.45, 0.43, 0.40];
/// The card's two check albedos and the check size.
const CARD_LIGHT: Rgb = [0.82, 0.80, 0.72];
const CARD_DARK: Rgb = [0.08, 0.12, 0.40];
const CARD_CHECK: f64 = 0.125;
/// The card's extent: x and y ranges.
const CARD: [(f64, f64); 2] = [(-0.95, -0.25), (-0.875, -0.25)];

/// The glossy ball: centre (x, y), radius (it rests on the table).
pub(super) const BALL: (f64, f64, f64) = (-0.45, 0.35, 0.28);
const BALL_MATERIAL: Material = Material::Glossy {
    albedo: [0.55, 0.06, 0.05],
    ks: [0.45, 0.45, 0.45],
    exponent: 200.0,
};

/// A vertical cylinder standing on the table.
#[derive(Debug, Clone, Copy)]
struct Cylinder {
    x: f64,
    y: f64,
    radius: f64,
    /// Height of its flat top.
    top: f64,
    material: Material,
}

impl Cylinder {
    /// Whether the ray o + t·d meets the cylinder for some t > 0.
    #[inline]
    fn blocks(&self, o: Vec3, d: Vec3) -> bool {
        // Where the ray lies between the table and the top...
        let (mut t0, mut t1) = if d.z.abs() < 1e-12 {
            if o.z < 0.0 || o.z > self.top {
                return false;
            }
            (0.0, f64::INFINITY)
        } else {
            let (a, b) = (-o.z / d.z, (self.top - o.z) / d.z);
            (a.min(b).max(0.0), a.max(b))
        };
        // ... and within the radius of the axis.
        let (ox, oy) = (o.x - self.x, o.y - self.y);
        let a = d.x * d.x + d.y * d.y;
        let c = ox * ox + oy * oy - self.radius * self.radius;
        if a < 1e-24 {
            if c > 0.0 {
                return false;
            }
        } else {
            let b = ox * d.x + oy * d.y;
            let disc = b * b - a * c;
            if disc < 0.0 {
                return false;
            }
            let q = disc.sqrt();
            t0 = t0.max((-b - q) / a);
            t1 = t1.min((-b + q) / a);
        }
        t0 < t1 && t1 > 0.0
    }
}

/// The `tabletop` scene.
#[derive(Debug, Clone)]
pub(super) struct TabletopScene {
    /// World units per pixel.
    pixel: f64,
    width: f64,
    height: f64,
    /// The ball's centre and squared radius, for shadow rays.
    balls: [(Vec3, f64); 1],
    boxes: [OrientedBox; 1],
    cylinders: [Cylinder; 2],
}

impl TabletopScene {
    /// The scene for an image of `width` × `height` pixels.
    pub(super) fn new(width: usize, height: usize) -> TabletopScene {
        let (bx, by, br) = BALL;
        TabletopScene {
            pixel: 2.0 / width.min(height) as f64,
            width: width as f64,
            height: height as f64,
            balls: [(Vec3::new(bx, by, br), br * br)],
            boxes: [OrientedBox::new(
                Vec3::new(0.7, -0.05, 0.3),
                Vec3::new(0.1, 0.2, 0.3),
                20f64.to_radians(),
                Material::Diffuse([0.50, 0.31, 0.15]),
            )],
            cylinders: [
                // The pillar.
                Cylinder {
                    x: 0.3,
                    y: 0.55,
                    radius: 0.11,
                    top: 0.75,
                    material: Material::Diffuse([0.78, 0.75, 0.68]),
                },
                // The steel disc.
                Cylinder {
                    x: 0.25,
                    y: -0.5,
                    radius: 0.22,
                    top: 0.02,
                    material: Material::Metal {
                        mirror: [0.6, 0.6, 0.62],
                        ks: [0.5, 0.5, 0.52],
                        exponent: 40.0,
                    },
                },
            ],
        }
    }

    /// World (x, y) of image point (`px`, `py`) in pixels.
    pub(super) fn world(&self, px: f64, py: f64) -> (f64, f64) {
        (
            (px - 0.5 * self.width) * self.pixel,
            (0.5 * self.height - py) * self.pixel,
        )
    }

    /// The pixel holding the world point (x, y) on the table (tests).
    #[cfg(test)]
    pub(super) fn pixel_of(&self, x: f64, y: f64) -> (usize, usize) {
        (
            (x / self.pixel + 0.5 * self.width).floor() as usize,
            (0.5 * self.height - y / self.pixel).floor() as usize,
        )
    }

    /// Albedo of the table (or the card on it) at (x, y).
    fn table_albedo(&self, x: f64, y: f64) -> Rgb {
        let [(x0, x1), (y0, y1)] = CARD;
        if !(x >= x0 && x <= x1 && y >= y0 && y <= y1) {
            return TABLE_ALBEDO;
        }
        // Checks box-filtered over the sub-sample spacing (half a pixel).
        let w = 0.5 * self.pixel / CARD_CHECK;
        let f = 0.5
            + 0.5
                * spheres::filtered_square((x - x0) / CARD_CHECK, w)
                * spheres::filtered_square((y - y0) / CARD_CHECK, w);
        let mut albedo = [0.0; 3];
        for k in 0..3 {
            albedo[k] = CARD_DARK[k] + (CARD_LIGHT[k] - CARD_DARK[k]) * f;
        }
        albedo
    }
}

impl PathTracer for TabletopScene {
    fn trace(&self, px: f64, py: f64, weight: f64, out: &mut Vec<Vertex>) {
        let (x, y) = self.world(px, py);
        let up = Vec3::new(0.0, 0.0, 1.0);
        // The highest surface under the camera ray (the objects do not
        // overlap as seen from above).
        let (mut z, mut normal, mut material) = (0.0, up, None);
        let (c, r2) = self.balls[0];
        let d2 = (x - c.x).powi(2) + (y - c.y).powi(2);
        if d2 < r2 {
            z = c.z + (r2 - d2).sqrt();
            normal = (Vec3::new(x, y, z) - c).normalized();
            material = Some(BALL_MATERIAL);
        }
        for b in &self.boxes {
            let top = b.center.z + b.half.z;
            if top > z && b.covers_xy(x, y) {
                (z, normal, material) = (top, up, Some(b.material));
            }
        }
        for cy in &self.cylinders {
            let d2 = (x - cy.x).powi(2) + (y - cy.y).powi(2);
            if cy.top > z && d2 < cy.radius * cy.radius {
                (z, normal, material) = (cy.top, up, Some(cy.material));
            }
        }
        let s = match material {
            Some(m) => m.untextured(),
            None => Material::Diffuse(self.table_albedo(x, y)).untextured(),
        };
        let v = Vertex::new(
            Vec3::new(x, y, z),
            normal,
            up,
            s.albedo,
            s.ks,
            s.exponent,
            [weight; 3],
        );
        if !v.is_black() {
            out.push(v);
        }
    }
}

impl super::Occluder for TabletopScene {
    type Prepared = Vec3;
    fn prepare(&self, light: Vec3) -> Vec3 {
        light
    }
    #[inline]
    fn occluded(&self, &light: &Vec3, v: &Vertex) -> bool {
        if spheres::shadow_ray_blocked(&self.balls, &self.boxes, v, light) {
            return true;
        }
        let o = super::to_vec(v.pos) + super::to_vec(v.normal) * spheres::EPS;
        self.cylinders.iter().any(|c| c.blocks(o, light))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cylinder_blocks_rays_through_it_only() {
        let c = Cylinder {
            x: 0.0,
            y: 0.0,
            radius: 0.1,
            top: 0.5,
            material: Material::Diffuse([0.5; 3]),
        };
        let e = 10f64.to_radians();
        let towards_x = Vec3::new(e.cos(), 0.0, e.sin());
        // From the table left of it, towards +x: through it, or over it when
        // far enough that the ray has risen above its top.
        assert!(c.blocks(Vec3::new(-1.0, 0.0, 0.0), towards_x));
        assert!(c.blocks(Vec3::new(-2.5, 0.05, 0.0), towards_x));
        assert!(!c.blocks(Vec3::new(-3.5, 0.0, 0.0), towards_x));
        // Beside it, or on the far side.
        assert!(!c.blocks(Vec3::new(-1.0, 0.12, 0.0), towards_x));
        assert!(!c.blocks(Vec3::new(0.5, 0.0, 0.0), towards_x));
        // Straight up: only from under it; its own top is not blocked.
        let up = Vec3::new(0.0, 0.0, 1.0);
        assert!(c.blocks(Vec3::new(0.05, 0.0, 0.0), up));
        assert!(!c.blocks(Vec3::new(0.2, 0.0, 0.0), up));
        assert!(!c.blocks(Vec3::new(0.0, 0.0, 0.5 + 1e-4), towards_x));
        // Horizontal rays at a height within it.
        let flat = Vec3::new(1.0, 0.0, 0.0);
        assert!(c.blocks(Vec3::new(-1.0, 0.0, 0.2), flat));
        assert!(!c.blocks(Vec3::new(-1.0, 0.0, 0.6), flat));
    }

    #[test]
    fn objects_are_in_frame_and_apart() {
        // Every object lies within x, y ∈ ±0.95 (inside a square image too).
        let s = TabletopScene::new(40, 40);
        let (bx, by, br) = BALL;
        assert!(bx.abs() + br < 0.95 && by.abs() + br < 0.95);
        for c in &s.cylinders {
            assert!(c.x.abs() + c.radius < 0.95 && c.y.abs() + c.radius < 0.95);
        }
        let b = &s.boxes[0];
        let reach = (b.half.x * b.half.x + b.half.y * b.half.y).sqrt();
        assert!(b.center.x.abs() + reach < 0.95 && b.center.y.abs() + reach < 0.95);
    }
}
