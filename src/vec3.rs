//! A small 3-vector of f64 for directions and ray tracing.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// A 3-vector (x, y, z) in the project frame (+z is the hemisphere's pole).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Vec3 {
    /// x component.
    pub x: f64,
    /// y component.
    pub y: f64,
    /// z component.
    pub z: f64,
}

impl Vec3 {
    /// A vector from its components.
    #[inline]
    pub const fn new(x: f64, y: f64, z: f64) -> Self {
        Vec3 { x, y, z }
    }
    /// Dot product.
    #[inline]
    pub fn dot(self, o: Vec3) -> f64 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }
    /// Cross product.
    #[inline]
    pub fn cross(self, o: Vec3) -> Vec3 {
        Vec3::new(
            self.y * o.z - self.z * o.y,
            self.z * o.x - self.x * o.z,
            self.x * o.y - self.y * o.x,
        )
    }
    /// Euclidean length.
    #[inline]
    pub fn length(self) -> f64 {
        self.dot(self).sqrt()
    }
    /// This vector scaled to unit length (unchanged if zero).
    #[inline]
    pub fn normalized(self) -> Vec3 {
        let l = self.length();
        if l > 0.0 { self / l } else { self }
    }
    /// Components as an array.
    #[inline]
    pub fn to_array(self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }
    /// A vector from an array.
    #[inline]
    pub fn from_array(a: [f64; 3]) -> Vec3 {
        Vec3::new(a[0], a[1], a[2])
    }
    /// Reflection of this (incoming) vector about unit normal `n`.
    #[inline]
    pub fn reflect(self, n: Vec3) -> Vec3 {
        self - n * (2.0 * self.dot(n))
    }
}

impl Add for Vec3 {
    type Output = Vec3;
    #[inline]
    fn add(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}
impl Sub for Vec3 {
    type Output = Vec3;
    #[inline]
    fn sub(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}
impl Mul<f64> for Vec3 {
    type Output = Vec3;
    #[inline]
    fn mul(self, s: f64) -> Vec3 {
        Vec3::new(self.x * s, self.y * s, self.z * s)
    }
}
impl Div<f64> for Vec3 {
    type Output = Vec3;
    #[inline]
    fn div(self, s: f64) -> Vec3 {
        Vec3::new(self.x / s, self.y / s, self.z / s)
    }
}
impl Neg for Vec3 {
    type Output = Vec3;
    #[inline]
    fn neg(self) -> Vec3 {
        Vec3::new(-self.x, -self.y, -self.z)
    }
}

/// The comma-separated numbers of `s` (command lines, light specs); the
/// error quotes the first that is not one.
pub fn parse_numbers(s: &str) -> Result<Vec<f64>, String> {
    s.split(',')
        .map(|t| {
            t.trim()
                .parse::<f64>()
                .map_err(|_| format!("{} is not a number", crate::error::quote(t)))
        })
        .collect()
}

/// `x,y,z` as a unit direction; the error says what is wrong with the text
/// (not three numbers, not finite, a zero vector).
pub fn parse_direction(s: &str) -> Result<[f64; 3], String> {
    let quoted = || crate::error::quote(s);
    let v = parse_numbers(s)?;
    let [x, y, z] = v[..] else {
        return Err(format!("{}: give three numbers x,y,z", quoted()));
    };
    if v.iter().any(|x| !x.is_finite()) {
        return Err(format!("{}: give three finite numbers x,y,z", quoted()));
    }
    unit_direction([x, y, z], 1e-9).ok_or_else(|| {
        format!(
            "{} is a zero vector: give the direction towards the light",
            quoted()
        )
    })
}

/// `v` scaled to unit length, robust to huge or tiny components (scaled by
/// the largest magnitude first, so `1e200, 1e200, 1e200` does not overflow
/// to an infinite length). `None` when `v` is not finite or shorter than
/// `min_norm`.
pub fn unit_direction(v: [f64; 3], min_norm: f64) -> Option<[f64; 3]> {
    if v.iter().any(|x| !x.is_finite()) {
        return None;
    }
    let big = v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    if big < min_norm || big == 0.0 {
        return None;
    }
    let s = [v[0] / big, v[1] / big, v[2] / big];
    let n = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
    if n * big < min_norm {
        return None;
    }
    Some([s[0] / n, s[1] / n, s[2] / n])
}

#[cfg(test)]
mod unit_direction_tests {
    use super::unit_direction;

    #[test]
    fn huge_tiny_and_bad_vectors() {
        let d = unit_direction([1e200, 1e200, 1e200], 1e-6).unwrap();
        assert!((d[0] - 1.0 / 3f64.sqrt()).abs() < 1e-12);
        assert!(unit_direction([1e-300, 0.0, 0.0], 1e-6).is_none());
        assert!(unit_direction([0.0; 3], 1e-6).is_none());
        assert!(unit_direction([f64::NAN, 0.0, 1.0], 1e-6).is_none());
        assert!(unit_direction([f64::INFINITY, 0.0, 1.0], 1e-6).is_none());
        assert_eq!(unit_direction([0.0, 0.0, 2.0], 1e-6), Some([0.0, 0.0, 1.0]));
    }
}
