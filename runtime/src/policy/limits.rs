//! The limits of one request, checked with checked arithmetic before anything is allocated or run:
//! observations, samples per observation, their product (rows), and the bytes of the result. One set
//! for every front end; a server may raise or lower them with its flags, and a refusal names the
//! limit, the value and how to change it.

use crate::error::{NinaError, Result};

/// Bounds on one request.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Observations in one request (B).
    pub max_obs: usize,
    /// Samples per observation (n).
    pub max_samples: usize,
    /// B x n: the chunks one request computes.
    pub max_rows: usize,
    /// Bytes of one result as f32 (actions or latents, plus one log p per row).
    pub max_result_bytes: usize,
    /// How a user changes `max_rows` and `max_result_bytes` on this front end (e.g. "--max-rows /
    /// --max-result-bytes"); `None` where they are fixed.
    pub how_to_raise: Option<String>,
}

/// The default result bound: 4 MiB, half of `nina serve`'s default frame limit, so one reply
/// always fits a frame.
pub const DEFAULT_MAX_RESULT_BYTES: usize = 4 << 20;

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_obs: 4096,
            max_samples: 4096,
            max_rows: 1 << 16,
            max_result_bytes: DEFAULT_MAX_RESULT_BYTES,
            how_to_raise: None,
        }
    }
}

impl Limits {
    /// Sets the words a refusal uses to say how to change the bounds.
    pub fn raised_by(mut self, how: impl Into<String>) -> Self {
        self.how_to_raise = Some(how.into());
        self
    }

    fn tail(&self) -> String {
        match &self.how_to_raise {
            Some(h) => format!("; {h} changes it"),
            None => String::new(),
        }
    }

    /// Checks B, n, B x n and the result size for chunks of `flat` floats; returns the row count.
    /// `obs_name` and `samples_name` are what the front end calls the two counts.
    pub fn check(
        &self,
        n_obs: usize,
        n_samples: usize,
        flat: usize,
        obs_name: &str,
        samples_name: &str,
    ) -> Result<usize> {
        if n_obs == 0 {
            return Err(NinaError::input(obs_name, "must be at least 1"));
        }
        if n_samples == 0 {
            return Err(NinaError::input(samples_name, "must be at least 1"));
        }
        if n_obs > self.max_obs {
            return Err(NinaError::input(
                obs_name,
                format!(
                    "{n_obs} observations exceed the limit of {} per request",
                    self.max_obs
                ),
            ));
        }
        if n_samples > self.max_samples {
            return Err(NinaError::input(
                samples_name,
                format!(
                    "{n_samples} samples per observation exceed the limit of {}",
                    self.max_samples
                ),
            ));
        }
        let rows = n_obs
            .checked_mul(n_samples)
            .filter(|&r| r <= self.max_rows)
            .ok_or_else(|| {
                NinaError::input(
                    samples_name,
                    format!(
                        "{n_obs} observations x {n_samples} samples exceed the limit of {} chunks per request (max rows){}",
                        self.max_rows,
                        self.tail()
                    ),
                )
            })?;
        let bytes = rows
            .checked_mul(flat.saturating_add(1))
            .and_then(|v| v.checked_mul(4));
        match bytes {
            Some(b) if b <= self.max_result_bytes => Ok(rows),
            _ => Err(NinaError::input(
                samples_name,
                format!(
                    "{rows} chunks of {flat} floats (with log p) make a result of {} bytes, over the limit of {} bytes (max result bytes){}",
                    bytes.map_or_else(|| "more than 2^64".to_string(), |b| b.to_string()),
                    self.max_result_bytes,
                    self.tail()
                ),
            )),
        }
    }

    /// The most samples of one observation a request may ask for with chunks of `flat` floats.
    pub fn max_samples_for(&self, flat: usize) -> usize {
        let by_bytes = self.max_result_bytes / (4 * flat.saturating_add(1)).max(1);
        self.max_samples.min(self.max_rows).min(by_bytes)
    }
}

