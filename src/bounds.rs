//! Accepted ranges of configuration values, and the error naming a value
//! outside its range (`section.key = value: must be ...`). Every stage's
//! `Config::validate` checks its fields with these, so all messages read alike.

use std::ops::{Bound, RangeInclusive};

/// A configuration value outside its accepted range.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
// A flag reads `--vertices 23`, a key `mesh.vertices = 23`.
#[error("{key}{}{value}: must be {expected}", if .key.starts_with("--") { " " } else { " = " })]
pub struct BadValue {
    /// `section.key` once [`BadValue::in_section`] has added the section
    /// (the stage's own key name before), or a command-line flag.
    pub key: String,
    /// The value as given (floats keep their exponent; NaN and inf are spelt out).
    pub value: String,
    /// The accepted range and what the value means.
    pub expected: String,
}

impl BadValue {
    /// `key = value` is not `expected`; `value` is already written as the
    /// reader gave it (numbers through [`show`] or [`show_list`]).
    pub fn new(key: &str, value: impl Into<String>, expected: impl Into<String>) -> Self {
        BadValue {
            key: key.to_string(),
            value: value.into(),
            expected: expected.into(),
        }
    }

    /// The key prefixed with its TOML section (`track` + `kernel_width` ->
    /// `track.kernel_width`).
    pub fn in_section(mut self, section: &str) -> Self {
        self.key = format!("{section}.{}", self.key);
        self
    }

    /// The key replaced by the command-line option that set it, when it is
    /// one of `options` (pairs of key and option): a value given as
    /// `--radius` is reported as `--radius`, not as the field `radius_mm`.
    pub fn for_option(mut self, options: &[(&str, &str)]) -> Self {
        if let Some((_, option)) = options.iter().find(|(key, _)| *key == self.key) {
            self.key = option.to_string();
        }
        self
    }
}

/// A whole number in `range`; `what` says what it counts (appended in brackets).
pub fn count(
    key: &str,
    v: usize,
    range: RangeInclusive<usize>,
    what: &str,
) -> Result<(), BadValue> {
    if range.contains(&v) {
        return Ok(());
    }
    Err(BadValue::new(
        key,
        v.to_string(),
        format!("in {}..={} ({what})", range.start(), range.end()),
    ))
}

/// A finite number between `lo` and `hi` (each bound open, closed or absent).
pub fn number(
    key: &str,
    v: f64,
    lo: Bound<f64>,
    hi: Bound<f64>,
    what: &str,
) -> Result<(), BadValue> {
    let above = match lo {
        Bound::Included(a) => v >= a,
        Bound::Excluded(a) => v > a,
        Bound::Unbounded => true,
    };
    let below = match hi {
        Bound::Included(b) => v <= b,
        Bound::Excluded(b) => v < b,
        Bound::Unbounded => true,
    };
    // NaN fails every comparison; infinities pass open-ended ones, hence is_finite.
    if v.is_finite() && above && below {
        return Ok(());
    }
    let range = match (lo, hi) {
        (Bound::Included(a), Bound::Unbounded) => format!("a finite number >= {}", show(a)),
        (Bound::Excluded(a), Bound::Unbounded) => format!("a finite number > {}", show(a)),
        (lo, hi) => {
            let open = match lo {
                Bound::Included(a) => format!("[{}", show(a)),
                Bound::Excluded(a) => format!("({}", show(a)),
                Bound::Unbounded => "(-inf".to_string(),
            };
            let close = match hi {
                Bound::Included(b) => format!("{}]", show(b)),
                Bound::Excluded(b) => format!("{})", show(b)),
                Bound::Unbounded => "inf)".to_string(),
            };
            format!("in {open}, {close}")
        }
    };
    Err(BadValue::new(key, show(v), format!("{range} ({what})")))
}

/// A finite number > 0.
pub fn positive(key: &str, v: f64, what: &str) -> Result<(), BadValue> {
    number(key, v, Bound::Excluded(0.0), Bound::Unbounded, what)
}

/// A finite number >= 0.
pub fn non_negative(key: &str, v: f64, what: &str) -> Result<(), BadValue> {
    number(key, v, Bound::Included(0.0), Bound::Unbounded, what)
}

/// `x` with `decimals` decimals, or in exponent form (`1.000e308`) when it is
/// huge: a points file with 1e308 printed 309 digits.
pub fn decimals(x: f64, decimals: usize) -> String {
    if x.abs() < 1e6 || !x.is_finite() {
        format!("{x:.decimals$}")
    } else {
        format!("{x:.decimals$e}")
    }
}

