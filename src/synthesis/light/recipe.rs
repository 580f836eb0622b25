//! A lighting recipe: the light sources of a relit image or sequence (an
//! environment probe, a procedural sky, distant lights), which add up into
//! one [`LightMap`] per frame.
//!
//! A caller (the command line) fills a [`LightRecipe`] from its arguments;
//! the recipe makes the light map of frame `i` of a sequence of `frames`:
//!
//! - every source is turned about the zenith by [`LightRecipe::rotate_deg`];
//! - a sequence of more than one frame turns the light a full circle over
//!   the frames (frame i by 360°·i/frames), except a sky *time-lapse* (a sun
//!   placed by date and clock with an end time), which moves the sun from
//!   the start to the end time instead, evenly over the frames.

use crate::image::RgbImage;
use crate::model::grid::HemisphereGrid;
use crate::synthesis::light::sky::{MIN_SUN_ELEVATION_DEG, Sky, SkyParams};
use crate::synthesis::light::sun::solar_position;
use crate::synthesis::light::{EnvFormat, LightMap, ProbeStats, rotate_z};
use crate::{Error, Result};
use std::path::PathBuf;

/// An HDR environment map, read and of a known layout.
#[derive(Debug, Clone)]
pub struct EnvProbe {
    /// The image (linear RGB).
    pub image: RgbImage,
    /// Its layout.
    pub format: EnvFormat,
    /// Where it was read from (for messages).
    pub path: PathBuf,
    /// Factor on its radiance.
    pub scale: f64,
}

/// Where the sun of a sky stands.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sun {
    /// At a fixed elevation (degrees above the horizon) and compass azimuth
    /// (degrees, 0 north, 90 east).
    Placed {
        /// Degrees above the horizon.
        elevation_deg: f64,
        /// Compass degrees.
        azimuth_deg: f64,
    },
    /// Where it stands at a date, a clock time and a place
    /// ([`solar_position`]).
    Clock(SunClock),
}

/// A date, clock time(s) and place for [`solar_position`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SunClock {
    /// Year, month (1–12), day.
    pub date: (i32, u32, u32),
    /// Local clock time of the first frame, fractional hours.
    pub start_hour: f64,
    /// Local clock time of the last frame: a time-lapse from `start_hour`.
    pub end_hour: Option<f64>,
    /// Degrees north.
    pub latitude_deg: f64,
    /// Degrees east.
    pub longitude_deg: f64,
    /// Time zone of the clock times, hours from UTC.
    pub utc_offset_hours: f64,
}

/// A procedural clear sky ([`Sky`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SkyRecipe {
    /// Where the sun stands.
    pub sun: Sun,
    /// Atmospheric turbidity.
    pub turbidity: f64,
}

impl SkyRecipe {
    /// Whether the sun moves over the frames (a time-lapse).
    pub fn timelapse(&self) -> bool {
        matches!(
            self.sun,
            Sun::Clock(SunClock {
                end_hour: Some(_),
                ..
            })
        )
    }

    /// The sky of frame `i` of `frames`: for a time-lapse the clock time
    /// runs evenly from the start to the end time over the frames. A sun
    /// placed by the clock below [`MIN_SUN_ELEVATION_DEG`] stands there.
    pub fn params(&self, i: usize, frames: usize) -> Result<SkyParams> {
        match self.sun {
            Sun::Placed {
                elevation_deg,
                azimuth_deg,
            } => SkyParams::new(elevation_deg, azimuth_deg, self.turbidity),
            Sun::Clock(c) => {
                let t0 = c.start_hour;
                let t1 = c.end_hour.unwrap_or(t0);
                let hour = if frames > 1 {
                    t0 + (t1 - t0) * i as f64 / (frames - 1) as f64
                } else {
                    t0
                };
                let (y, m, d) = c.date;
                let (elev, az) = solar_position(
                    y,
                    m,
                    d,
                    hour,
                    c.latitude_deg,
                    c.longitude_deg,
                    c.utc_offset_hours,
                )?;
                SkyParams::new(elev.max(MIN_SUN_ELEVATION_DEG), az, self.turbidity)
            }
        }
    }
}

/// Distant lights of one colour and size.
#[derive(Debug, Clone, PartialEq)]
pub struct DistantLights {
    /// Unit directions towards the lights (z > 0).
    pub directions: Vec<[f64; 3]>,
    /// Colour (intensity) of every light.
    pub color: [f64; 3],
    /// Angular radius in degrees (0: point lights).
    pub radius_deg: f64,
}

impl Default for DistantLights {
    fn default() -> Self {
        DistantLights {
            directions: Vec::new(),
            color: [1.0; 3],
            radius_deg: 0.0,
        }
    }
}

