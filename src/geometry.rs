//! The container shared by every model: side walls, a floor at z = 0 and an orifice in it.
//!
//! Lengths are in particle diameters d; the orifice is centred on x = 0 (and y = 0 in 3D).

/// Shape of the hole in the floor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum OrificeShape {
    /// `|x| < width/2`, through the whole depth in 3D.
    Slit,
    /// `x² + y² < (width/2)²`.
    Circle,
}

/// Container walls at `x = ±width/2` (and `y = ±depth/2` in 3D), floor at z = 0.
#[derive(Clone, Debug)]
pub struct Container {
    pub width: f64,
    pub depth: f64,
    pub orifice_shape: OrificeShape,
    /// Slit width or circle diameter; 0 means a closed floor.
    pub orifice_width: f64,
}

impl Container {
    pub fn half_width(&self) -> f64 {
        0.5 * self.width
    }

    /// Lower and upper corners of the container up to height `top`, one entry per axis
    /// (vertical last): `(x, z)` in 2D, `(x, y, z)` in 3D.
    pub fn bounds(&self, dim: usize, top: f64) -> (Vec<f64>, Vec<f64>) {
        let mut lo = vec![-self.half_width(); dim];
        let mut hi = vec![self.half_width(); dim];
        if dim == 3 {
            lo[1] = -0.5 * self.depth;
            hi[1] = 0.5 * self.depth;
        }
        lo[dim - 1] = 0.0;
        hi[dim - 1] = top;
        (lo, hi)
    }

    /// Move a centre `p` (vertical last; 2D `(x, z)` or 3D `(x, y, z)`) of a sphere of
    /// `radius` back inside the side walls and above the floor, except over the orifice where
    /// there is no floor. Returns whether it had to move. Models without wall forces (spot,
    /// packing generation) confine particles this way.
    #[inline]
    pub fn confine(&self, p: &mut [f64], radius: f64) -> bool {
        let dim = p.len();
        let mut moved = false;
        let mut clamp = |v: &mut f64, lim: f64| {
            if *v > lim {
                *v = lim;
                moved = true;
            } else if *v < -lim {
                *v = -lim;
                moved = true;
            }
        };
        clamp(&mut p[0], self.half_width() - radius);
        if dim == 3 {
            clamp(&mut p[1], 0.5 * self.depth - radius);
        }
        let y = if dim == 3 { p[1] } else { 0.0 };
        if p[dim - 1] < radius && !self.over_orifice(p[0], y) {
            p[dim - 1] = radius;
            moved = true;
        }
        moved
    }

    /// Whether a particle centre at (x, y) lies over the hole, where the floor exerts no force.
    pub fn over_orifice(&self, x: f64, y: f64) -> bool {
        let r = 0.5 * self.orifice_width;
        match self.orifice_shape {
            OrificeShape::Slit => x.abs() < r,
            OrificeShape::Circle => x * x + y * y < r * r,
        }
    }

    /// Vector to the point `p = (x, y, z)` from the nearest point of the floor, the plane
    /// z = 0 less the orifice: straight down where the floor is solid, from the orifice's rim
    /// (the slit's edges or the circle) over the hole. Particle–floor contacts use it, so a
    /// particle passing the rim meets its edge instead of the plane.
    pub fn from_floor(&self, p: [f64; 3]) -> [f64; 3] {
        let [x, y, z] = p;
        if !self.over_orifice(x, y) {
            return [0.0, 0.0, z];
        }
        let r = 0.5 * self.orifice_width;
        match self.orifice_shape {
            OrificeShape::Slit => [x - r.copysign(x), 0.0, z],
            OrificeShape::Circle => {
                let rho = (x * x + y * y).sqrt();
                if rho == 0.0 {
                    return [r, 0.0, z]; // every rim point is nearest; pick one
                }
                [x - r * x / rho, y - r * y / rho, z]
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_floor_has_no_hole() {
        let c = Container { width: 10.0, depth: 4.0, orifice_shape: OrificeShape::Slit, orifice_width: 0.0 };
        assert!(!c.over_orifice(0.0, 0.0));
    }

    #[test]
    fn confine_keeps_spheres_inside_but_not_over_the_hole() {
        let c = Container { width: 10.0, depth: 4.0, orifice_shape: OrificeShape::Slit, orifice_width: 2.0 };
        let mut p = [6.0, -3.0, -1.0];
        assert!(c.confine(&mut p, 0.5));
        assert_eq!(p, [4.5, -1.5, 0.5]);
        let mut q = [0.2, 0.0, -1.0];
        assert!(!c.confine(&mut q, 0.5));
        assert_eq!(q[2], -1.0);
        let mut r = [3.0, 0.2];
        assert!(c.confine(&mut r, 0.5) && r[1] == 0.5);
    }

    #[test]
    fn slit_and_circle() {
        let mut c = Container { width: 10.0, depth: 4.0, orifice_shape: OrificeShape::Slit, orifice_width: 3.0 };
        assert!(c.over_orifice(1.4, 1.9));
        assert!(!c.over_orifice(1.5, 0.0));
        c.orifice_shape = OrificeShape::Circle;
        assert!(c.over_orifice(1.0, 1.0));
        assert!(!c.over_orifice(1.1, 1.1));
    }

    #[test]
    fn nearest_floor_point_is_below_or_on_the_rim() {
        let mut c = Container { width: 10.0, depth: 4.0, orifice_shape: OrificeShape::Slit, orifice_width: 3.0 };
        assert_eq!(c.from_floor([2.0, 1.0, 0.4]), [0.0, 0.0, 0.4]);
        assert_eq!(c.from_floor([-1.0, 1.0, 0.4]), [0.5, 0.0, 0.4]);
        c.orifice_shape = OrificeShape::Circle;
        let d = c.from_floor([0.6, 0.8, -0.2]);
        assert!((d[0] + 0.3).abs() < 1e-12 && (d[1] + 0.4).abs() < 1e-12 && d[2] == -0.2);
        c.orifice_width = 0.0;
        assert_eq!(c.from_floor([0.0, 0.0, 0.3]), [0.0, 0.0, 0.3]);
    }
}
