//! The reference recipe's optimisation pieces (spec section 4): AdamW (0.9, 0.95), weight decay 0.05
//! except for the no-decay group, the tri-stage learning-rate schedule, and the EMA whose decay ramps
//! with the step.

use burn::module::{AutodiffModule, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::record::AdaptorRecord;
use burn::optim::{
    AdamW, AdamWConfig, AdamWState, AdaptiveMomentumState, LearningRate, SimpleOptimizer,
};
use burn::prelude::*;
use burn::tensor::backend::AutodiffBackend;
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet};

/// `TriStageLRScheduler`: linear warm-up from `init` to `peak`, hold, cosine from `peak` to `final_`,
/// then constant; phases as fractions of `total` steps (reference: 0.05, 0.1, 0.85; init = peak / 10,
/// final = peak / 2). With `cooldown` = n > 0 (not in the reference), the last n steps instead fall
/// linearly from the schedule's value at step `total - n` to zero at `total` (a WSD-style anneal).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TriStage {
    pub peak: f64,
    pub init: f64,
    pub final_: f64,
    pub total: usize,
    pub phases: [f64; 3],
    pub cooldown: usize,
}

impl TriStage {
    pub fn reference(peak: f64, total: usize) -> Self {
        TriStage {
            peak,
            init: peak / 10.0,
            final_: peak / 2.0,
            total,
            phases: [0.05, 0.1, 0.85],
            cooldown: 0,
        }
    }

    /// The same schedule with its last `n` steps annealed linearly to zero (n = 0: unchanged).
    pub fn with_cooldown(mut self, n: usize) -> Self {
        self.cooldown = n.min(self.total);
        self
    }

    pub fn lr(&self, step: usize) -> f64 {
        let start = self.total - self.cooldown;
        if self.cooldown == 0 || step < start {
            return self.tri_stage(step);
        }
        let left = self.total.saturating_sub(step) as f64;
        self.tri_stage(start) * left / self.cooldown as f64
    }

    fn tri_stage(&self, step: usize) -> f64 {
        let t = self.total as f64;
        let (w, h, d) = (self.phases[0] * t, self.phases[1] * t, self.phases[2] * t);
        let s = step as f64;
        if s < w {
            self.init + (self.peak - self.init) * s / w.max(1.0)
        } else if s < w + h {
            self.peak
        } else if s < w + h + d {
            let p = (s - w - h) / d.max(1.0);
            self.final_ + 0.5 * (self.peak - self.final_) * (1.0 + (std::f64::consts::PI * p).cos())
        } else {
            self.final_
        }
    }
}

/// Whether `B` keeps its tensors in host memory (burn-flex, burn-ndarray, with or without autodiff),
/// so that reading a tensor's values and making a tensor from values cost a copy at most. There the
/// optimiser and the EMA run as one pass over each parameter's values ([`HostStep`]) instead of a
/// dozen tensor operations and three module walks; on a GPU they stay tensor operations.
pub fn host_backend<B: Backend>(device: &B::Device) -> bool {
    matches!(
        B::name(device).as_str(),
        "flex" | "ndarray" | "autodiff<flex>" | "autodiff<ndarray>"
    )
}

/// f32 values of a tensor (a host backend's are moved out without a copy when the tensor is unique).
fn host_values<B: Backend, const D: usize>(t: Tensor<B, D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .into_vec::<f32>()
        .expect("f32 values")
}

fn host_tensor<B: Backend, const D: usize>(
    v: Vec<f32>,
    shape: burn::tensor::Shape,
    device: &B::Device,
) -> Tensor<B, D> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// AdamW's constants: betas, epsilon, decoupled weight decay.
#[derive(Clone, Copy, Debug)]
pub struct AdamWParams {
    pub beta_1: f32,
    pub beta_2: f32,
    pub epsilon: f32,
    pub weight_decay: f32,
}

