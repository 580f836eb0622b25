//! The sun's position in the sky for a date, a clock time and a place, by
//! the NOAA solar calculator's formulas (after Meeus, "Astronomical
//! Algorithms"), in the frame of [`super::sky`]: elevation above the
//! horizon and compass azimuth (0° north, 90° east).

use crate::{Error, Result};

/// True when `year` is a Gregorian leap year.
fn is_leap(year: i32) -> bool {
    (year % 4 == 0 && year % 100 != 0) || year % 400 == 0
}

/// Days in `month` (1..=12) of `year`.
fn days_in_month(year: i32, month: u32) -> u32 {
    match month {
        1 | 3 | 5 | 7 | 8 | 10 | 12 => 31,
        4 | 6 | 9 | 11 => 30,
        2 if is_leap(year) => 29,
        _ => 28,
    }
}

/// Years accepted by [`solar_position`] (the formula is best within
/// 1901–2099 and degrades slowly outside).
const YEARS: std::ops::RangeInclusive<i32> = 1000..=3000;

/// Checks a calendar date (month 1–12, the month's days, Gregorian leap
/// years, the years [`solar_position`] accepts); the error names it.
pub fn check_date(year: i32, month: u32, day: u32) -> Result<()> {
    if !YEARS.contains(&year) {
        return Err(Error::Invalid(format!(
            "year {year} is outside the supported range {}..={}",
            YEARS.start(),
            YEARS.end()
        )));
    }
    if !(1..=12).contains(&month) {
        return Err(Error::Invalid(format!(
            "month {month} of {year:04}-{month:02}-{day:02} is not in 1..=12"
        )));
    }
    let dim = days_in_month(year, month);
    if !(1..=dim).contains(&day) {
        return Err(Error::Invalid(format!(
            "day {day} of {year:04}-{month:02}-{day:02} is not in 1..={dim}"
        )));
    }
    Ok(())
}

/// Julian day number at 0h UT of a Gregorian date (Meeus, ch. 7).
fn julian_day(year: i32, month: u32, day: u32) -> f64 {
    let (mut y, mut m) = (f64::from(year), f64::from(month));
    if month <= 2 {
        y -= 1.0;
        m += 12.0;
    }
    let a = (y / 100.0).floor();
    let b = 2.0 - a + (a / 4.0).floor();
    (365.25 * (y + 4716.0)).floor() + (30.6001 * (m + 1.0)).floor() + f64::from(day) + b - 1524.5
}

/// Atmospheric refraction (degrees) to add to a true elevation (degrees),
/// NOAA's piecewise approximation.
fn refraction_deg(e: f64) -> f64 {
    let arcsec = if e > 85.0 {
        0.0
    } else if e > 5.0 {
        let te = e.to_radians().tan();
        58.1 / te - 0.07 / te.powi(3) + 0.000086 / te.powi(5)
    } else if e > -0.575 {
        1735.0 + e * (-518.2 + e * (103.4 + e * (-12.79 + e * 0.711)))
    } else {
        -20.772 / e.to_radians().tan()
    };
    arcsec / 3600.0
}

