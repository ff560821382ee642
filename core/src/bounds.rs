//! The bounds of numeric command-line values that more than one binary
//! takes, as clap value parsers (plain functions of the text): a value out
//! of bounds is refused when the command line is read, naming the bound,
//! never turned into a panic later (`Duration::from_secs_f64` of 1e20, a
//! thread pool of 2^32 threads).

/// The longest wait or interval any flag takes, in seconds (about 115
/// days: longer than any run).
pub const MAX_SECONDS: f64 = 1e7;

/// The most threads a flag may ask for.
pub const MAX_THREADS: u16 = 4096;

/// A number of seconds: finite, 0 to [`MAX_SECONDS`].
pub fn seconds(text: &str) -> Result<f64, String> {
    let v: f64 = text.trim().parse().map_err(|_| format!("`{text}` is not a number of seconds"))?;
    if !(0.0..=MAX_SECONDS).contains(&v) {
        return Err(format!("{text} s is outside 0..={MAX_SECONDS:e} s"));
    }
    Ok(v)
}

/// A number of seconds above zero: finite, up to [`MAX_SECONDS`].
pub fn positive_seconds(text: &str) -> Result<f64, String> {
    match seconds(text)? {
        v if v > 0.0 => Ok(v),
        _ => Err(format!("{text} s: must be more than 0")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seconds_out_of_bounds_are_refused_naming_the_bound() {
        assert_eq!(seconds("2.5"), Ok(2.5));
        assert_eq!(seconds("0"), Ok(0.0));
        for bad in ["1e20", "inf", "-inf", "nan", "-1", "x", ""] {
            assert!(seconds(bad).is_err(), "{bad}");
        }
        assert!(positive_seconds("0").unwrap_err().contains("more than 0"));
        assert!(seconds("1e20").unwrap_err().contains("0..=1e7"));
    }
}