impl AdamWParams {
    /// burn's `AdamW` with these constants (no AMSGrad, no cautious decay, no clipping).
    pub fn burn(&self) -> AdamW {
        AdamWConfig::new()
            .with_beta_1(self.beta_1)
            .with_beta_2(self.beta_2)
            .with_epsilon(self.epsilon)
            .with_weight_decay(self.weight_decay)
            .build()
    }

    /// Step `time` (1-based) of AdamW on one parameter's values, in place, with the same f32
    /// operations in the same order as burn's `AdamW`, so the same bits: m = m b1 + g (1 - b1),
    /// v = v b2 + g g (1 - b2), m^ = m / (1 - b1^t), v^ = v / (1 - b2^t),
    /// delta = m^ / (sqrt(v^) + eps), p = p (1 - lr wd) - delta lr. A first step starts from
    /// m = v = 0, which gives burn's first-step values exactly (0 b + x = x).
    pub fn update(
        &self,
        lr: f64,
        time: usize,
        p: &mut [f32],
        g: &[f32],
        m: &mut [f32],
        v: &mut [f32],
    ) {
        let n = p.len();
        assert!(
            g.len() == n && m.len() == n && v.len() == n,
            "AdamW: a gradient or moment of another size than its parameter"
        );
        let (b1, b2, eps) = (self.beta_1, self.beta_2, self.epsilon);
        let (f1, f2) = (1.0 - b1, 1.0 - b2);
        let c1 = 1f32 - b1.powi(time as i32);
        let c2 = 1f32 - b2.powi(time as i32);
        let decay_rate = lr * self.weight_decay as f64;
        let keep = (1.0 - decay_rate) as f32;
        let lr32 = lr as f32;
        let update = |p: &mut f32, g: f32, m: &mut f32, v: &mut f32, decay: bool| {
            let mi = *m * b1 + g * f1;
            let vi = *v * b2 + (g * g) * f2;
            *m = mi;
            *v = vi;
            let delta = (mi / c1) / ((vi / c2).sqrt() + eps);
            let pi = if decay { *p * keep } else { *p };
            *p = pi - delta * lr32;
        };
        // Two loops, so that neither tests the decay per element (both vectorise).
        let each = p.iter_mut().zip(g).zip(m.iter_mut().zip(v.iter_mut()));
        if decay_rate == 0.0 {
            each.for_each(|((p, &g), (m, v))| update(p, g, m, v, false));
        } else {
            each.for_each(|((p, &g), (m, v))| update(p, g, m, v, true));
        }
    }
}

/// burn's `AdamW` as a `SimpleOptimizer` whose state and checkpoint records are `AdamW`'s; with
/// `host` each parameter's step is [`AdamWParams::update`] on its values (the same bits: a test
/// checks), else burn's tensor operations. nina-train keeps its optimiser state in this type's
/// records, so checkpoints are the ones burn's `AdamW` writes.
#[derive(Clone)]
pub struct FusedAdamW {
    plain: AdamW,
    params: AdamWParams,
    host: bool,
}

impl FusedAdamW {
    pub fn new(params: AdamWParams, host: bool) -> Self {
        FusedAdamW {
            plain: params.burn(),
            params,
            host,
        }
    }
}

impl<B: Backend> SimpleOptimizer<B> for FusedAdamW {
    type State<const D: usize> = AdamWState<B, D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<B, D>,
        grad: Tensor<B, D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<B, D>, Option<Self::State<D>>) {
        if !self.host {
            return self.plain.step(lr, tensor, grad, state);
        }
        let device = tensor.device();
        let shape = tensor.shape();
        let n = shape.num_elements();
        let mut p = host_values(tensor);
        let g = host_values(grad);
        let (time, mut m, mut v) = match state {
            Some(s) => (
                s.momentum.time + 1,
                host_values(s.momentum.moment_1),
                host_values(s.momentum.moment_2),
            ),
            None => (1, vec![0.0; n], vec![0.0; n]),
        };
        self.params.update(lr, time, &mut p, &g, &mut m, &mut v);
        let state = moments_state(time, m, v, shape.clone(), &device);
        (host_tensor(p, shape, &device), Some(state))
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &B::Device) -> Self::State<D> {
        <AdamW as SimpleOptimizer<B>>::to_device(state, device)
    }
}

