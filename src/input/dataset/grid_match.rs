//! The lights matched to a hemisphere grid: the smallest grid on whose
//! cell centres every light sits ([`grid_match()`], [`GridMatch`]).

use super::*;

/// Where the lights sit relative to a hemisphere grid's cell centres.
#[derive(Debug, Clone, PartialEq)]
pub struct GridMatch {
    /// Grid size.
    pub q: usize,
    /// Projection.
    pub projection: Projection,
    /// Cells of the grid that hold a light.
    pub cells_covered: usize,
    /// Cells of the grid.
    pub cells: usize,
}

/// Lights within this angle of a cell centre count as on it.
pub const ON_CENTRE_TOLERANCE_RAD: f64 = 1e-3;

impl Dataset {
    /// The smallest grid (Q from 3 to 64, either projection) on whose cell
    /// centres every light sits, if any.
    pub fn grid_match(&self) -> Option<GridMatch> {
        grid_match(&self.directions())
    }
}

/// The smallest grid (Q from 3 to 64, either projection) on whose cell
/// centres every direction sits, if any.
pub fn grid_match(directions: &[[f64; 3]]) -> Option<GridMatch> {
    for q in 3..=64 {
        for projection in [Projection::Equidistant, Projection::EqualArea] {
            let mut covered = std::collections::HashSet::new();
            let all = directions.iter().all(|&d| {
                centre_square(q, projection, d)
                    .map(|s| covered.insert(s))
                    .is_some()
            });
            if all {
                let g = HemisphereGrid::new(q, projection).ok()?;
                return Some(GridMatch {
                    q,
                    projection,
                    cells_covered: covered.len(),
                    cells: g.len(),
                });
            }
        }
    }
    None
}

/// The raster square (row, col) whose centre is direction `d` within
/// [`ON_CENTRE_TOLERANCE_RAD`] on a Q grid, if the centre lies in the disc.
fn centre_square(q: usize, projection: Projection, d: [f64; 3]) -> Option<(usize, usize)> {
    if d[2] < 0.0 {
        return None;
    }
    let theta = grid::polar_angle(d);
    let r = projection.radius(theta);
    let rho = d[0].hypot(d[1]);
    let (x, y) = if rho < 1e-15 {
        (0.0, 0.0)
    } else {
        (r * d[0] / rho, r * d[1] / rho)
    };
    let qf = q as f64;
    let (u, v) = ((x + 1.0) * 0.5 * qf - 0.5, (1.0 - y) * 0.5 * qf - 0.5);
    let (cu, cv) = (u.round(), v.round());
    if cu < 0.0 || cv < 0.0 || cu >= qf || cv >= qf {
        return None;
    }
    let (row, col) = (cv as usize, cu as usize);
    let centre = grid::square_centre(q, row, col);
    if centre[0].hypot(centre[1]) > 1.0 + 1e-12 {
        return None;
    }
    let c = grid::map_to_direction(projection, centre);
    let d = crate::vec3::Vec3::from_array(d).normalized().to_array();
    (grid::angle_between(c, d) <= ON_CENTRE_TOLERANCE_RAD).then_some((row, col))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_match_finds_the_paper_grid() {
        let g = HemisphereGrid::paper();
        let dirs: Vec<_> = g.cells().iter().map(|c| c.direction).collect();
        let m = grid_match(&dirs).unwrap();
        assert_eq!((m.q, m.cells_covered, m.cells), (21, 349, 349));
        assert!(grid_match(&crate::input::dome::dome_directions(50)).is_none());
    }
}
