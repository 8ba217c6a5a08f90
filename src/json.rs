//! JSON as skyfix prints it: numbers to 15 significant digits, so that the noise of binary
//! floating point (`5.9999999999999995e-05`) reads as the value it stands for (`0.00006`);
//! 15 digits keep every digit a computation carries (a degree of latitude to 1e-13).

use serde_json::Value;

/// Significant digits a printed number keeps.
const DIGITS: usize = 15;

/// `x` rounded to [`DIGITS`] significant digits.
pub fn round(x: f64) -> f64 {
    if !x.is_finite() || x == 0.0 {
        return x;
    }
    format!("{x:.prec$e}", prec = DIGITS - 1)
        .parse()
        .unwrap_or(x)
}

/// Rounds every non-integer number in `v`, in place.
pub fn tidy(v: &mut Value) {
    match v {
        Value::Number(n) if n.is_f64() => {
            if let Some(r) = n.as_f64().map(round).and_then(serde_json::Number::from_f64) {
                *n = r;
            }
        }
        Value::Array(a) => a.iter_mut().for_each(tidy),
        Value::Object(o) => o.values_mut().for_each(tidy),
        _ => {}
    }
}

/// `v` as a tidy JSON value.
pub fn to_value<T: serde::Serialize + ?Sized>(v: &T) -> serde_json::Result<Value> {
    let mut v = serde_json::to_value(v)?;
    tidy(&mut v);
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn float_noise_goes_and_real_digits_stay() {
        let mut v = serde_json::json!({
            "a": 0.1 * 3.0 * 2e-4,
            "b": [46.84294097493217, 26.548308256539336],
            "n": 12,
            "t": 1_734_567_890.125,
        });
        tidy(&mut v);
        assert_eq!(
            v.to_string(),
            r#"{"a":0.00006,"b":[46.8429409749322,26.5483082565393],"n":12,"t":1734567890.125}"#
        );
    }
}