fn moments_state<B: Backend, const D: usize>(
    time: usize,
    m: Vec<f32>,
    v: Vec<f32>,
    shape: burn::tensor::Shape,
    device: &B::Device,
) -> AdamWState<B, D> {
    AdamWState {
        momentum: AdaptiveMomentumState {
            time,
            moment_1: host_tensor(m, shape.clone(), device),
            moment_2: host_tensor(v, shape, device),
            max_moment_2: None,
        },
    }
}

/// One parameter's entry of the optimiser records nina-train checkpoints (`optim_decay`,
/// `optim_nodecay`): burn's `OptimizerAdaptor` record of [`FusedAdamW`].
pub type OptRecord<B> = (ParamId, AdaptorRecord<FusedAdamW, B>);

struct Moments {
    time: usize,
    m: Vec<f32>,
    v: Vec<f32>,
}

/// The optimiser step and the EMA on a host backend, as one walk over the model per step and one
/// pass over each parameter's values: AdamW ([`AdamWParams::update`]; weight decay for the decay
/// group only) and then ema <- d ema + (1 - d) theta, the same f32 operations as the tensor path
/// (`Opt` and [`Ema::update`]), so the same bits (a test checks). The moments and the EMA live
/// here as host vectors; checkpoints convert them to and from the tensor path's records.
pub struct HostStep {
    decay: AdamWParams,
    nodecay: AdamWParams,
    decay_ids: HashSet<ParamId>,
    moments: HashMap<ParamId, Moments>,
    ema: HashMap<ParamId, Vec<f32>>,
}

impl HostStep {
    /// Fresh moments; the EMA starts at `ema`'s values (the model's at a run's start).
    pub fn new<B: Backend, M: Module<B>>(
        decay: AdamWParams,
        nodecay: AdamWParams,
        decay_ids: &[ParamId],
        ema: &M,
    ) -> Self {
        let mut c = HostCollect(HashMap::new());
        ema.visit(&mut c);
        HostStep {
            decay,
            nodecay,
            decay_ids: decay_ids.iter().copied().collect(),
            moments: HashMap::new(),
            ema: c.0,
        }
    }

    /// The optimiser step at learning rate `lr`, then the EMA at decay `ema_decay`, over every
    /// parameter. A parameter's gradient is the weighted sum of its gradients in `grads`, in order
    /// (`g w + g' w' + ...`, as `WeightedSum` in the trainer computes it for data-parallel shards;
    /// a weight of 1 multiplies nothing); a parameter found in none is left as it is.
    pub fn step<B: AutodiffBackend, M: AutodiffModule<B>>(
        &mut self,
        model: M,
        lr: f64,
        grads: &mut [(f64, burn::optim::GradientsParams)],
        ema_decay: f64,
    ) -> M {
        model.map(&mut Apply::<B> {
            s: self,
            grads,
            lr,
            ema_decay,
            _b: std::marker::PhantomData,
        })
    }

    /// `ema` (a module of the model's shapes and ids) holding the EMA's values.
    pub fn ema_module<B: Backend, M: Module<B>>(&self, ema: M) -> M {
        ema.map(&mut HostFill(&self.ema))
    }

    /// The moments as the tensor path's records: (decay group, no-decay group).
    pub fn records<B: AutodiffBackend, M: AutodiffModule<B>, R: Default + Extend<OptRecord<B>>>(
        &self,
        model: &M,
    ) -> (R, R) {
        let mut r = ToRecords::<B> {
            s: self,
            decay: Vec::new(),
            nodecay: Vec::new(),
        };
        model.visit(&mut r);
        let (mut decay, mut nodecay) = (R::default(), R::default());
        decay.extend(r.decay);
        nodecay.extend(r.nodecay);
        (decay, nodecay)
    }

