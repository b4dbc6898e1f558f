//! The CPU fast path: hand-written f32 with load-time precomputation (transposed weights, W and W^-1 of
//! every PLU computed once in f64, fused first layers) and per-observation context (cond_proj and every
//! coupling's conditioning term), batched over samples. Scratch buffers live in the executor, so a call
//! allocates nothing once a batch size has been seen. Builds for wasm32 (the browser fallback).

pub mod fastmath;
mod gemm;
mod kernels;
mod mlp;
mod panels;
pub mod peak;
mod step;
mod team;
mod trans;

pub use team::{free_helpers, helper_jobs, serve_as_helper};
pub use trans::Snapshot;

use super::pack::ContextPack;
use super::{assert_prepared, log_normal, BackendInfo, Executor, ForwardOut, InverseOut};
use crate::config::{Backbone, FlowConfig};
use crate::error::Result;
use crate::model::NinaModel;
use fastmath::has_avx2_fma;
use kernels::Dense;
use step::Scratch;
use team::{Helper, Team};

enum Steps {
    Mlp(Vec<mlp::MlpStep>),
    Trans(Vec<trans::TransStep>),
}

/// The precomputed model, shared read-only by the worker threads.
struct Plan {
    cfg: FlowConfig,
    /// cond_proj, then every step's conditioning term: `exec::pack::ContextPack` in the padded layout.
    cond_proj: Dense,
    context: Dense,
    nctx: usize,
    /// Context values per step.
    ctx_len: usize,
    steps: Steps,
}

impl Plan {
    /// The per-observation context for every step, [K, ctx_len], into `ctx`.
    #[inline(always)]
    fn context<const FMA: bool>(
        &self,
        h: &[f32],
        c: &mut Vec<f32>,
        ctx: &mut Vec<f32>,
        team: Option<&Team>,
    ) {
        kernels::ensure(c, self.cond_proj.out);
        kernels::ensure(ctx, self.nctx);
        self.cond_proj
            .apply_on::<FMA>(team, h, h.len(), 1, c, self.cond_proj.out);
        self.context
            .apply_on::<FMA>(team, c, self.cond_proj.out, 1, ctx, self.nctx);
    }

    /// The largest product of a one-sample call (multiply-adds): whether a second thread can help
    /// at batch 1.
    fn largest_product(&self) -> usize {
        let ctx = (self.cond_proj.inp * self.cond_proj.ws).max(self.context.inp * self.context.ws);
        match &self.steps {
            Steps::Mlp(_) => ctx,
            Steps::Trans(steps) => steps
                .iter()
                .map(|s| s.largest_product())
                .fold(ctx, usize::max),
        }
    }

    /// Every step, in the direction asked, on `rows` rows of `x`; log-dets accumulate into `ld`.
    #[inline(always)]
    fn flow<const FMA: bool>(
        &self,
        x: &mut [f32],
        ld: &mut [f64],
        rows: usize,
        ctx: &[f32],
        sc: &mut Scratch,
        inverse: bool,
        team: Option<&Team>,
    ) {
        let (f, n) = (self.cfg.flat_dim(), self.ctx_len);
        match &self.steps {
            Steps::Mlp(steps) => {
                if inverse {
                    for (k, s) in steps.iter().enumerate().rev() {
                        s.inverse::<FMA>(x, f, rows, &ctx[k * n..(k + 1) * n], ld, sc);
                    }
                } else {
                    for (k, s) in steps.iter().enumerate() {
                        s.forward::<FMA>(x, f, rows, &ctx[k * n..(k + 1) * n], ld, sc);
                    }
                }
            }
            Steps::Trans(steps) => {
                if inverse {
                    for (k, s) in steps.iter().enumerate().rev() {
                        let c = &ctx[k * n..(k + 1) * n];
                        s.inverse::<FMA>(x, f, rows, c, ld, sc, team, &mut |_| {});
                    }
                } else {
                    for (k, s) in steps.iter().enumerate() {
                        let c = &ctx[k * n..(k + 1) * n];
                        s.forward::<FMA>(x, f, rows, c, ld, sc, team, &mut |_| {});
                    }
                }
            }
        }
    }
}

