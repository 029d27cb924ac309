//! Analytic rest shapes (implicit inside tests) and their voxelisation.

use crate::volume::{Grid, Mask, Volume};
use crate::Vec3;
use serde::{Deserialize, Serialize};

/// An analytic solid centred at the origin (world mm).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Shape {
    /// Ball of the given radius.
    Ball {
        /// Radius in mm.
        radius: f64,
    },
    /// Ellipsoid with semi-axes along x, y, z.
    Ellipsoid {
        /// Semi-axes in mm.
        semi_axes: [f64; 3],
    },
    /// Bladder-like rest shape (about 110 mL): an ellipsoid dome on top and a
    /// flattened floor below (`|z / c_floor|^4` instead of `(z / c)^2` for z < 0).
    Bladder,
    /// Torus about the z axis (genus 1).
    Torus {
        /// Distance from the centre to the tube centre, mm.
        major: f64,
        /// Tube radius, mm.
        minor: f64,
    },
    /// Ball whose radius is changed by a Gaussian cap around +z: a bump
    /// (`amplitude > 0`) or a dent (`amplitude < 0`).
    Bump {
        /// Ball radius, mm.
        radius: f64,
        /// Relative radius change at the cap centre (0.25 = +25 %).
        amplitude: f64,
        /// Angular width of the cap, radians.
        width_rad: f64,
    },
}

/// Semi-axes (x, y, top z, floor z) of [`Shape::Bladder`]; the volume is
/// 2/3 pi a b c_top + 4/5 pi a b c_floor = 110.3 mL.
pub const BLADDER_AXES: [f64; 4] = [33.0, 28.0, 27.0, 25.0];

impl Shape {
    /// The default shape of each name used on the command line.
    pub fn by_name(name: &str) -> Option<Shape> {
        Some(match name {
            "ball" => Shape::Ball { radius: 30.0 },
            "ellipsoid" => Shape::Ellipsoid {
                semi_axes: [34.0, 24.0, 17.0],
            },
            "bladder" => Shape::Bladder,
            "torus" => Shape::Torus {
                major: 25.0,
                minor: 10.0,
            },
            "bump" => Shape::Bump {
                radius: 30.0,
                amplitude: 0.25,
                width_rad: 0.35,
            },
            _ => return None,
        })
    }

    /// True when `p` (mm, shape centred at the origin) is inside the solid.
    pub fn contains(&self, p: Vec3) -> bool {
        match *self {
            Shape::Ball { radius } => p.norm_squared() <= radius * radius,
            Shape::Ellipsoid {
                semi_axes: [a, b, c],
            } => (p.x / a).powi(2) + (p.y / b).powi(2) + (p.z / c).powi(2) <= 1.0,
            Shape::Bladder => {
                let [a, b, top, floor] = BLADDER_AXES;
                let zt = if p.z >= 0.0 {
                    (p.z / top).powi(2)
                } else {
                    (p.z / floor).powi(4)
                };
                (p.x / a).powi(2) + (p.y / b).powi(2) + zt <= 1.0
            }
            Shape::Torus { major, minor } => {
                let q = (p.x * p.x + p.y * p.y).sqrt() - major;
                q * q + p.z * p.z <= minor * minor
            }
            Shape::Bump {
                radius,
                amplitude,
                width_rad,
            } => {
                // Cheap answers outside the cap's range of radii.
                let r2 = p.norm_squared();
                let (lo, hi) = (
                    radius * (1.0 + amplitude.min(0.0)).max(0.0),
                    radius * (1.0 + amplitude.max(0.0)),
                );
                if r2 <= lo * lo {
                    return true;
                }
                if r2 > hi * hi {
                    return false;
                }
                let r = r2.sqrt();
                if r == 0.0 {
                    return true;
                }
                let angle = (p.z / r).clamp(-1.0, 1.0).acos();
                r <= radius * (1.0 + amplitude * (-(angle / width_rad).powi(2)).exp())
            }
        }
    }

    /// Half-extent of an axis-aligned box holding the solid, mm.
    pub fn half_extent(&self) -> [f64; 3] {
        match *self {
            Shape::Ball { radius } => [radius; 3],
            Shape::Ellipsoid { semi_axes } => semi_axes,
            Shape::Bladder => {
                let [a, b, top, floor] = BLADDER_AXES;
                [a, b, top.max(floor)]
            }
            Shape::Torus { major, minor } => [major + minor, major + minor, minor],
            Shape::Bump {
                radius, amplitude, ..
            } => [radius * (1.0 + amplitude.max(0.0)); 3],
        }
    }
}

/// Voxelises `inside` on `grid` (a voxel is set when its centre is inside).
pub fn rasterize(grid: &Grid, inside: impl Fn(Vec3) -> bool) -> Mask {
    let mut mask = Volume::filled(grid.clone(), 0u8);
    for ((i, j, k), v) in mask.data.indexed_iter_mut() {
        if inside(grid.to_world(Vec3::new(i as f64, j as f64, k as f64))) {
            *v = 1;
        }
    }
    mask
}

/// A grid with `spacing` around the shape centred at `centre`, with `margin_mm`
/// of background on every side.
pub fn grid_around(shape: &Shape, centre: Vec3, spacing: [f64; 3], margin_mm: f64) -> Grid {
    let h = shape.half_extent();
    let mut dims = [0usize; 3];
    let mut origin = Vec3::zeros();
    for a in 0..3 {
        let half = h[a] + margin_mm;
        let n = (2.0 * half / spacing[a]).ceil() as usize + 1;
        dims[a] = n;
        origin[a] = centre[a] - 0.5 * (n - 1) as f64 * spacing[a];
    }
    Grid::axis_aligned(dims, spacing, origin)
}

/// The shape centred at `centre`, voxelised with `spacing` and a 5 mm margin.
pub fn shape_mask(shape: &Shape, centre: Vec3, spacing: [f64; 3]) -> Mask {
    let grid = grid_around(shape, centre, spacing, 5.0);
    rasterize(&grid, |p| shape.contains(p - centre))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bladder_volume_is_about_110_ml() {
        // Closed form 110.3 mL; voxelisation at 1 mm is within 1 % for a shape this size.
        let m = shape_mask(&Shape::Bladder, Vec3::zeros(), [1.0; 3]);
        let ml = m.volume_ml();
        assert!((ml - 110.3).abs() < 1.2, "bladder volume {ml} mL");
    }

    #[test]
    fn ball_voxel_count_matches_sphere_volume() {
        // 4/3 pi 20^3 = 33.51 mL; centre sampling errs by well under 1 % at r = 20 voxels.
        let m = shape_mask(
            &Shape::Ball { radius: 20.0 },
            Vec3::new(0.3, -0.2, 0.1),
            [1.0; 3],
        );
        assert!((m.volume_ml() - 33.51).abs() < 0.3, "{}", m.volume_ml());
    }
}