    /// Moments from the tensor path's records, the EMA from `ema`'s values, the decay group from
    /// `decay_ids` (a resumed run: its parameters have the checkpoint's ids).
    pub fn load<B: AutodiffBackend, M: AutodiffModule<B>>(
        &mut self,
        model: &M,
        decay_ids: &[ParamId],
        records: impl IntoIterator<Item = OptRecord<B>>,
        ema: &M::InnerModule,
    ) {
        self.decay_ids = decay_ids.iter().copied().collect();
        let mut records: HashMap<ParamId, AdaptorRecord<FusedAdamW, B>> =
            records.into_iter().collect();
        let mut f = FromRecords::<B> {
            records: &mut records,
            moments: HashMap::new(),
        };
        model.visit(&mut f);
        self.moments = f.moments;
        let mut c = HostCollect(HashMap::new());
        ema.visit(&mut c);
        self.ema = c.0;
    }
}

struct HostCollect(HashMap<ParamId, Vec<f32>>);

impl<B: Backend> ModuleVisitor<B> for HostCollect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        self.0.insert(param.id, host_values(param.val()));
    }
}

struct HostFill<'a>(&'a HashMap<ParamId, Vec<f32>>);

impl<B: Backend> ModuleMapper<B> for HostFill<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let Some(v) = self.0.get(&param.id) else {
            return param;
        };
        param.map(|t| {
            let device = t.device();
            host_tensor(v.clone(), t.shape(), &device)
        })
    }
}

struct Apply<'a, B> {
    s: &'a mut HostStep,
    grads: &'a mut [(f64, burn::optim::GradientsParams)],
    lr: f64,
    ema_decay: f64,
    _b: std::marker::PhantomData<B>,
}

impl<B: AutodiffBackend> ModuleMapper<B> for Apply<'_, B> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let (id, tensor, mapper) = param.consume();
        let mut grad: Option<Vec<f32>> = None;
        for (w, g) in self.grads.iter_mut() {
            let Some(t) = g.remove::<B::InnerBackend, D>(id) else {
                continue;
            };
            let mut t = host_values(t);
            if *w != 1.0 {
                let w = *w as f32;
                t.iter_mut().for_each(|x| *x *= w);
            }
            grad = Some(match grad {
                Some(mut a) => {
                    assert_eq!(a.len(), t.len(), "shards' gradients of different sizes");
                    a.iter_mut().zip(&t).for_each(|(a, b)| *a += b);
                    a
                }
                None => t,
            });
        }
        let (d32, k32) = (self.ema_decay as f32, (1.0 - self.ema_decay) as f32);
        let tensor = match grad {
            Some(g) => {
                let require_grad = tensor.is_require_grad();
                let inner = tensor.inner();
                let (shape, device) = (inner.shape(), inner.device());
                let mut p = host_values(inner);
                let n = p.len();
                let mo = self.s.moments.entry(id).or_insert_with(|| Moments {
                    time: 0,
                    m: vec![0.0; n],
                    v: vec![0.0; n],
                });
                mo.time += 1;
                let c = if self.s.decay_ids.contains(&id) {
                    &self.s.decay
                } else {
                    &self.s.nodecay
                };
                c.update(self.lr, mo.time, &mut p, &g, &mut mo.m, &mut mo.v);
                blend(self.s.ema.get_mut(&id), &p, d32, k32);
                let t = Tensor::from_inner(host_tensor(p, shape, &device));
                if require_grad {
                    t.require_grad()
                } else {
                    t
                }
            }
            None => {
                // No gradient: the parameter stays; the EMA still moves toward it (as the tensor
                // path's EMA, which blends every parameter).
                let p = host_values(tensor.clone().inner());
                blend(self.s.ema.get_mut(&id), &p, d32, k32);
                tensor
            }
        };
        Param::from_mapped_value(id, tensor, mapper)
    }
}

/// ema <- ema d + theta (1 - d), as `Ema::update`'s tensor expression computes it in f32.
fn blend(ema: Option<&mut Vec<f32>>, p: &[f32], d: f32, k: f32) {
    let e = ema.expect("the EMA and the model have the same parameters");
    assert_eq!(
        e.len(),
        p.len(),
        "an EMA value of another size than its parameter"
    );
    for (a, &b) in e.iter_mut().zip(p) {
        *a = *a * d + b * k;
    }
}