/// Solar position from date and time, by the NOAA solar calculator's
/// formulas (after Meeus; accurate to well under 0.1° for 1901–2099, best
/// within 0.5° over the accepted years 1000–3000): returns
/// `(elevation_deg, azimuth_deg)`, the elevation apparent (corrected for
/// standard atmospheric refraction, up to ~0.6° at the horizon) and the
/// azimuth a compass angle (0 north, 90 east, clockwise; in [0, 360)).
///
/// `hour` is the local clock time in fractional hours, [0, 24], in the time
/// zone `utc_offset_hours` (UTC + offset, e.g. 2 for CEST; in [−14, 14]).
/// `latitude` is in degrees north ([−90, 90]), `longitude` in degrees east
/// ([−180, 180]). Errors name an invalid date or value.
pub fn solar_position(
    year: i32,
    month: u32,
    day: u32,
    hour: f64,
    latitude: f64,
    longitude: f64,
    utc_offset_hours: f64,
) -> Result<(f64, f64)> {
    check_date(year, month, day)?;
    if !(hour.is_finite() && (0.0..=24.0).contains(&hour)) {
        return Err(Error::Invalid(format!(
            "hour {hour} is outside the valid range [0, 24]"
        )));
    }
    if !(latitude.is_finite() && (-90.0..=90.0).contains(&latitude)) {
        return Err(Error::Invalid(format!(
            "latitude {latitude}° is outside the valid range [-90, 90] degrees north"
        )));
    }
    if !(longitude.is_finite() && (-180.0..=180.0).contains(&longitude)) {
        return Err(Error::Invalid(format!(
            "longitude {longitude}° is outside the valid range [-180, 180] degrees east"
        )));
    }
    if !(utc_offset_hours.is_finite() && (-14.0..=14.0).contains(&utc_offset_hours)) {
        return Err(Error::Invalid(format!(
            "UTC offset {utc_offset_hours} h is outside the valid range [-14, 14] hours"
        )));
    }

    let ut_hours = hour - utc_offset_hours; // may leave [0, 24): the JD carries it
    let jd = julian_day(year, month, day) + ut_hours / 24.0;
    let t = (jd - 2451545.0) / 36525.0;

    let l0 = (280.46646 + t * (36000.76983 + 0.0003032 * t)).rem_euclid(360.0);
    let m = 357.52911 + t * (35999.05029 - 0.0001537 * t);
    let e = 0.016708634 - t * (0.000042037 + 0.0000001267 * t);
    let mr = m.to_radians();
    let c = mr.sin() * (1.914602 - t * (0.004817 + 0.000014 * t))
        + (2.0 * mr).sin() * (0.019993 - 0.000101 * t)
        + (3.0 * mr).sin() * 0.000289;
    let true_long = l0 + c;
    let omega = (125.04 - 1934.136 * t).to_radians();
    let lambda = (true_long - 0.00569 - 0.00478 * omega.sin()).to_radians();
    let eps0 = 23.0 + (26.0 + (21.448 - t * (46.815 + t * (0.00059 - t * 0.001813))) / 60.0) / 60.0;
    let eps = (eps0 + 0.00256 * omega.cos()).to_radians();
    let decl = (eps.sin() * lambda.sin()).asin();

    let y = (eps / 2.0).tan().powi(2);
    let l0r = l0.to_radians();
    let eot_min = 4.0
        * (y * (2.0 * l0r).sin() - 2.0 * e * mr.sin() + 4.0 * e * y * mr.sin() * (2.0 * l0r).cos()
            - 0.5 * y * y * (4.0 * l0r).sin()
            - 1.25 * e * e * (2.0 * mr).sin())
        .to_degrees();

    let true_solar_min = (ut_hours * 60.0 + eot_min + 4.0 * longitude).rem_euclid(1440.0);
    let ha = (true_solar_min / 4.0 - 180.0).to_radians();
    let lat = latitude.to_radians();

    let cos_zen = (lat.sin() * decl.sin() + lat.cos() * decl.cos() * ha.cos()).clamp(-1.0, 1.0);
    let elevation = 90.0 - cos_zen.acos().to_degrees();
    let azimuth = ((ha.sin() * decl.cos())
        .atan2(ha.cos() * lat.sin() * decl.cos() - decl.sin() * lat.cos())
        .to_degrees()
        + 180.0)
        .rem_euclid(360.0);
    Ok(((elevation + refraction_deg(elevation)).min(90.0), azimuth))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solar_position_equinox_equator_noon() {
        let (el, _) = solar_position(2026, 3, 20, 12.0 + 7.0 / 60.0, 0.0, 0.0, 0.0).unwrap();
        assert!((el - 90.0).abs() < 1.5, "{el}");
    }

    #[test]
    fn solar_position_munich_midsummer() {
        let hour = 13.0 + 20.0 / 60.0;
        let (el, az) = solar_position(2026, 6, 21, hour, 48.14, 11.58, 2.0).unwrap();
        assert!((el - 65.0).abs() < 1.5, "{el}");
        assert!((az - 180.0).abs() < 5.0, "{az}");
        // Afternoon: the sun moves into the west.
        let (_, az_pm) = solar_position(2026, 6, 21, 17.0, 48.14, 11.58, 2.0).unwrap();
        assert!((240.0..300.0).contains(&az_pm), "{az_pm}");
    }

    #[test]
    fn solar_position_sunrise() {
        // Equinox at the equator, lon 0: sunrise ≈ 06:07 UTC, due east.
        let (el, az) = solar_position(2026, 3, 20, 6.0 + 7.0 / 60.0, 0.0, 0.0, 0.0).unwrap();
        assert!(el.abs() < 1.5, "{el}");
        assert!((az - 90.0).abs() < 3.0, "{az}");
        // Munich midsummer sunrise ≈ 05:13 CEST, north-east.
        let (el, az) = solar_position(2026, 6, 21, 5.0 + 13.0 / 60.0, 48.14, 11.58, 2.0).unwrap();
        assert!(el.abs() < 1.5, "{el}");
        assert!((30.0..90.0).contains(&az), "{az}");
        // Southern hemisphere noon: the sun is in the north.
        let (el, az) = solar_position(2026, 6, 21, 12.0, -33.87, 151.21, 10.0).unwrap();
        assert!(el > 25.0 && el < 40.0, "{el}");
        assert!(!(90.0..270.0).contains(&az), "{az}");
    }

    #[test]
    fn solar_position_rejects_bad_input() {
        let e = solar_position(2026, 2, 29, 12.0, 0.0, 0.0, 0.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("29") && e.contains("1..=28"), "{e}");
        assert!(solar_position(2024, 2, 29, 12.0, 0.0, 0.0, 0.0).is_ok());
        assert!(solar_position(2026, 13, 1, 12.0, 0.0, 0.0, 0.0).is_err());
        let e = solar_position(2026, 1, 1, 12.0, 91.0, 0.0, 0.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("91") && e.contains("latitude"), "{e}");
        let e = solar_position(2026, 1, 1, 12.0, 0.0, 200.0, 0.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("200") && e.contains("longitude"), "{e}");
        assert!(solar_position(2026, 1, 1, 25.0, 0.0, 0.0, 0.0).is_err());
        assert!(solar_position(2026, 1, 1, 12.0, 0.0, 0.0, 20.0).is_err());
        assert!(solar_position(2026, 1, 1, f64::NAN, 0.0, 0.0, 0.0).is_err());
    }
}
