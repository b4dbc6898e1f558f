//! Bounded values for numeric command-line flags, shared by every command of `nina` and by
//! `nina-train` (which includes this file): each parser takes the range a flag allows, so a value
//! outside it (a NaN, a negative duration, a count that would overflow an allocation) is refused
//! while the command line is parsed, before anything is read or allocated, and [`parse`] prints the
//! refusal as one line naming the flag and the range, with exit code 1.
//!
//! Use them as clap value parsers:
//!
//! ```ignore
//! #[arg(long, default_value_t = 1.0, value_parser = flags::seconds(0.001, 3600.0))]
//! seconds: f64,
//! #[arg(long, value_delimiter = ',', value_parser = flags::count(1, 4096))]
//! batch: Vec<usize>,
//! ```
//!
//! This module depends on clap and std only, so any binary of the workspace can include it; each
//! binary uses a subset of the parsers.
#![allow(dead_code)]

use std::fmt::Display;
use std::str::FromStr;
use std::time::Duration;

/// An integer of type `T` in `[min, max]` (counts, sizes, steps, ids). Anything else, a negative
/// number, a fraction or a value past `T` included, is refused naming the range.
pub fn int<T>(min: T, max: T) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync + 'static
where
    T: FromStr + PartialOrd + Display + Copy + Send + Sync + 'static,
{
    move |s: &str| {
        let range = || format!("expected an integer in [{min}, {max}]");
        let v: T = s.trim().parse().map_err(|_| range())?;
        if v < min || v > max {
            return Err(range());
        }
        Ok(v)
    }
}

/// A count (`usize`) in `[min, max]`: batch sizes, sample counts, runs, widths.
pub fn count(
    min: usize,
    max: usize,
) -> impl Fn(&str) -> Result<usize, String> + Clone + Send + Sync + 'static {
    int(min, max)
}

/// A finite `f64` in `[min, max]` (learning rates, weights, probabilities). NaN and the infinities
/// are refused whatever the range.
pub fn float(
    min: f64,
    max: f64,
) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |s: &str| finite(s, min, max, "a finite number")
}

/// A probability that must stay below 1 (dropout): a finite `f64` in `[0, 1)`.
pub fn fraction() -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    |s: &str| {
        let range = || "expected a finite number in [0, 1)".to_string();
        let v: f64 = s.trim().parse().map_err(|_| range())?;
        if !(0.0..1.0).contains(&v) {
            return Err(range());
        }
        Ok(v)
    }
}

/// A finite `f32` in `[min, max]` (temperatures).
pub fn float32(
    min: f32,
    max: f32,
) -> impl Fn(&str) -> Result<f32, String> + Clone + Send + Sync + 'static {
    move |s: &str| finite(s, f64::from(min), f64::from(max), "a finite number").map(|v| v as f32)
}

/// A finite `f64` in `[min, max]` as seconds (time budgets), in f64 seconds.
pub fn seconds(
    min: f64,
    max: f64,
) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |s: &str| finite(s, min, max, "a finite number of seconds")
}

/// A duration given in seconds (a finite `f64` in `[min, max]`), as a [`Duration`]: timeouts and
/// intervals. `Duration::from_secs_f64` panics on a NaN, a negative value or an overflow; this
/// never does.
pub fn duration(
    min: f64,
    max: f64,
) -> impl Fn(&str) -> Result<Duration, String> + Clone + Send + Sync + 'static {
    move |s: &str| {
        finite(s, min, max, "a finite number of seconds")
            .and_then(|v| Duration::try_from_secs_f64(v).map_err(|e| e.to_string()))
    }
}

/// A non-empty name of at most `max` bytes (keys, labels).
pub fn name(max: usize) -> impl Fn(&str) -> Result<String, String> + Clone + Send + Sync + 'static {
    move |s: &str| {
        if s.is_empty() || s.len() > max {
            return Err(format!("expected a non-empty name of at most {max} bytes"));
        }
        Ok(s.to_string())
    }
}

fn finite(s: &str, min: f64, max: f64, what: &str) -> Result<f64, String> {
    let range = || format!("expected {what} in [{min}, {max}]");
    let v: f64 = s.trim().parse().map_err(|_| range())?;
    if !v.is_finite() || v < min || v > max {
        return Err(range());
    }
    Ok(v)
}

/// Parses the command line. `--help` and `--version` print as clap prints them, and usage errors
/// (an unknown flag, a missing argument) are clap's, exit code 2; a value a flag refuses (out of its
/// range, not a number, not one of its choices) is one line on stderr,
/// `error: invalid value 'V' for --FLAG: expected ...`, and exit code 1, as every other refusal.
pub fn parse<C: clap::Parser>() -> C {
    match C::try_parse() {
        Ok(c) => c,
        Err(e) => match one_line(&e) {
            Some(line) => {
                eprintln!("error: {line}");
                std::process::exit(1);
            }
            None => e.exit(),
        },
    }
}

/// The one-line form of a value error, or `None` for the errors clap should print itself.
pub fn one_line(e: &clap::Error) -> Option<String> {
    use clap::error::{ContextKind, ContextValue, ErrorKind};
    if !matches!(
        e.kind(),
        ErrorKind::InvalidValue | ErrorKind::ValueValidation | ErrorKind::InvalidUtf8
    ) {
        return None;
    }
    let text = |k: ContextKind| match e.get(k) {
        Some(ContextValue::String(s)) => Some(s.clone()),
        _ => None,
    };
    // "--seconds <SECONDS>" -> "--seconds"; a positional stays "<MODEL>".
    let flag = text(ContextKind::InvalidArg).map(|a| match a.split_once(' ') {
        Some((f, _)) if f.starts_with('-') => f.to_string(),
        _ => a,
    });
    let value = text(ContextKind::InvalidValue).unwrap_or_default();
    let reason = match (e.get(ContextKind::ValidValue), std::error::Error::source(e)) {
        (Some(ContextValue::Strings(v)), _) => format!("expected one of {}", v.join(", ")),
        (_, Some(src)) => src.to_string(),
        _ => String::new(),
    };
    let mut line = match flag {
        Some(f) => format!("invalid value '{value}' for {f}"),
        None => format!("invalid value '{value}'"),
    };
    if !reason.is_empty() {
        line.push_str(": ");
        line.push_str(&reason);
    }
    // The range and the value as the user typed them, never more than one line.
    Some(line.replace(['\n', '\r'], " "))
}