struct ToRecords<'a, B: AutodiffBackend> {
    s: &'a HostStep,
    decay: Vec<OptRecord<B>>,
    nodecay: Vec<OptRecord<B>>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for ToRecords<'_, B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let Some(mo) = self.s.moments.get(&param.id) else {
            return;
        };
        let v = param.val();
        let state = moments_state::<B::InnerBackend, D>(
            mo.time,
            mo.m.clone(),
            mo.v.clone(),
            v.shape(),
            &v.device(),
        );
        let group = if self.s.decay_ids.contains(&param.id) {
            &mut self.decay
        } else {
            &mut self.nodecay
        };
        group.push((param.id, AdaptorRecord::from_state(state)));
    }
}

struct FromRecords<'a, B: AutodiffBackend> {
    records: &'a mut HashMap<ParamId, AdaptorRecord<FusedAdamW, B>>,
    moments: HashMap<ParamId, Moments>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for FromRecords<'_, B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let Some(r) = self.records.remove(&param.id) else {
            return;
        };
        let s: AdamWState<B::InnerBackend, D> = r.into_state();
        self.moments.insert(
            param.id,
            Moments {
                time: s.momentum.time,
                m: host_values(s.momentum.moment_1),
                v: host_values(s.momentum.moment_2),
            },
        );
    }
}

/// EMA decay at global step k (non-apex path of the reference's callback).
pub fn ema_decay(k: usize) -> f64 {
    let k = k.saturating_sub(1) as f64;
    (1.0 - (1.0 + k).powf(-2.0 / 3.0)).clamp(0.0, 0.9999)
}

/// The reference's no-decay rule on a parameter's path: names containing bias, layernorm, ln or norm.
/// Our burn paths spell LayerNorm bias as `beta`, and the MLP conditioner's LayerNorms are `n1`/`n4`
/// (as the reference's `net.1`/`net.4`, which the rule does not catch: their weights decay there too).
pub fn no_decay(path: &str) -> bool {
    let p = path.to_lowercase();
    ["bias", "beta", "layernorm", "norm"]
        .iter()
        .any(|k| p.contains(k))
        || p.split('.').any(|s| s == "ln")
}

/// Parameter ids and dotted paths of a module.
#[derive(Default)]
pub struct Paths {
    stack: Vec<String>,
    pub params: Vec<(ParamId, String)>,
}

impl<B: Backend> ModuleVisitor<B> for Paths {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.stack.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.stack.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        self.params.push((param.id, self.stack.join(".")));
    }
}

/// The (decay, no-decay) parameter id groups of a module.
pub fn groups<B: Backend, M: Module<B>>(m: &M) -> (Vec<ParamId>, Vec<ParamId>, Vec<String>) {
    let mut p = Paths::default();
    m.visit(&mut p);
    let mut decay = Vec::new();
    let mut nodecay = Vec::new();
    let mut names = Vec::new();
    for (id, path) in p.params {
        if no_decay(&path) {
            names.push(path);
            nodecay.push(id);
        } else {
            decay.push(id);
        }
    }
    (decay, nodecay, names)
}

/// Collects every float parameter's value, flattened, by id.
struct Collect<B: Backend> {
    values: HashMap<ParamId, Tensor<B, 1>>,
}

impl<B: Backend> ModuleVisitor<B> for Collect<B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let v = param.val();
        let n = v.shape().num_elements();
        self.values.insert(param.id, v.reshape([n]));
    }
}

/// Moves every parameter of the EMA copy toward the model's: ema <- d ema + (1 - d) theta.
struct Blend<B: Backend> {
    current: HashMap<ParamId, Tensor<B, 1>>,
    decay: f64,
}

