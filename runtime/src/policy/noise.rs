//! The noise rule: base noise z ~ N(0, temperature^2 I) from a ChaCha8 stream (a fresh one per seed,
//! or the caller's), the same values on every platform (native and wasm32), and one temperature check.

use crate::error::{NinaError, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// A temperature must be finite and non-negative (0 gives the mode of the base distribution).
pub fn check_temperature(t: f32, name: &str) -> Result<()> {
    if t.is_finite() && t >= 0.0 {
        Ok(())
    } else {
        Err(NinaError::input(
            name,
            format!("must be finite and non-negative, got {t:?}"),
        ))
    }
}

/// Fills `out` with standard normal draws from `rng`, scaled by `temperature`.
pub fn gaussian_noise(rng: &mut ChaCha8Rng, out: &mut [f32], temperature: f32) {
    for v in out.iter_mut() {
        let e: f32 = StandardNormal.sample(rng);
        *v = e * temperature;
    }
}

/// The noise of a seeded request: a fresh ChaCha8 stream for `seed`.
pub fn seeded_noise(seed: u64, out: &mut [f32], temperature: f32) {
    gaussian_noise(&mut ChaCha8Rng::seed_from_u64(seed), out, temperature)
}

/// Draws `len` values for a request: the temperature is checked first, and a temperature so large
/// that a draw overflows f32 is refused naming it.
pub(crate) fn draw(
    rng: &mut ChaCha8Rng,
    len: usize,
    temperature: f32,
    name: &str,
) -> Result<Vec<f32>> {
    check_temperature(temperature, name)?;
    let mut z = Vec::new();
    z.try_reserve_exact(len).map_err(|_| NinaError::Memory {
        name: name.to_string(),
        reason: format!("cannot allocate the base noise ({len} floats)"),
    })?;
    z.resize(len, 0.0);
    gaussian_noise(rng, &mut z, temperature);
    if let Some(v) = z.iter().find(|v| !v.is_finite()) {
        return Err(NinaError::input(
            name,
            format!("{temperature:?} makes the base noise overflow f32 (a draw became {v}); use a temperature near 1"),
        ));
    }
    Ok(z)
}
