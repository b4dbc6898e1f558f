//! The closed-loop LASA rollout, ported from the demo page's `web/www/rollout.js` so the window, the
//! screenshot and the browser draw the same paths from the same seed.
//!
//! K samples start at one state: one call with n = K gives every sample its first chunk of T
//! velocities (exactly `nina sample --obs START --n K --seed SEED`); after that each sample re-plans on
//! its own (n = 1, seed `mix_seed(seed, chunk, sample)`) from the state it reached, until it is within
//! [`NEAR`] of the origin, leaves |s| > [`FAR`], turns non-finite, or has used `max_chunks`. States are
//! integrated in f64 (JavaScript numbers) and rounded to f32 for the observation (the page's
//! `Float32Array`), as the page does. Every call goes through the policy front door `nina sample` uses
//! (`Policy::prepare` then `Policy::execute`, `Noise::Seed`, clamped, with log p).

use anyhow::{Context, Result};
use nina_runtime::policy::{InputNames, Noise, Observation, Output, Policy, Request, Work};
use serde::Serialize;
use std::time::Instant;

/// "Near the origin": the goal ring, state units.
pub const NEAR: f64 = 0.02;
/// A sample that wanders this far out is stopped.
pub const FAR: f64 = 3.0;
pub const MAX_CHUNKS: usize = 30;

/// Seed of sample `sample`'s chunk `chunk` (chunk >= 1), from the rollout's seed: rollout.js's
/// `mixSeed` bit for bit (Math.imul is a wrapping u32 multiply; `>>>` a logical shift).
pub fn mix_seed(seed: u64, chunk: u32, sample: u32) -> u32 {
    let lo = (seed & 0xffff_ffff) as u32;
    let hi = (seed >> 32) as u32;
    let mut h = lo
        ^ hi.wrapping_mul(0x27d4_eb2f)
        ^ chunk.wrapping_add(1).wrapping_mul(0x9e37_79b1)
        ^ sample.wrapping_add(1).wrapping_mul(0x85eb_ca77);
    h = (h ^ (h >> 16)).wrapping_mul(0x7feb_352d);
    h = (h ^ (h >> 15)).wrapping_mul(0x846c_a68b);
    h ^ (h >> 16)
}