/// One worker's rows and scratch.
#[derive(Default)]
struct Worker {
    sc: Scratch,
    x: Vec<f32>,
    ld: Vec<f64>,
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn context_fma(
    plan: &Plan,
    h: &[f32],
    c: &mut Vec<f32>,
    ctx: &mut Vec<f32>,
    team: Option<&Team>,
) {
    plan.context::<true>(h, c, ctx, team)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn flow_fma(
    plan: &Plan,
    w: &mut Worker,
    rows: usize,
    ctx: &[f32],
    inverse: bool,
    team: Option<&Team>,
) {
    plan.flow::<true>(&mut w.x, &mut w.ld, rows, ctx, &mut w.sc, inverse, team)
}

/// Runs one worker's rows on the best instruction set available.
fn flow(
    plan: &Plan,
    w: &mut Worker,
    rows: usize,
    ctx: &[f32],
    inverse: bool,
    fma: bool,
    team: Option<&Team>,
) {
    #[cfg(target_arch = "x86_64")]
    if fma {
        // SAFETY: `fma` is true only when the CPU reported AVX2 and FMA.
        return unsafe { flow_fma(plan, w, rows, ctx, inverse, team) };
    }
    let _ = fma;
    plan.flow::<false>(&mut w.x, &mut w.ld, rows, ctx, &mut w.sc, inverse, team)
}

/// The context for one observation on the best instruction set available.
fn context(
    plan: &Plan,
    h: &[f32],
    c: &mut Vec<f32>,
    ctx: &mut Vec<f32>,
    fma: bool,
    team: Option<&Team>,
) {
    #[cfg(target_arch = "x86_64")]
    if fma {
        // SAFETY: `fma` is true only when the CPU reported AVX2 and FMA.
        return unsafe { context_fma(plan, h, c, ctx, team) };
    }
    let _ = fma;
    plan.context::<false>(h, c, ctx, team)
}

/// Rows per observation from which the samples are split across threads (below it, spawning costs
/// more than it saves: docs/performance.md).
const PAR_MIN_ROWS: usize = 16;

/// How many workers one observation's `n_samples` are split across, with `threads` threads.
fn parts_for(threads: usize, n_samples: usize) -> usize {
    if n_samples >= PAR_MIN_ROWS {
        threads.min(n_samples / 4).max(1)
    } else {
        1
    }
}

/// Equal shares of `chunk` rows, as many parts as that needs: with more threads than that (29
/// samples on 7 threads: chunks of 5) the last parts would start past the end. (parts, chunk).
fn shares(parts: usize, rows: usize) -> (usize, usize) {
    let chunk = rows.div_ceil(parts.max(1)).max(1);
    (rows.div_ceil(chunk).max(1), chunk)
}

/// The CPU executor.
pub struct CpuExec {
    plan: Plan,
    workers: Vec<Worker>,
    c: Vec<f32>,
    ctx: Vec<f32>,
    threads: usize,
    info: BackendInfo,
    /// AVX2 + FMA available (x86_64), detected at construction.
    fma: bool,
    /// A one-sample call has products large enough for a second thread to help (`team`).
    pair: bool,
    /// The thread that takes half of each large product when the samples cannot be split (started
    /// on the first such call).
    helper: Option<Helper>,
}

impl CpuExec {
    /// Precomputes the model for the CPU path (transposed weights, PLU W and W^-1 in f64, the context
    /// matrix), with the default thread count and the AVX2/FMA kernels where the CPU has them.
    pub fn new(model: &NinaModel) -> Self {
        let cfg = model.config.clone();
        let steps = match cfg.backbone {
            Backbone::Mlp => Steps::Mlp(
                model
                    .steps
                    .iter()
                    .map(|s| mlp::MlpStep::new(s, cfg.half_dim(), cfg.affine_dim))
                    .collect(),
            ),
            Backbone::Trans => Steps::Trans(
                model
                    .steps
                    .iter()
                    .map(|s| trans::TransStep::new(s, &cfg))
                    .collect(),
            ),
        };
        let pack = ContextPack::new(model);
        let (v, c, n) = (pack.v, pack.c, pack.nctx);
        let plan = Plan {
            cond_proj: Dense::from_cols(&pack.wp[..v * c], Some(&pack.wp[v * c..]), v, c),
            context: Dense::from_cols(&pack.m[..c * n], Some(&pack.m[c * n..]), c, n),
            nctx: n,
            ctx_len: pack.per_step,
            cfg,
            steps,
        };
        let pair = plan.largest_product() >= gemm::SPLIT_MACS;
        CpuExec {
            pair,
            helper: None,
            plan,
            workers: Vec::new(),
            c: Vec::new(),
            ctx: Vec::new(),
            threads: default_threads(),
            info: BackendInfo::cpu(),
            fma: has_avx2_fma(),
        }
    }

    /// Records why this path was chosen over a preferred one.
    pub fn with_fallback_reason(mut self, reason: impl Into<String>) -> Self {
        self.info.fallback_reason = Some(reason.into());
        self
    }

    /// Runs the portable kernels (what wasm32 and CPUs without AVX2/FMA run) even where the AVX2/FMA
    /// tiles are available (as `NINA_CPU_PORTABLE=1` does), e.g. to test or time them natively.
    pub fn with_portable_kernels(mut self) -> Self {
        self.fma = false;
        self
    }

    /// Worker threads for large sample batches (default: the available cores; 1 on wasm32).
    pub fn with_threads(mut self, n: usize) -> Self {
        self.threads = n.max(1);
        self
    }

    /// The number of worker threads large sample batches are split across.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Bytes of scratch this executor holds now (its workers' rows, log-dets and step scratch, and
    /// the per-observation context): what [`Executor::working_bytes`] bounds.
    pub fn held_bytes(&self) -> usize {
        let f = |v: &Vec<f32>| v.capacity() * 4;
        let workers: usize = self
            .workers
            .iter()
            .map(|w| {
                let s = &w.sc;
                f(&w.x)
                    + w.ld.capacity() * 8
                    + [&s.a, &s.b, &s.e, &s.s, &s.t, &s.x1, &s.tmp, &s.scores]
                        .into_iter()
                        .map(f)
                        .sum::<usize>()
            })
            .sum();
        workers + f(&self.c) + f(&self.ctx)
    }

    fn run(
        &mut self,
        h: &[f32],
        n_obs: usize,
        input: &[f32],
        n_samples: usize,
        inverse: bool,
    ) -> (Vec<f32>, Vec<f32>) {
        let parts = parts_for(self.threads, n_samples);
        // Too few samples to split: split the large products instead (`team`).
        let helper = if parts == 1 && (self.threads >= 2 || !Helper::KEPT) && self.pair {
            self.helper.take().or_else(|| Helper::spawn(self.fma))
        } else {
            None
        };
        let out = match &helper {
            Some(hp) => {
                let session = hp.session();
                self.run_parts(h, n_obs, input, n_samples, inverse, 1, Some(session.team()))
            }
            None => self.run_parts(h, n_obs, input, n_samples, inverse, parts, None),
        };
        if Helper::KEPT && helper.is_some() {
            self.helper = helper;
        }
        out
    }

    /// `run` with the samples split into `parts` workers (one per thread), or on one worker with
    /// a team.
    #[allow(clippy::too_many_arguments)]
    fn run_parts(
        &mut self,
        h: &[f32],
        n_obs: usize,
        input: &[f32],
        n_samples: usize,
        inverse: bool,
        parts: usize,
        team: Option<&Team>,
    ) -> (Vec<f32>, Vec<f32>) {
        let f = self.plan.cfg.flat_dim();
        let v = self.plan.cfg.vlm_dim;
        let rows = n_samples;
        // Equal shares of `chunk` rows, as many parts as that needs: with more threads than that
        // (29 samples on 7 threads: chunks of 5) the last parts would start past the end.
        let (parts, chunk) = shares(parts, rows);
        if self.workers.len() < parts {
            self.workers.resize_with(parts, Worker::default);
        }
        let mut out = vec![0.0f32; n_obs * rows * f];
        let mut lp = vec![0.0f32; n_obs * rows];
        for o in 0..n_obs {
            context(
                &self.plan,
                &h[o * v..(o + 1) * v],
                &mut self.c,
                &mut self.ctx,
                self.fma,
                team,
            );
            let obs_in = &input[o * rows * f..(o + 1) * rows * f];
            for (p, w) in self.workers[..parts].iter_mut().enumerate() {
                let (r0, r1) = (p * chunk, ((p + 1) * chunk).min(rows));
                kernels::ensure(&mut w.x, (r1 - r0) * f);
                w.x[..(r1 - r0) * f].copy_from_slice(&obs_in[r0 * f..r1 * f]);
                w.ld.clear();
                // Exactly what is needed (resize alone may double the capacity): `working_bytes`.
                w.ld.reserve_exact(r1 - r0);
                w.ld.resize(r1 - r0, 0.0);
            }
            let (plan, ctx, fma) = (&self.plan, &self.ctx[..], self.fma);
            let n_rows = |p: usize| ((p + 1) * chunk).min(rows).saturating_sub(p * chunk);
            let (first, rest) = self.workers[..parts].split_at_mut(1);
            if rest.is_empty() {
                flow(plan, &mut first[0], n_rows(0), ctx, inverse, fma, team);
            } else {
                std::thread::scope(|s| {
                    for (i, w) in rest.iter_mut().enumerate() {
                        let r = n_rows(i + 1);
                        s.spawn(move || flow(plan, w, r, ctx, inverse, fma, None));
                    }
                    flow(plan, &mut first[0], n_rows(0), ctx, inverse, fma, None);
                });
            }
            for (p, w) in self.workers[..parts].iter().enumerate() {
                let (r0, r1) = (p * chunk, ((p + 1) * chunk).min(rows));
                for r in r0..r1 {
                    let row = o * rows + r;
                    let xr = &w.x[(r - r0) * f..(r - r0 + 1) * f];
                    let z = if inverse {
                        &input[row * f..(row + 1) * f]
                    } else {
                        xr
                    };
                    lp[row] = (log_normal(z) + w.ld[r - r0]) as f32;
                    out[row * f..(row + 1) * f].copy_from_slice(xr);
                }
            }
        }
        (out, lp)
    }
}

/// One row's state after each WGSL kernel, as the CPU path computes it (the per-kernel tests).
#[derive(Clone, Debug)]
pub struct KernelTrace {
    /// The WGSL kernel's name (e.g. `trans_embed`, `trans_out`).
    pub kernel: &'static str,
    /// The flow step (in the model's order) and the sub-block.
    pub step: usize,
    /// The sub-block, for the per-sub-block kernels; `None` otherwise.
    pub sub: Option<usize>,
    /// The kernel's output for the row, in the reference's order ([`Snapshot::reference_values`]).
    pub values: Vec<f32>,
    /// The embed kernel's second output (scratch E, `[T/2][h]`), else empty.
    pub extra: Vec<f32>,
}

impl CpuExec {
    /// The per-observation context (`[NCTX]`: what `context.wgsl` writes) for one observation `h`,
    /// with the portable kernels: the reference of the per-kernel tests.
    pub fn context_values(&self, h: &[f32]) -> Vec<f32> {
        let (mut c, mut ctx) = (Vec::new(), Vec::new());
        self.plan.context::<false>(h, &mut c, &mut ctx, None);
        ctx.truncate(self.plan.nctx);
        ctx
    }

    /// One row through the Transformer flow with a snapshot after each of the WGSL path's kernels, in
    /// its dispatch order (portable kernels, one thread). Empty for the MLP backbone (its flow is one
    /// kernel: the whole call is its reference).
    pub fn trace_transformer(&self, h: &[f32], row: &[f32], inverse: bool) -> Vec<KernelTrace> {
        if !matches!(self.plan.steps, Steps::Trans(_)) {
            return Vec::new();
        }
        let mut out = Vec::new();
        let ctx = self.context_values(h);
        let mut snap = |k: usize, s: Snapshot<'_>| {
            out.push(KernelTrace {
                kernel: s.kernel,
                step: k,
                sub: s.sub,
                values: s.reference_values(),
                extra: s.extra.to_vec(),
            })
        };
        self.step_by_step(&ctx, row, inverse, &mut snap, &mut |_, _, _| true);
        out
    }

    /// One row through the flow one step at a time (portable kernels, one thread), in sampling order
    /// when `inverse`: Transformer steps report their kernels' snapshots to `snap(k, ..)`, and
    /// `each(k, x, log_det)` after step k returns false to stop there. The traces' one walk.
    fn step_by_step(
        &self,
        ctx: &[f32],
        row: &[f32],
        inverse: bool,
        snap: &mut dyn FnMut(usize, Snapshot<'_>),
        each: &mut dyn FnMut(usize, &[f32], f64) -> bool,
    ) {
        let plan = &self.plan;
        let (f, n) = (plan.cfg.flat_dim(), plan.ctx_len);
        let mut x = row.to_vec();
        let mut ld = vec![0.0f64; 1];
        let mut sc = Scratch::default();
        let k_all = match &plan.steps {
            Steps::Mlp(s) => s.len(),
            Steps::Trans(s) => s.len(),
        };
        let order: Vec<usize> = if inverse {
            (0..k_all).rev().collect()
        } else {
            (0..k_all).collect()
        };
        for k in order {
            let cx = &ctx[k * n..(k + 1) * n];
            let mut sn = |s: Snapshot<'_>| snap(k, s);
            match (&plan.steps, inverse) {
                (Steps::Mlp(s), true) => s[k].inverse::<false>(&mut x, f, 1, cx, &mut ld, &mut sc),
                (Steps::Mlp(s), false) => s[k].forward::<false>(&mut x, f, 1, cx, &mut ld, &mut sc),
                (Steps::Trans(s), true) => {
                    s[k].inverse::<false>(&mut x, f, 1, cx, &mut ld, &mut sc, None, &mut sn)
                }
                (Steps::Trans(s), false) => {
                    s[k].forward::<false>(&mut x, f, 1, cx, &mut ld, &mut sc, None, &mut sn)
                }
            }
            if !each(k, &x[..f], ld[0]) {
                return;
            }
        }
    }

    /// Runs one row step by step (portable kernels, one thread) and says where a value first stopped
    /// being finite: the conditioning, or flow step k of K. For error messages about a non-finite
    /// result; `None` when the row stays finite here.
    pub fn trace_nonfinite(&self, h: &[f32], row: &[f32], inverse: bool) -> Option<String> {
        let ctx = self.context_values(h);
        if ctx.iter().any(|v| !v.is_finite()) {
            return Some("the conditioning (cond_proj(h) and each step's context term)".into());
        }
        let k_all = match &self.plan.steps {
            Steps::Mlp(s) => s.len(),
            Steps::Trans(s) => s.len(),
        };
        let mut found = None;
        self.step_by_step(&ctx, row, inverse, &mut |_, _| {}, &mut |k, x, ld| {
            if x.iter().any(|v| !v.is_finite()) || !ld.is_finite() {
                found = Some(format!(
                    "flow step {k} of {k_all} (0-based; sampling runs them from {} down to 0)",
                    k_all - 1
                ));
                return false;
            }
            true
        });
        found
    }
}

/// Worker threads the CPU path uses by default: the available cores (`NINA_CPU_THREADS` overrides;
/// 1 on wasm32).
pub fn default_threads() -> usize {
    #[cfg(target_arch = "wasm32")]
    {
        1
    }
    #[cfg(not(target_arch = "wasm32"))]
    {
        std::env::var("NINA_CPU_THREADS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
            .max(1)
    }
}

impl Executor for CpuExec {
    fn info(&self) -> &BackendInfo {
        &self.info
    }

    fn config(&self) -> &FlowConfig {
        &self.plan.cfg
    }

    /// From the layout: each worker's rows (state, log-det, step scratch) for the largest share of
    /// one observation's samples it gets in any call of at most `rows` rows (the split rule of the
    /// calls themselves), and the one observation's context.
    fn working_bytes(&self, rows: usize) -> usize {
        let fdim = self.plan.cfg.flat_dim();
        let (per_row, fixed) = match &self.plan.steps {
            Steps::Mlp(s) => (
                s.iter().map(|s| s.scratch_per_row(fdim)).max().unwrap_or(0),
                0,
            ),
            Steps::Trans(s) => s
                .iter()
                .map(|s| s.scratch_per_row(fdim))
                .fold((0, 0), |a, b| (a.0.max(b.0), a.1.max(b.1))),
        };
        let row_bytes = (fdim + per_row) * 4 + 8;
        // Buffers are per observation (its samples split across workers) and kept at their largest:
        // each worker's largest share over every sample count up to `rows`.
        let mut most = vec![0usize; self.threads.max(1)];
        for n in 1..=rows {
            let (parts, chunk) = shares(parts_for(self.threads, n), n);
            for (p, m) in most.iter_mut().enumerate().take(parts) {
                *m = (*m).max(chunk.min(n - p * chunk));
            }
        }
        let workers = most.iter().filter(|&&r| r > 0).count();
        most.iter()
            .sum::<usize>()
            .saturating_mul(row_bytes)
            .saturating_add(fixed * 4 * workers)
            .saturating_add((self.plan.cond_proj.out + self.plan.nctx) * 4)
    }

    fn inverse(
        &mut self,
        h: &[f32],
        n_obs: usize,
        z: &[f32],
        n_samples: usize,
    ) -> Result<InverseOut> {
        assert_prepared(&self.plan.cfg, h, n_obs, "z", z, n_samples);
        let (actions, log_prob) = self.run(h, n_obs, z, n_samples, true);
        Ok(InverseOut { actions, log_prob })
    }

    fn forward(
        &mut self,
        h: &[f32],
        n_obs: usize,
        x: &[f32],
        n_samples: usize,
    ) -> Result<ForwardOut> {
        assert_prepared(&self.plan.cfg, h, n_obs, "actions", x, n_samples);
        let (latent, log_prob) = self.run(h, n_obs, x, n_samples, false);
        Ok(ForwardOut { latent, log_prob })
    }
}
