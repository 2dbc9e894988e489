//! vs-cli: the binaries of vservo (`src/bin/`): `fqi` (the main job and its sweeps),
//! `baselines` (IBVS/PBVS), `sim` (the simulator on its own) and `onboard` (the embedded
//! servo loop: camera frame in, action out). clap lives only here.
//!
//! This library is their shared command-line plumbing: flag parsers whose errors name the
//! valid range, and argument parsing whose usage errors are one line with exit status 2
//! (issue 11: every out-of-range flag is refused before any work starts).

use std::ops::RangeInclusive;

pub mod bag;
pub mod stress;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use vs_experiment::config::Method;
use vs_sim::cars::CarSet;

/// `--cars`' values: `train` or `novel` (clap lists them on a bad value).
pub fn car_set_parser() -> impl TypedValueParser<Value = CarSet> {
    PossibleValuesParser::new(CarSet::ALL.map(CarSet::name)).map(|s| {
        s.parse::<CarSet>()
            .expect("clap admits only the car sets' names")
    })
}

/// `--methods`' values: the methods' config names (clap lists them on a bad value).
pub fn method_parser() -> impl TypedValueParser<Value = Method> {
    PossibleValuesParser::new(Method::ALL.map(Method::key)).map(|s| {
        s.parse::<Method>()
            .expect("clap admits only the methods' names")
    })
}

/// A clap value parser for a flag of type `T` in `range` (its error names the range).
fn value_in<T>(
    range: RangeInclusive<T>,
) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync + 'static
where
    T: std::str::FromStr + PartialOrd + std::fmt::Display + Clone + Send + Sync + 'static,
{
    move |s: &str| match s.trim().parse::<T>() {
        Ok(v) if range.contains(&v) => Ok(v),
        _ => Err(format!("valid {}..={}", range.start(), range.end())),
    }
}

/// A clap value parser for an integer flag in `range` (its error names the range).
pub fn int_in(
    range: RangeInclusive<usize>,
) -> impl Fn(&str) -> Result<usize, String> + Clone + Send + Sync + 'static {
    value_in(range)
}

/// A clap value parser for a number flag in `range` (NaN is never in it).
pub fn float_in(
    range: RangeInclusive<f32>,
) -> impl Fn(&str) -> Result<f32, String> + Clone + Send + Sync + 'static {
    value_in(range)
}

/// A clap value parser for a seed (any u64).
pub fn parse_seed(s: &str) -> Result<u64, String> {
    s.trim()
        .parse()
        .map_err(|_| format!("valid 0..={}", u64::MAX))
}

/// clap's rendered usage error in one line: the error with its hints (possible values, a
/// similar flag), without the usage synopsis.
pub fn one_line_usage(text: &str) -> String {
    let parts: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with("Usage:") && !l.starts_with("For more"))
        .collect();
    if parts.is_empty() {
        "error: bad arguments".into()
    } else {
        parts.join(" ")
    }
}

/// Parse the command line; `--help` and `--version` print in full and exit 0, a usage error
/// prints one line and exits with status 2.
pub fn parse_args<T: clap::Parser>() -> T {
    match T::try_parse() {
        Ok(t) => t,
        Err(e) if !e.use_stderr() => e.exit(),
        Err(e) => {
            eprintln!("{}", one_line_usage(&e.render().to_string()));
            std::process::exit(2);
        }
    }
}

/// Pass on to stderr, once each, what the servo's parsers noted while reading the command
/// line or a config: an old spelling read as its new one (box mode "box" as "exact").
pub fn print_spelling_notes() {
    for note in vs_dynamics::servo::take_spelling_notes() {
        eprintln!("note: {note}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parsers_name_the_range_and_usage_errors_fit_one_line() {
        let p = int_in(1..=100);
        assert_eq!(p("7"), Ok(7));
        for bad in ["0", "101", "-1", "x", ""] {
            assert_eq!(p(bad), Err("valid 1..=100".to_string()), "{bad:?}");
        }
        let f = float_in(0.0..=30.0);
        assert_eq!(f("2.5"), Ok(2.5));
        for bad in ["-0.5", "31", "NaN", "inf"] {
            assert!(f(bad).is_err(), "{bad:?}");
        }
        assert!(parse_seed("-1").is_err() && parse_seed("18446744073709551615").is_ok());
        let clap_text = "error: invalid value 'foo' for '--methods <METHODS>'\n  [possible values: zero, fqi]\n\nFor more information, try '--help'.\n";
        assert_eq!(
            one_line_usage(clap_text),
            "error: invalid value 'foo' for '--methods <METHODS>' [possible values: zero, fqi]"
        );
    }
}