/// A number as a reader writes it: `1e-14`, not `0.00000000000001`; `1e308`,
/// not 309 digits.
pub fn show(x: f64) -> String {
    if x == 0.0 || (1e-3..1e6).contains(&x.abs()) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// `x` to `digits` significant digits (at least 1), in exponent form
/// outside [1e-3, 1e6): a source area of 0.0113 mm^2 printed as "0" with
/// `{:.0}` beside a ratio of 1117679x.
pub fn significant(x: f64, digits: usize) -> String {
    let digits = digits.max(1);
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    if !(1e-3..1e6).contains(&x.abs()) {
        return format!("{x:.prec$e}", prec = digits - 1);
    }
    let magnitude = x.abs().log10().floor() as i64;
    let prec = (digits as i64 - 1 - magnitude).max(0) as usize;
    format!("{x:.prec$}")
}

/// Numbers as [`show`] writes them, as a list (`[1e7, 0, 0]`).
pub fn show_list(xs: &[f64]) -> String {
    let shown: Vec<String> = xs.iter().map(|&x| show(x)).collect();
    format!("[{}]", shown.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The messages name the key, the value as given and the range with its
    /// open or closed ends (what the README table and the errors promise).
    /// Small values keep their digits; large ones are not padded.
    #[test]
    fn significant_digits_depend_on_magnitude() {
        assert_eq!(significant(0.011312, 3), "0.0113");
        assert_eq!(significant(12535.2, 3), "12535");
        assert_eq!(significant(3.14159, 3), "3.14");
        assert_eq!(significant(2.5e-5, 3), "2.50e-5");
        assert_eq!(significant(1.2e7, 2), "1.2e7");
        assert_eq!(significant(0.0, 3), "0");
    }

    #[test]
    fn messages_name_key_value_and_range() {
        let e = count("queue", 0, 1..=1024, "frames").unwrap_err();
        assert_eq!(
            e.in_section("runtime").to_string(),
            "runtime.queue = 0: must be in 1..=1024 (frames)"
        );
        let e = number(
            "tolerance",
            0.0,
            Bound::Included(1e-14),
            Bound::Excluded(1.0),
            "x",
        );
        assert_eq!(
            e.unwrap_err().to_string(),
            "tolerance = 0: must be in [1e-14, 1) (x)"
        );
        let e = positive("fps", f64::INFINITY, "frames/s").unwrap_err();
        assert_eq!(
            e.to_string(),
            "fps = inf: must be a finite number > 0 (frames/s)"
        );
        assert!(non_negative("m", f64::NAN, "mm")
            .unwrap_err()
            .to_string()
            .contains("NaN"));
        assert!(non_negative("m", 0.0, "mm").is_ok() && count("n", 1024, 1..=1024, "").is_ok());
    }

    /// A key set by an option is named as the option, in the option's form
    /// (`--radius 0`, no `=`); other keys stay as they are.
    #[test]
    fn keys_set_by_options_are_named_as_the_options() {
        let options = [("radius_mm", "--radius"), ("tolerance", "--tol")];
        let e = positive("radius_mm", 0.0, "mm").unwrap_err();
        assert_eq!(
            e.for_option(&options).to_string(),
            "--radius 0: must be a finite number > 0 (mm)"
        );
        let e = positive("margin", 0.0, "mm")
            .unwrap_err()
            .for_option(&options);
        assert_eq!(
            e.to_string(),
            "margin = 0: must be a finite number > 0 (mm)"
        );
    }

    /// A refused float reads as a reader writes it, whatever its size or
    /// sign: `{:?}` printed `0.0`, `-1.0` and `2000000.0` for `0`, `-1`, `2e6`.
    #[test]
    fn refused_numbers_are_printed_as_given() {
        let msg = |v: f64| positive("--noise", v, "mm").unwrap_err().to_string();
        for (v, shown) in [
            (0.0, "0"),
            (-1.0, "-1"),
            (-2.5, "-2.5"),
            (-1e-300, "-1e-300"),
            (f64::NEG_INFINITY, "-inf"),
        ] {
            assert_eq!(
                msg(v),
                format!("--noise {shown}: must be a finite number > 0 (mm)")
            );
        }
        let e = number(
            "radius_mm",
            2e6,
            Bound::Excluded(0.0),
            Bound::Included(1e6),
            "mm",
        );
        assert_eq!(
            e.unwrap_err().in_section("geodesic").to_string(),
            "geodesic.radius_mm = 2e6: must be in (0, 1e6] (mm)"
        );
        assert_eq!(show_list(&[1e7, 0.0, -0.5]), "[1e7, 0, -0.5]");
    }
}