/// Requests whose buffers take less than this are not probed: every request within the default
/// limits, so the probe costs nothing on the fast path.
const PROBE_BYTES: usize = 64 << 20;

fn gb(bytes: usize) -> String {
    format!("{:.1} GB", bytes as f64 / 1e9)
}

/// What the OS says is available (Linux `MemAvailable`), where it says.
fn available_bytes() -> Option<usize> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: usize = line.split_whitespace().nth(1)?.parse().ok()?;
    kb.checked_mul(1024)
}

/// Checks that the host buffers of a request of `rows` chunks of `flat` floats (its noise or given
/// chunks, its result and its log p, f32 each) can be allocated, whatever the limits were raised
/// to: a request that needs more than the OS can give, or more than it says is available, is a
/// [`NinaError::Memory`] naming `samples_name`, not an allocation failure that aborts the process.
pub fn check_memory(rows: usize, flat: usize, samples_name: &str) -> Result<()> {
    let bytes = flat
        .checked_mul(2)
        .and_then(|f| f.checked_add(1))
        .and_then(|f| f.checked_mul(rows))
        .and_then(|v| v.checked_mul(4));
    let refuse = |what: String| NinaError::Memory {
        name: samples_name.to_string(),
        reason: format!("{rows} chunks of {flat} floats need {what} of memory for their buffers"),
    };
    let Some(bytes) = bytes else {
        return Err(refuse("more than 2^64 bytes".into()));
    };
    if bytes < PROBE_BYTES {
        return Ok(());
    }
    if let Some(avail) = available_bytes().filter(|&a| bytes > a) {
        return Err(refuse(format!(
            "{}, more than this machine has available ({})",
            gb(bytes),
            gb(avail)
        )));
    }
    // Reserved (address space only, nothing touched) and given back at once.
    let mut probe: Vec<u8> = Vec::new();
    probe.try_reserve_exact(bytes).map_err(|_| {
        refuse(format!(
            "{}, more than this machine can allocate",
            gb(bytes)
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_bound_names_itself_and_the_value() {
        let l = Limits::default().raised_by("--max-rows / --max-result-bytes");
        assert_eq!(l.check(2, 3, 70, "batch", "num_samples").unwrap(), 6);
        let e = l.check(0, 3, 70, "batch", "num_samples").unwrap_err();
        assert!(e.to_string().contains("input `batch`"), "{e}");
        let e = l.check(1, 0, 70, "batch", "num_samples").unwrap_err();
        assert!(e.to_string().contains("input `num_samples`"), "{e}");
        let e = l.check(5000, 1, 70, "batch", "num_samples").unwrap_err();
        assert!(e.to_string().contains("5000 observations"), "{e}");
        let e = l.check(4096, 4096, 70, "batch", "num_samples").unwrap_err();
        assert!(
            e.to_string().contains("max rows") && e.to_string().contains("--max-rows"),
            "{e}"
        );
        let e = l.check(512, 100, 70, "batch", "num_samples").unwrap_err();
        let s = e.to_string();
        assert!(
            s.contains("51200 chunks") && s.contains("4194304") && s.contains("--max-result-bytes"),
            "{s}"
        );
        let huge = Limits {
            max_obs: usize::MAX,
            max_samples: usize::MAX,
            max_rows: usize::MAX,
            max_result_bytes: usize::MAX,
            how_to_raise: None,
        };
        let e = huge
            .check(1 << 40, 1 << 40, 70, "batch", "--n")
            .unwrap_err();
        assert!(e.to_string().contains("input `--n`"), "{e}");
        assert_eq!(l.max_samples_for(70), 4096.min((4 << 20) / (4 * 71)));
    }

    #[test]
    fn a_request_the_machine_cannot_hold_is_refused_not_allocated() {
        assert!(check_memory(4096, 70, "n").is_ok());
        for rows in [1usize << 50, usize::MAX / 3] {
            let e = check_memory(rows, 20, "n").unwrap_err();
            assert!(matches!(e, NinaError::Memory { .. }), "{e:?}");
            assert!(e.to_string().starts_with("input `n`: "), "{e}");
        }
    }
}