impl DistantLights {
    /// An error for the first direction below the horizon (z ≤ 0), where no
    /// data lights the scene from.
    pub fn check(&self) -> Result<()> {
        match self.directions.iter().find(|d| d[2] <= 0.0) {
            Some(d) => Err(Error::Invalid(format!(
                "{},{},{} is below the horizon (z ≤ 0): no data lights the scene from there",
                d[0], d[1], d[2]
            ))),
            None => Ok(()),
        }
    }
}

/// The light sources of a relit image or sequence; they add up.
#[derive(Debug, Clone, Default)]
pub struct LightRecipe {
    /// An environment map.
    pub probe: Option<EnvProbe>,
    /// A procedural sky.
    pub sky: Option<SkyRecipe>,
    /// Distant lights.
    pub lights: DistantLights,
    /// Degrees every source is turned about the zenith, from +x towards +y.
    pub rotate_deg: f64,
}

impl LightRecipe {
    /// Whether no source is given.
    pub fn is_empty(&self) -> bool {
        self.probe.is_none() && self.sky.is_none() && self.lights.directions.is_empty()
    }

    /// Whether the sequence is a sky time-lapse (the sun moves; nothing
    /// turns).
    pub fn timelapse(&self) -> bool {
        self.sky.as_ref().is_some_and(SkyRecipe::timelapse)
    }

    /// Degrees frame `i` of `frames` is turned about the zenith:
    /// [`LightRecipe::rotate_deg`], plus a full turn over the frames unless
    /// the sequence is a time-lapse.
    pub fn turn_deg(&self, i: usize, frames: usize) -> f64 {
        let spin = if frames > 1 && !self.timelapse() {
            360.0 * i as f64 / frames as f64
        } else {
            0.0
        };
        self.rotate_deg + spin
    }

    /// The light map of frame `i` of `frames` on `grid` (see the module
    /// docs); `stats` receives the probe's statistics.
    pub fn light_map(
        &self,
        grid: &HemisphereGrid,
        i: usize,
        frames: usize,
        stats: &mut ProbeStats,
    ) -> Result<LightMap> {
        let rotate = self.turn_deg(i, frames).to_radians();
        let mut map = LightMap::zero(grid.len());
        if let Some(p) = &self.probe {
            let (mut m, s) = LightMap::from_probe(grid, &p.image, p.format, rotate, &p.path)?;
            m.scale(p.scale);
            map.add(&m);
            *stats = s;
        }
        if let Some(sky) = &self.sky {
            let params = sky.params(i, frames)?;
            map.add(&LightMap::from_sky(grid, &Sky::new(params), rotate));
        }
        self.lights.check()?;
        for &d in &self.lights.directions {
            let d = rotate_z(d, rotate);
            map.add_directional(
                grid,
                d,
                self.lights.color,
                self.lights.radius_deg.to_radians(),
            );
        }
        Ok(map)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::grid::Projection;

    #[test]
    fn a_sequence_turns_unless_the_sun_moves() {
        let mut r = LightRecipe {
            rotate_deg: 10.0,
            ..Default::default()
        };
        assert!(r.is_empty());
        assert_eq!(r.turn_deg(0, 1), 10.0);
        assert_eq!(r.turn_deg(1, 4), 100.0);
        let clock = SunClock {
            date: (2026, 6, 21),
            start_hour: 8.0,
            end_hour: Some(16.0),
            latitude_deg: 48.0,
            longitude_deg: 11.0,
            utc_offset_hours: 2.0,
        };
        r.sky = Some(SkyRecipe {
            sun: Sun::Clock(clock),
            turbidity: 3.0,
        });
        assert!(r.timelapse());
        assert_eq!(r.turn_deg(1, 4), 10.0);
        let sky = r.sky.unwrap();
        let (a, b) = (sky.params(0, 3).unwrap(), sky.params(2, 3).unwrap());
        // Morning sun in the east, afternoon sun in the west.
        assert!(a.sun_azimuth_deg < 180.0 && b.sun_azimuth_deg > 180.0);
    }

    #[test]
    fn lights_below_the_horizon_are_refused() {
        let grid = HemisphereGrid::new(5, Projection::Equidistant).unwrap();
        let r = LightRecipe {
            lights: DistantLights {
                directions: vec![[0.0, 0.0, 1.0], [0.0, 0.6, -0.8]],
                ..Default::default()
            },
            ..Default::default()
        };
        let e = r
            .light_map(&grid, 0, 1, &mut ProbeStats::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("0,0.6,-0.8") && e.contains("below the horizon"),
            "{e}"
        );
        assert!(!e.contains("--"), "{e}");
    }
}
