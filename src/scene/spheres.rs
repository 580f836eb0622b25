//! The `spheres` scene: objects of several materials on a checkered ground,
//! after Figure 1 of Olsson, Hast and Ynnerman (2005).
//!
//! Ground: the plane z = 0, unit checks of two grey albedos (box-filtered by
//! the sample footprint so the distance does not alias). Materials: diffuse,
//! glossy (diffuse + normalized Blinn-Phong lobe), mirror metal (perfect
//! reflection, up to [`MAX_BOUNCES`] bounces, sky black, plus a faint sharp
//! lobe so the light's highlight shows) and a procedurally checked sphere.
//! Camera: perspective, eye (0, −6, 3.5) looking at (0, 0, 0.6), vertical
//! field of view 40° at 4:3 (widened for narrower images so the objects stay
//! in frame), image x to the right.

use super::{PathTracer, Vertex};
use crate::vec3::Vec3;

/// Mirror reflections followed after the primary hit.
pub(super) const MAX_BOUNCES: usize = 3;

/// Offset of secondary and shadow ray origins along the normal.
pub(super) const EPS: f64 = 1e-4;

/// RGB triple.
pub(super) type Rgb = [f64; 3];

/// What a surface is made of.
#[derive(Debug, Clone, Copy)]
pub(super) enum Material {
    /// Lambertian.
    Diffuse(Rgb),
    /// Lambertian plus a normalized Blinn-Phong lobe.
    Glossy { albedo: Rgb, ks: Rgb, exponent: f64 },
    /// Perfect mirror of reflectance `mirror`, plus a faint sharp lobe.
    Metal { mirror: Rgb, ks: Rgb, exponent: f64 },
    /// Lambertian with checks of `a` and `b` in the object's spherical
    /// coordinates (`bands` in polar angle, `2·bands` in azimuth).
    Checks { a: Rgb, b: Rgb, bands: f64 },
    /// The checkered ground.
    Ground,
}

/// The resolved BRDF at a hit point.
pub(super) struct Surface {
    /// Diffuse albedo.
    pub(super) albedo: Rgb,
    /// Specular reflectance of the normalized Blinn-Phong lobe.
    pub(super) ks: Rgb,
    /// Its exponent (0: no lobe).
    pub(super) exponent: f64,
    /// Reflectance of the perfect mirror reflection.
    pub(super) mirror: Rgb,
}

impl Surface {
    /// A Lambertian surface.
    fn plain(albedo: Rgb) -> Surface {
        Surface {
            albedo,
            ks: [0.0; 3],
            exponent: 0.0,
            mirror: [0.0; 3],
        }
    }
}

