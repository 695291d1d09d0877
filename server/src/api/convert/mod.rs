//! Conversions between ciql.v1 messages and domain types, each written once. Checks that
//! need only the request happen here, with the request's field names in the errors. One
//! file per service; the helpers they share are here.

use crate::error::{Error, Result};
use crate::sim::registry;

mod datasets;
mod envs;
mod jobs;
mod policies;
mod sweeps;

pub use datasets::*;
pub use envs::*;
pub use jobs::*;
pub use policies::*;
pub use sweeps::*;

/// A name users pick: 1 to 100 of letters, digits, '.', '_', '-'.
pub fn name(field: &str, value: &str) -> Result<()> {
    if value.is_empty() || value.len() > 100 {
        return Err(Error::invalid(
            field,
            format!(
                "{}: a name has 1 to 100 characters, not {}",
                crate::error::quote(value),
                value.chars().count()
            ),
        ));
    }
    if let Some(c) =
        value.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-')))
    {
        return Err(Error::invalid(
            field,
            format!(
                "{}: {} is not a letter, digit, '.', '_' or '-'",
                crate::error::quote(value),
                crate::error::quote(&c.to_string())
            ),
        ));
    }
    Ok(())
}

/// A request's training seeds (none: seed 0), each within [`crate::bounds::train::SEED`]
/// (the stores keep them in signed 64-bit columns), at most `count` of them.
fn seeds(asked: &[u64], count: crate::bounds::Bound<usize>) -> Result<Vec<u64>> {
    if asked.is_empty() {
        return Ok(vec![0]);
    }
    count.check_as("seeds", asked.len())?;
    for (i, &seed) in asked.iter().enumerate() {
        crate::bounds::train::SEED.check_as(&format!("seeds[{i}]"), seed)?;
    }
    Ok(asked.to_vec())
}

/// Refuses a grid axis that names a value twice (the sweep would train identical jobs and
/// its report could not tell their cells apart), naming the field and the value.
pub fn once<T: PartialEq + std::fmt::Debug>(field: &str, values: &[T]) -> Result<()> {
    for (i, v) in values.iter().enumerate() {
        if let Some(first) = values[..i].iter().position(|w| w == v) {
            let debug = format!("{v:?}");
            // Strings are quoted (and cut, escaped); numbers are shown as they are.
            let shown = if debug.starts_with('"') {
                crate::error::quote(debug.trim_matches('"'))
            } else {
                debug
            };
            return Err(Error::invalid(
                format!("{field}[{i}]"),
                format!("{shown} is named twice (also at {field}[{first}]); name each value once"),
            ));
        }
    }
    Ok(())
}

/// The env a request names (`None`: its datasets') and its device (`cpu` when empty).
fn env_and_device(env: &str, device: &str) -> Result<(Option<String>, String)> {
    let env = (!env.is_empty()).then(|| registry::spec(env).map(|s| s.id)).transpose()?;
    let device = if device.is_empty() { "cpu".to_owned() } else { device.to_owned() };
    crate::learn::parse_device(&device)?;
    Ok((env, device))
}
