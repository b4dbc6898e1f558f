//! The reference recipe's optimisation pieces (spec section 4): AdamW (0.9, 0.95), weight decay 0.05
//! except for the no-decay group, the tri-stage learning-rate schedule, and the EMA whose decay ramps
//! with the step.

use burn::module::{AutodiffModule, ModuleMapper, ModuleVisitor, Param, ParamId};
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