impl Material {
    /// The BRDF of the material where it has no texture: exact for
    /// `Diffuse`, `Glossy` and `Metal`; the textured `Checks` and `Ground`
    /// give their first (light) colour (their texture needs the hit point:
    /// [`SpheresScene`]'s `surface`).
    pub(super) fn untextured(self) -> Surface {
        match self {
            Material::Diffuse(a) => Surface::plain(a),
            Material::Glossy {
                albedo,
                ks,
                exponent,
            } => Surface {
                albedo,
                ks,
                exponent,
                mirror: [0.0; 3],
            },
            Material::Metal {
                mirror,
                ks,
                exponent,
            } => Surface {
                albedo: [0.0; 3],
                ks,
                exponent,
                mirror,
            },
            Material::Checks { a, .. } => Surface::plain(a),
            Material::Ground => Surface::plain(GROUND_LIGHT),
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Sphere {
    center: Vec3,
    radius: f64,
    material: Material,
}

/// A box rotated about +z.
#[derive(Debug, Clone, Copy)]
pub(super) struct OrientedBox {
    /// Centre.
    pub(super) center: Vec3,
    /// Half the extents along the box's own axes.
    pub(super) half: Vec3,
    /// Cosine and sine of the rotation about +z.
    cos: f64,
    sin: f64,
    /// What it is made of.
    pub(super) material: Material,
}

impl OrientedBox {
    /// The box of half extents `half` centred at `center`, turned by `angle`
    /// radians about +z.
    pub(super) fn new(center: Vec3, half: Vec3, angle: f64, material: Material) -> OrientedBox {
        OrientedBox {
            center,
            half,
            cos: angle.cos(),
            sin: angle.sin(),
            material,
        }
    }
    /// Whether the world point (x, y, any z) lies inside the box's
    /// footprint as seen from above.
    pub(super) fn covers_xy(&self, x: f64, y: f64) -> bool {
        let l = self.local_dir(Vec3::new(x - self.center.x, y - self.center.y, 0.0));
        l.x.abs() <= self.half.x && l.y.abs() <= self.half.y
    }
    fn local_dir(&self, v: Vec3) -> Vec3 {
        Vec3::new(
            self.cos * v.x + self.sin * v.y,
            -self.sin * v.x + self.cos * v.y,
            v.z,
        )
    }
    fn world_dir(&self, v: Vec3) -> Vec3 {
        Vec3::new(
            self.cos * v.x - self.sin * v.y,
            self.sin * v.x + self.cos * v.y,
            v.z,
        )
    }
    /// Entry distance and local entry axis (0..3) of the ray, if it enters
    /// beyond `tmin`.
    fn hit(&self, o: Vec3, d: Vec3, tmin: f64) -> Option<(f64, usize, f64)> {
        let o = self.local_dir(o - self.center).to_array();
        let d = self.local_dir(d).to_array();
        let h = self.half.to_array();
        let mut tnear = f64::NEG_INFINITY;
        let mut tfar = f64::INFINITY;
        let mut axis = 0;
        let mut sign = 1.0;
        for k in 0..3 {
            if d[k] == 0.0 {
                if o[k].abs() > h[k] {
                    return None;
                }
                continue;
            }
            let inv = 1.0 / d[k];
            let (t0, t1) = ((-h[k] - o[k]) * inv, (h[k] - o[k]) * inv);
            let (a, b) = if t0 < t1 { (t0, t1) } else { (t1, t0) };
            if a > tnear {
                tnear = a;
                axis = k;
                sign = -d[k].signum();
            }
            tfar = tfar.min(b);
        }
        if tnear > tfar || tnear < tmin {
            return None;
        }
        Some((tnear, axis, sign))
    }
}

/// Distance to the nearer intersection of a ray with a sphere beyond `tmin`.
#[inline]
fn sphere_hit(s: &Sphere, o: Vec3, d: Vec3, tmin: f64) -> Option<f64> {
    let oc = o - s.center;
    let b = oc.dot(d);
    let c = oc.dot(oc) - s.radius * s.radius;
    if c > 0.0 && b > 0.0 {
        return None;
    }
    let disc = b * b - c;
    if disc < 0.0 {
        return None;
    }
    let q = disc.sqrt();
    let t = -b - q;
    if t >= tmin {
        return Some(t);
    }
    let t = -b + q;
    (t >= tmin).then_some(t)
}

/// What a camera or mirror ray hit.
enum Hit {
    Sphere(usize),
    Box(usize, usize, f64),
    Ground,
}

/// The perspective camera.
#[derive(Debug, Clone, Copy)]
struct Camera {
    eye: Vec3,
    forward: Vec3,
    right: Vec3,
    up: Vec3,
    tan_half_w: f64,
    tan_half_h: f64,
    width: f64,
    height: f64,
}

impl Camera {
    fn new(width: usize, height: usize) -> Camera {
        let eye = Vec3::new(0.0, -6.0, 3.5);
        let target = Vec3::new(0.0, 0.0, 0.6);
        let forward = (target - eye).normalized();
        let right = forward.cross(Vec3::new(0.0, 0.0, 1.0)).normalized();
        let up = right.cross(forward);
        let aspect = width as f64 / height as f64;
        let base = (20.0f64).to_radians().tan();
        // Keep at least the 4:3 view's horizontal extent on narrow images.
        let tan_half_h = base.max(base * (4.0 / 3.0) / aspect);
        Camera {
            eye,
            forward,
            right,
            up,
            tan_half_w: tan_half_h * aspect,
            tan_half_h,
            width: width as f64,
            height: height as f64,
        }
    }

    /// Unit ray direction through image point (`px`, `py`) in pixels.
    fn ray(&self, px: f64, py: f64) -> Vec3 {
        let x = (2.0 * px / self.width - 1.0) * self.tan_half_w;
        let y = (1.0 - 2.0 * py / self.height) * self.tan_half_h;
        (self.forward + self.right * x + self.up * y).normalized()
    }

    /// Image point (pixels) of world point `p`, if in front of the camera.
    #[cfg(test)]
    fn project(&self, p: Vec3) -> Option<(f64, f64)> {
        let v = p - self.eye;
        let z = v.dot(self.forward);
        if z <= 0.0 {
            return None;
        }
        let x = v.dot(self.right) / z / self.tan_half_w;
        let y = v.dot(self.up) / z / self.tan_half_h;
        Some(((x + 1.0) * 0.5 * self.width, (1.0 - y) * 0.5 * self.height))
    }
}

/// The `spheres` scene.
#[derive(Debug, Clone)]
pub(super) struct SpheresScene {
    spheres: Vec<Sphere>,
    /// Centres and squared radii, compact for shadow rays.
    shadow_spheres: Vec<(Vec3, f64)>,
    boxes: Vec<OrientedBox>,
    camera: Camera,
    /// Angular spacing of sub-samples (radians), for the ground's filter.
    sample_angle: f64,
}

/// Ground check albedos.
const GROUND_LIGHT: Rgb = [0.75, 0.73, 0.70];
const GROUND_DARK: Rgb = [0.18, 0.18, 0.19];

impl SpheresScene {
    /// The scene for an image of `width` × `height` pixels.
    pub(super) fn new(width: usize, height: usize) -> SpheresScene {
        let sphere = |x, y, r, material| Sphere {
            center: Vec3::new(x, y, r),
            radius: r,
            material,
        };
        let spheres = vec![
            // Large chrome mirror ball, centre back.
            sphere(
                0.1,
                0.7,
                1.0,
                Material::Metal {
                    mirror: [0.9, 0.9, 0.92],
                    ks: [0.06, 0.06, 0.06],
                    exponent: 300.0,
                },
            ),
            // Red glossy ball, left.
            sphere(
                -1.95,
                0.35,
                0.7,
                Material::Glossy {
                    albedo: [0.65, 0.07, 0.05],
                    ks: [0.25, 0.25, 0.25],
                    exponent: 60.0,
                },
            ),
            // Green diffuse ball, right.
            sphere(1.95, 0.9, 0.65, Material::Diffuse([0.12, 0.55, 0.18])),
            // Textured (checked) ball, front left.
            sphere(
                -0.95,
                -1.25,
                0.5,
                Material::Checks {
                    a: [0.85, 0.82, 0.75],
                    b: [0.08, 0.12, 0.45],
                    bands: 4.0,
                },
            ),
            // Gold mirror ball, front right.
            sphere(
                1.0,
                -1.05,
                0.45,
                Material::Metal {
                    mirror: [0.95, 0.72, 0.32],
                    ks: [0.08, 0.06, 0.03],
                    exponent: 200.0,
                },
            ),
            // Small blue glossy ball, front centre.
            sphere(
                0.05,
                -1.9,
                0.3,
                Material::Glossy {
                    albedo: [0.08, 0.15, 0.6],
                    ks: [0.4, 0.4, 0.4],
                    exponent: 250.0,
                },
            ),
            // Small yellow glossy ball, far right.
            sphere(
                2.45,
                -0.6,
                0.32,
                Material::Glossy {
                    albedo: [0.7, 0.55, 0.08],
                    ks: [0.15, 0.15, 0.15],
                    exponent: 30.0,
                },
            ),
        ];
        let boxes = vec![OrientedBox::new(
            Vec3::new(-1.5, 2.3, 0.55),
            Vec3::new(0.5, 0.5, 0.55),
            30f64.to_radians(),
            Material::Diffuse([0.75, 0.7, 0.55]),
        )];
        let camera = Camera::new(width, height);
        SpheresScene {
            shadow_spheres: spheres
                .iter()
                .map(|s| (s.center, s.radius * s.radius))
                .collect(),
            spheres,
            boxes,
            sample_angle: camera.tan_half_h / height as f64,
            camera,
        }
    }

    /// The nearest hit beyond `tmin`: distance and what.
    fn intersect(&self, o: Vec3, d: Vec3, tmin: f64) -> Option<(f64, Hit)> {
        let mut best: Option<(f64, Hit)> = None;
        let closer = |t: f64, best: &Option<(f64, Hit)>| best.as_ref().is_none_or(|b| t < b.0);
        for (k, s) in self.spheres.iter().enumerate() {
            if let Some(t) = sphere_hit(s, o, d, tmin)
                && closer(t, &best)
            {
                best = Some((t, Hit::Sphere(k)));
            }
        }
        for (k, b) in self.boxes.iter().enumerate() {
            if let Some((t, axis, sign)) = b.hit(o, d, tmin)
                && closer(t, &best)
            {
                best = Some((t, Hit::Box(k, axis, sign)));
            }
        }
        if d.z < 0.0 && o.z > 0.0 {
            let t = -o.z / d.z;
            if t >= tmin && closer(t, &best) {
                best = Some((t, Hit::Ground));
            }
        }
        best
    }

    /// The BRDF of `material` at point `p` with normal `n`; `local` is the
    /// unit vector from the object's centre (for textures); `dir` the
    /// incoming ray and `dist` the path length so far (for the ground filter).
    fn surface(&self, material: Material, p: Vec3, local: Vec3, dir: Vec3, dist: f64) -> Surface {
        let plain = Surface::plain;
        match material {
            Material::Diffuse(_) | Material::Glossy { .. } | Material::Metal { .. } => {
                material.untextured()
            }
            Material::Checks { a, b, bands } => {
                // Tilt the texture's pole so the checks read as on a sphere.
                let (c, s) = (0.8f64, 0.6f64);
                let q = Vec3::new(
                    local.x,
                    c * local.y - s * local.z,
                    s * local.y + c * local.z,
                );
                let theta = q.z.clamp(-1.0, 1.0).acos() / std::f64::consts::PI * bands;
                let phi = q.y.atan2(q.x) / std::f64::consts::PI * bands;
                let odd = (theta.floor() as i64 + phi.floor() as i64).rem_euclid(2) == 1;
                plain(if odd { b } else { a })
            }
            Material::Ground => {
                // Sample footprint on the ground: stretched along the ray's
                // horizontal direction by 1/cos(incidence).
                let cos = (-dir.z).max(1e-3);
                let across = dist * self.sample_angle;
                let along = across / cos;
                let hl = (dir.x * dir.x + dir.y * dir.y).sqrt().max(1e-12);
                let (hx, hy) = (dir.x / hl, dir.y / hl);
                let wx = ((along * hx).powi(2) + (across * hy).powi(2)).sqrt();
                let wy = ((along * hy).powi(2) + (across * hx).powi(2)).sqrt();
                let f = 0.5 + 0.5 * filtered_square(p.x, wx) * filtered_square(p.y, wy);
                let mut albedo = [0.0; 3];
                for k in 0..3 {
                    albedo[k] = GROUND_DARK[k] + (GROUND_LIGHT[k] - GROUND_DARK[k]) * f;
                }
                plain(albedo)
            }
        }
    }

    /// Image point of a world point (tests).
    #[cfg(test)]
    pub(super) fn project(&self, p: Vec3) -> Option<(f64, f64)> {
        self.camera.project(p)
    }

    /// Centres and radii of the spheres (tests).
    #[cfg(test)]
    pub(super) fn sphere_list(&self) -> Vec<(Vec3, f64)> {
        self.spheres.iter().map(|s| (s.center, s.radius)).collect()
    }
}

/// The unit square wave (+1 on [0, 1), −1 on [1, 2), period 2) box-filtered
/// over width `w` centred at `x`.
pub(super) fn filtered_square(x: f64, w: f64) -> f64 {
    // Integral of the square wave: a triangle wave.
    let tri = |x: f64| {
        let f = (x * 0.5).rem_euclid(1.0);
        1.0 - (1.0 - 2.0 * f).abs()
    };
    if w < 1e-9 {
        return if x.rem_euclid(2.0) < 1.0 { 1.0 } else { -1.0 };
    }
    (tri(x + 0.5 * w) - tri(x - 0.5 * w)) / w
}

impl PathTracer for SpheresScene {
    fn trace(&self, px: f64, py: f64, weight: f64, out: &mut Vec<Vertex>) {
        let mut o = self.camera.eye;
        let mut d = self.camera.ray(px, py);
        let mut throughput = [weight; 3];
        let mut dist = 0.0;
        for depth in 0..=MAX_BOUNCES {
            let tmin = if depth == 0 { 0.0 } else { EPS };
            let Some((t, hit)) = self.intersect(o, d, tmin) else {
                return; // the sky is black
            };
            let p = o + d * t;
            dist += t;
            let (n, material, local) = match hit {
                Hit::Sphere(k) => {
                    let s = &self.spheres[k];
                    let n = (p - s.center) / s.radius;
                    (n.normalized(), s.material, n)
                }
                Hit::Box(k, axis, sign) => {
                    let b = &self.boxes[k];
                    let mut a = [0.0; 3];
                    a[axis] = sign;
                    let n = b.world_dir(Vec3::from_array(a));
                    (n, b.material, n)
                }
                Hit::Ground => (Vec3::new(0.0, 0.0, 1.0), Material::Ground, Vec3::default()),
            };
            let s = self.surface(material, p, local, d, dist);
            let v = Vertex::new(p, n, -d, s.albedo, s.ks, s.exponent, throughput);
            if !v.is_black() {
                out.push(v);
            }
            if s.mirror == [0.0; 3] || depth == MAX_BOUNCES {
                return;
            }
            for (t, m) in throughput.iter_mut().zip(s.mirror) {
                *t *= m;
            }
            o = p + n * EPS;
            d = d.reflect(n).normalized();
        }
    }
}

impl super::Occluder for SpheresScene {
    type Prepared = Vec3;
    fn prepare(&self, light: Vec3) -> Vec3 {
        light
    }
    #[inline]
    fn occluded(&self, &light: &Vec3, v: &Vertex) -> bool {
        shadow_ray_blocked(&self.shadow_spheres, &self.boxes, v, light)
    }
}

/// Whether the shadow ray from vertex `v` (its position moved [`EPS`] along
/// its normal) towards the unit direction `light` meets one of `spheres`
/// (centres and squared radii) or `boxes`.
#[inline]
pub(super) fn shadow_ray_blocked(
    spheres: &[(Vec3, f64)],
    boxes: &[OrientedBox],
    v: &Vertex,
    light: Vec3,
) -> bool {
    let o = super::to_vec(v.pos) + super::to_vec(v.normal) * EPS;
    // The ray o + t·l (t > 0) meets the sphere iff the centre lies ahead
    // and within one radius of the ray's line.
    spheres.iter().any(|&(c, r2)| {
        let oc = c - o;
        let b = oc.dot(light);
        b > 0.0 && oc.dot(oc) - b * b < r2
    }) || boxes.iter().any(|b| {
        // Bounding sphere first: most shadow rays miss the box by far.
        let oc = b.center - o;
        let t = oc.dot(light);
        let r2 = b.half.dot(b.half);
        (t > 0.0 || oc.dot(oc) <= r2) && oc.dot(oc) - t * t <= r2 && b.hit(o, light, 0.0).is_some()
    })
}
