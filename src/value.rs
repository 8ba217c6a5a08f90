//! One validation for numbers and labels, whether a user gave them (flags, API options) or a
//! gallery stored them: a value that is not finite or out of its range is an
//! [`Error::InvalidValue`] naming the flag (exit code 2), never silently clamped.

use crate::error::{Error, Result};

/// One end of a range.
#[derive(Debug, Clone, Copy)]
pub enum Bound {
    /// The value may equal it.
    Incl(f64),
    /// The value must lie strictly beyond it.
    Excl(f64),
    /// No bound (but still finite).
    Open,
}

use Bound::{Excl, Incl, Open};

fn describe(lo: Bound, hi: Bound) -> String {
    let lo = match lo {
        Incl(v) => Some(format!(">= {v}")),
        Excl(v) => Some(format!("> {v}")),
        Open => None,
    };
    let hi = match hi {
        Incl(v) => Some(format!("<= {v}")),
        Excl(v) => Some(format!("< {v}")),
        Open => None,
    };
    match (lo, hi) {
        (Some(a), Some(b)) => format!("must be a number {a} and {b}"),
        (Some(a), None) | (None, Some(a)) => format!("must be a number {a}"),
        (None, None) => "must be a finite number".into(),
    }
}

/// `v` when it is finite and within (`lo`, `hi`), else an error naming `flag`.
pub fn number(flag: &'static str, v: f64, lo: Bound, hi: Bound) -> Result<f64> {
    let above = match lo {
        Incl(b) => v >= b,
        Excl(b) => v > b,
        Open => true,
    };
    let below = match hi {
        Incl(b) => v <= b,
        Excl(b) => v < b,
        Open => true,
    };
    if v.is_finite() && above && below {
        Ok(v)
    } else {
        Err(Error::invalid(flag, v, describe(lo, hi)))
    }
}

/// A finite number > 0.
pub fn positive(flag: &'static str, v: f64) -> Result<f64> {
    number(flag, v, Excl(0.0), Open)
}

/// `A,B`: two finite numbers (`expected` says what in the error naming `flag`).
pub fn pair(flag: &'static str, s: &str, expected: &str) -> Result<[f64; 2]> {
    let v: Option<Vec<f64>> = s.split(',').map(|t| t.trim().parse::<f64>().ok()).collect();
    match v.as_deref() {
        Some(&[a, b]) if a.is_finite() && b.is_finite() => Ok([a, b]),
        _ => Err(Error::invalid(flag, s, format!("expected {expected}"))),
    }
}

/// A count within `lo..=hi`.
pub fn count(flag: &'static str, n: usize, lo: usize, hi: usize) -> Result<usize> {
    if (lo..=hi).contains(&n) {
        Ok(n)
    } else {
        Err(Error::invalid(
            flag,
            n,
            format!("must be within {lo}..={hi}"),
        ))
    }
}

/// Longest label (epoch) skyfix stores, characters.
pub const MAX_LABEL_CHARS: usize = 100;

/// A label (an epoch's) that prints on one line: not blank, no control characters, at most
/// [`MAX_LABEL_CHARS`].
pub fn label(flag: &'static str, s: &str) -> Result<()> {
    let why = if s.trim().is_empty() {
        "is empty"
    } else if s.chars().any(char::is_control) {
        "contains a control character (newline, tab...)"
    } else if s.chars().count() > MAX_LABEL_CHARS {
        "is longer than 100 characters"
    } else {
        return Ok(());
    };
    Err(Error::invalid(flag, s.escape_debug(), why))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_and_names() {
        assert_eq!(positive("spacing-m", 2.5).unwrap(), 2.5);
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = positive("spacing-m", bad).unwrap_err();
            assert_eq!(e.kind(), crate::ErrorKind::InvalidValue);
            assert!(e.to_string().contains("spacing-m"), "{e}");
        }
        let e = number("hfov-deg", 180.0, Excl(0.0), Excl(180.0)).unwrap_err();
        assert!(e.to_string().contains("> 0 and < 180"), "{e}");
        assert!(number("min-score", -1.0, Incl(-1.0), Incl(1.0)).is_ok());
        assert!(count("rotations", 0, 1, 72).is_err());
        assert!(label("epoch", "2020\nx").is_err());
        assert!(label("epoch", " ").is_err());
        assert!(label("epoch", "2020-summer").is_ok());
    }
}
