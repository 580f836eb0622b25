//! Forward-mode dual numbers in two variables: a value with its exact partial
//! derivatives ∂/∂x and ∂/∂y, so a height field written once gives both its
//! heights and its analytic gradient (hence normals).

use std::ops::{Add, Mul, Neg, Sub};

/// A value `v` with partial derivatives `dx`, `dy`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Dual {
    /// The value.
    pub v: f64,
    /// ∂v/∂x.
    pub dx: f64,
    /// ∂v/∂y.
    pub dy: f64,
}

impl Dual {
    /// A constant.
    pub const fn c(v: f64) -> Dual {
        Dual {
            v,
            dx: 0.0,
            dy: 0.0,
        }
    }
    /// The variable x at value `v`.
    pub const fn x(v: f64) -> Dual {
        Dual {
            v,
            dx: 1.0,
            dy: 0.0,
        }
    }
    /// The variable y at value `v`.
    pub const fn y(v: f64) -> Dual {
        Dual {
            v,
            dx: 0.0,
            dy: 1.0,
        }
    }
    /// Applies a scalar function with value `f` and derivative `df` at `self.v`.
    #[inline]
    fn chain(self, f: f64, df: f64) -> Dual {
        Dual {
            v: f,
            dx: df * self.dx,
            dy: df * self.dy,
        }
    }
    /// The square.
    #[inline]
    pub fn sq(self) -> Dual {
        self * self
    }
    /// Square root (derivative taken as 0 at 0).
    #[inline]
    pub fn sqrt(self) -> Dual {
        let s = self.v.max(0.0).sqrt();
        let d = if s > 0.0 { 0.5 / s } else { 0.0 };
        self.chain(s, d)
    }
    /// Sine.
    #[inline]
    pub fn sin(self) -> Dual {
        self.chain(self.v.sin(), self.v.cos())
    }
    /// Cosine.
    #[inline]
    pub fn cos(self) -> Dual {
        self.chain(self.v.cos(), -self.v.sin())
    }
    /// Absolute value (derivative of the +branch at 0).
    #[inline]
    pub fn abs(self) -> Dual {
        if self.v < 0.0 { -self } else { self }
    }
    /// Floor (derivative 0).
    #[inline]
    pub fn floor(self) -> Dual {
        Dual::c(self.v.floor())
    }
    /// The larger of two (the derivative of the chosen one).
    #[inline]
    pub fn max(self, o: Dual) -> Dual {
        if o.v > self.v { o } else { self }
    }
    /// Reciprocal.
    #[inline]
    pub fn recip(self) -> Dual {
        let r = 1.0 / self.v;
        self.chain(r, -r * r)
    }
    /// Clamped to [0, 1] (derivative 0 where clamped).
    #[inline]
    pub fn clamp01(self) -> Dual {
        if self.v <= 0.0 {
            Dual::c(0.0)
        } else if self.v >= 1.0 {
            Dual::c(1.0)
        } else {
            self
        }
    }
    /// The smoothstep polynomial 3t² − 2t³ of `self` clamped to [0, 1].
    #[inline]
    pub fn smooth01(self) -> Dual {
        let t = self.clamp01();
        t * t * (Dual::c(3.0) - t * 2.0)
    }
    /// GLSL `smoothstep(e0, e1, self)`.
    #[inline]
    pub fn smoothstep(self, e0: f64, e1: f64) -> Dual {
        ((self - e0) * (1.0 / (e1 - e0))).smooth01()
    }
    /// `atan2(y, x)` with y = `self`.
    #[inline]
    pub fn atan2(self, x: Dual) -> Dual {
        let y = self;
        let r2 = x.v * x.v + y.v * y.v;
        let k = if r2 > 0.0 { 1.0 / r2 } else { 0.0 };
        Dual {
            v: y.v.atan2(x.v),
            dx: (x.v * y.dx - y.v * x.dx) * k,
            dy: (x.v * y.dy - y.v * x.dy) * k,
        }
    }
}

impl Add for Dual {
    type Output = Dual;
    #[inline]
    fn add(self, o: Dual) -> Dual {
        Dual {
            v: self.v + o.v,
            dx: self.dx + o.dx,
            dy: self.dy + o.dy,
        }
    }
}

impl Add<f64> for Dual {
    type Output = Dual;
    #[inline]
    fn add(self, o: f64) -> Dual {
        Dual {
            v: self.v + o,
            ..self
        }
    }
}

impl Sub for Dual {
    type Output = Dual;
    #[inline]
    fn sub(self, o: Dual) -> Dual {
        Dual {
            v: self.v - o.v,
            dx: self.dx - o.dx,
            dy: self.dy - o.dy,
        }
    }
}

impl Sub<f64> for Dual {
    type Output = Dual;
    #[inline]
    fn sub(self, o: f64) -> Dual {
        Dual {
            v: self.v - o,
            ..self
        }
    }
}

impl Mul for Dual {
    type Output = Dual;
    #[inline]
    fn mul(self, o: Dual) -> Dual {
        Dual {
            v: self.v * o.v,
            dx: self.dx * o.v + self.v * o.dx,
            dy: self.dy * o.v + self.v * o.dy,
        }
    }
}

impl Mul<f64> for Dual {
    type Output = Dual;
    #[inline]
    fn mul(self, s: f64) -> Dual {
        Dual {
            v: self.v * s,
            dx: self.dx * s,
            dy: self.dy * s,
        }
    }
}

impl Neg for Dual {
    type Output = Dual;
    #[inline]
    fn neg(self) -> Dual {
        Dual {
            v: -self.v,
            dx: -self.dx,
            dy: -self.dy,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Central difference of `f` against its dual derivative.
    fn check(f: impl Fn(Dual, Dual) -> Dual, x: f64, y: f64) {
        let d = f(Dual::x(x), Dual::y(y));
        let h = 1e-6;
        let fx = (f(Dual::c(x + h), Dual::c(y)).v - f(Dual::c(x - h), Dual::c(y)).v) / (2.0 * h);
        let fy = (f(Dual::c(x), Dual::c(y + h)).v - f(Dual::c(x), Dual::c(y - h)).v) / (2.0 * h);
        assert!((d.dx - fx).abs() < 1e-5, "dx {} vs {}", d.dx, fx);
        assert!((d.dy - fy).abs() < 1e-5, "dy {} vs {}", d.dy, fy);
    }

    #[test]
    fn derivatives_match_finite_differences() {
        check(|x, y| (x.sq() + y.sq()).sqrt(), 0.3, -0.4);
        check(|x, y| y.atan2(x), 0.3, -0.4);
        check(|x, y| (x * y).smoothstep(-0.5, 0.5), 0.3, -0.4);
        check(|x, y| (x + y * 2.0).recip() - x.abs(), -0.3, 0.9);
        check(|x, y| (x * 3.0).sin() * y.cos(), 0.3, 0.7);
    }
}