impl<B: Backend> ModuleMapper<B> for Blend<B> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let id = param.id;
        let Some(cur) = self.current.remove(&id) else {
            return param;
        };
        let d = self.decay;
        param.map(|e| {
            let shape = e.shape();
            e * d + cur.reshape(shape) * (1.0 - d)
        })
    }
}

/// The EMA of a model's weights (on the inner, non-autodiff backend), over every float parameter.
pub struct Ema<B: AutodiffBackend, M: AutodiffModule<B>> {
    pub model: M::InnerModule,
    seen: HashSet<ParamId>,
}

impl<B: AutodiffBackend, M: AutodiffModule<B>> Ema<B, M> {
    pub fn new(model: &M) -> Self {
        let inner = model.valid();
        let mut p = Paths::default();
        inner.visit(&mut p);
        Ema {
            seen: p.params.into_iter().map(|(id, _)| id).collect(),
            model: inner,
        }
    }

    /// Re-reads the parameter ids (after the EMA copy was loaded from a checkpoint).
    pub fn refresh_ids(&mut self) {
        let mut p = Paths::default();
        self.model.visit(&mut p);
        self.seen = p.params.into_iter().map(|(id, _)| id).collect();
    }

    /// After optimiser step `k` (1-based).
    pub fn update(&mut self, model: &M, k: usize) {
        let mut c = Collect {
            values: HashMap::new(),
        };
        model.valid().visit(&mut c);
        assert!(
            c.values.keys().all(|id| self.seen.contains(id)),
            "EMA and model parameters are out of step (different parameter ids)"
        );
        let mut blend = Blend {
            current: c.values,
            decay: ema_decay(k),
        };
        self.model = self.model.clone().map(&mut blend);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_and_ema_follow_the_reference() {
        let s = TriStage::reference(2e-5, 50_000);
        assert!((s.lr(0) - 2e-6).abs() < 1e-12);
        assert!((s.lr(2_500) - 2e-5).abs() < 1e-12, "end of warm-up");
        assert!((s.lr(7_000) - 2e-5).abs() < 1e-12, "hold");
        assert!(
            (s.lr(7_500 + 21_250) - 1.5e-5).abs() < 1e-9,
            "cosine midpoint"
        );
        assert!((s.lr(60_000) - 1e-5).abs() < 1e-12, "after the schedule");
        let c = s.clone().with_cooldown(10_000);
        assert_eq!(c.lr(39_999), s.lr(39_999), "before the cooldown");
        assert_eq!(
            c.lr(40_000),
            s.lr(40_000),
            "the cooldown starts where the schedule is"
        );
        assert!(
            (c.lr(45_000) - s.lr(40_000) / 2.0).abs() < 1e-15,
            "halfway down"
        );
        assert!(c.lr(49_999) > 0.0 && c.lr(49_999) < s.lr(40_000) / 9_999.0);
        assert_eq!(c.lr(50_000), 0.0, "zero at the end");
        assert_eq!(c.lr(60_000), 0.0);
        assert_eq!(s.clone().with_cooldown(0).lr(45_000), s.lr(45_000));
        assert_eq!(
            s.clone().with_cooldown(80_000).cooldown,
            50_000,
            "clamped to the run"
        );
        assert_eq!(ema_decay(0), 0.0);
        assert!((ema_decay(1_000) - 0.99).abs() < 1e-3);
        assert!((ema_decay(100_000) - 0.9995).abs() < 1e-4);
        assert!(ema_decay(10_000_000) <= 0.9999);
        for (p, want) in [
            ("head.cond_proj.bias", true),
            ("head.nf.steps.0.coupling.Mlp.scale_net.n1.gamma", false),
            ("head.nf.steps.0.coupling.Mlp.scale_net.n1.beta", true),
            (
                "head.nf.steps.1.coupling.Trans.net.subblocks.0.norm1.gamma",
                true,
            ),
            ("head.nf.steps.0.plu.s", false),
            ("head.nf.steps.0.coupling.Mlp.scale_net.l0.weight", false),
        ] {
            assert_eq!(no_decay(p), want, "{p}");
        }
    }
}