/// What one rollout (or, for models without a 2-D picture, one set of chunks) is drawn from.
#[derive(Clone, Debug, PartialEq)]
pub struct Params {
    /// The start state (LASA: the pen position; other models: the raw observation).
    pub start: Vec<f64>,
    pub task: usize,
    pub k: usize,
    pub temperature: f32,
    pub seed: u64,
    pub max_chunks: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct Sample {
    /// Every state visited, the start first (LASA only).
    pub states: Vec<[f64; 2]>,
    /// Index into `states` where each chunk began (0 first).
    pub replans: Vec<usize>,
    /// log p of each chunk (NaN for a policy without a density).
    pub logps: Vec<f32>,
    /// The observation each chunk was sampled for (f32, as the policy saw it).
    pub obs: Vec<Vec<f32>>,
    /// The seed of each chunk's call (the first is the rollout's, shared by the K samples of one call).
    pub seeds: Vec<u64>,
    /// Each chunk's actions, [T, D] row-major, clamped to [-1, 1].
    pub chunks: Vec<Vec<f32>>,
    /// running, reached, diverged, non-finite, budget.
    pub status: &'static str,
}

/// One policy call: how many samples and how long `prepare` + `execute` took.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Call {
    pub n: usize,
    pub ms: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Rollout {
    pub samples: Vec<Sample>,
    pub calls: Vec<Call>,
    /// Wall time of the whole rollout.
    pub ms: f64,
}

/// One call through the front door, as `nina sample` makes it.
pub fn call(
    policy: &mut Policy,
    obs: &[f32],
    task: usize,
    n: usize,
    temperature: f32,
    seed: u64,
) -> Result<(Output, f64)> {
    let density = policy.kind().has_density();
    let req = Request {
        obs: Observation::Either {
            values: obs.into(),
            tasks: vec![task].into(),
        },
        n_obs: 1,
        n_samples: Some(n),
        work: Work::Sample {
            noise: Noise::Seed(seed),
            temperature,
            clamp: true,
            log_prob: density,
        },
        names: InputNames::CLI,
    };
    let t0 = Instant::now();
    let prepared = policy.prepare(req)?;
    let out = policy.execute(&prepared).context("sampling")?;
    Ok((out, t0.elapsed().as_secs_f64() * 1e3))
}

fn logp_of(out: &Output, i: usize) -> f32 {
    out.log_prob.as_ref().map_or(f32::NAN, |l| l[i])
}

fn apply_chunk(s: &mut Sample, a2s: f64, actions: &[f32], logp: f32, density: bool, max: usize) {
    let [mut x, mut y] = *s
        .states
        .last()
        .expect("a sample starts with its start state");
    for a in actions.chunks_exact(2) {
        x += a2s * f64::from(a[0]);
        y += a2s * f64::from(a[1]);
        s.states.push([x, y]);
    }
    s.logps.push(logp);
    s.chunks.push(actions.to_vec());
    s.replans.push(s.states.len() - 1);
    let r = x.hypot(y);
    s.status = if !r.is_finite() || (density && !logp.is_finite()) {
        "non-finite"
    } else if r < NEAR {
        "reached"
    } else if r > FAR {
        "diverged"
    } else if s.logps.len() >= max {
        "budget"
    } else {
        "running"
    };
}

/// The LASA closed-loop rollout (2-D state, 2-D action), `a2s` the velocity-to-state scale.
pub fn lasa(policy: &mut Policy, p: &Params, a2s: f64) -> Result<Rollout> {
    let t0 = Instant::now();
    let cfg = policy.config();
    let (t, d) = (cfg.act_window_size, cfg.action_dim);
    anyhow::ensure!(
        d == 2 && p.start.len() == 2,
        "a LASA rollout needs a 2-D state and action"
    );
    let density = policy.kind().has_density();
    let td = t * d;
    let start = [p.start[0], p.start[1]];
    let mut samples: Vec<Sample> = (0..p.k)
        .map(|_| Sample {
            states: vec![start],
            replans: vec![0],
            logps: vec![],
            obs: vec![],
            seeds: vec![],
            chunks: vec![],
            status: "running",
        })
        .collect();
    let mut calls = Vec::new();
    let obs0 = [start[0] as f32, start[1] as f32];
    let (out, ms) = call(policy, &obs0, p.task, p.k, p.temperature, p.seed)?;
    calls.push(Call { n: p.k, ms });
    for (i, s) in samples.iter_mut().enumerate() {
        s.obs.push(obs0.to_vec());
        s.seeds.push(p.seed);
        let lp = logp_of(&out, i);
        apply_chunk(
            s,
            a2s,
            &out.values[i * td..(i + 1) * td],
            lp,
            density,
            p.max_chunks,
        );
    }
    for c in 1..p.max_chunks {
        if samples.iter().all(|s| s.status != "running") {
            break;
        }
        for (i, s) in samples.iter_mut().enumerate() {
            if s.status != "running" {
                continue;
            }
            let [x, y] = *s.states.last().expect("non-empty");
            let obs = [x as f32, y as f32];
            let seed = u64::from(mix_seed(p.seed, c as u32, i as u32));
            let (out, ms) = call(policy, &obs, p.task, 1, p.temperature, seed)?;
            calls.push(Call { n: 1, ms });
            s.obs.push(obs.to_vec());
            s.seeds.push(seed);
            let lp = logp_of(&out, 0);
            apply_chunk(s, a2s, &out.values[..td], lp, density, p.max_chunks);
        }
    }
    Ok(Rollout {
        samples,
        calls,
        ms: t0.elapsed().as_secs_f64() * 1e3,
    })
}

/// Models without a 2-D picture (MetaWorld): K chunks for one observation, one call.
pub fn chunks(policy: &mut Policy, p: &Params) -> Result<Rollout> {
    let t0 = Instant::now();
    let cfg = policy.config();
    let td = cfg.act_window_size * cfg.action_dim;
    let obs: Vec<f32> = p.start.iter().map(|&v| v as f32).collect();
    let (out, ms) = call(policy, &obs, p.task, p.k, p.temperature, p.seed)?;
    let samples = (0..p.k)
        .map(|i| Sample {
            states: vec![],
            replans: vec![],
            logps: vec![logp_of(&out, i)],
            obs: vec![obs.clone()],
            seeds: vec![p.seed],
            chunks: vec![out.values[i * td..(i + 1) * td].to_vec()],
            status: "chunk",
        })
        .collect();
    Ok(Rollout {
        samples,
        calls: vec![Call { n: p.k, ms }],
        ms: t0.elapsed().as_secs_f64() * 1e3,
    })
}

/// Median of the calls with n samples (`None` when there were none).
pub fn median_ms(calls: &[Call], many: bool) -> Option<f64> {
    let mut v: Vec<f64> = calls
        .iter()
        .filter(|c| (c.n > 1) == many)
        .map(|c| c.ms)
        .collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let h = v.len() / 2;
    Some(if v.len() % 2 == 1 {
        v[h]
    } else {
        (v[h - 1] + v[h]) / 2.0
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mix_seed_matches_rollout_js() {
        // Values from node: `mixSeed(0, 1, 0)`, `mixSeed(7, 3, 5)`, `mixSeed(2 ** 40 + 3, 29, 15)`.
        assert_eq!(mix_seed(0, 1, 0), JS[0]);
        assert_eq!(mix_seed(7, 3, 5), JS[1]);
        assert_eq!(mix_seed((1 << 40) + 3, 29, 15), JS[2]);
    }
    const JS: [u32; 3] = [706_246_470, 3_309_241_140, 534_144_881];
}
