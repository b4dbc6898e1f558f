//! One training step's gradients against central finite differences, in f64, on tiny NinA flows
//! (both backbones, every kind of parameter). Its own test binary: burn 0.21's ndarray f32 and f64
//! backends share one device and its default float type, so this f64 check must not share a process
//! with the f32 training tests.

use burn::module::{AutodiffModule, Module, Param, ParamId};
use burn::prelude::*;
use nina_runtime::flow::NinaHead;
use nina_runtime::model::encoder::{EncoderConfig, ObsEncoder};
use nina_runtime::{Backbone, FlowConfig, NinaModel};
use nina_train::models::{Batch, NinaPolicy};
use nina_train::Policy;

type F64 = burn::backend::NdArray<f64>;
type AdF64 = burn::backend::Autodiff<F64>;

fn tiny(backbone: Backbone) -> NinaModel {
    let cfg = FlowConfig {
        backbone,
        n_layers: 2,
        affine_dim: 4,
        block_depth: 1,
        n_heads: 2,
        use_plu: true,
        act_window_size: 2,
        action_dim: 2,
        vlm_dim: 3,
        cond_dim: 3,
    };
    let mut m = NinaModel::random(cfg, 11).unwrap();
    let ec = EncoderConfig {
        state_dim: 2,
        num_tasks: 2,
        task_dim: 2,
        hidden: vec![4],
        state_mean: vec![0.1, -0.2],
        state_std: vec![0.9, 1.1],
    };
    m.encoder = Some(ObsEncoder::random(ec, 3, 12).unwrap());
    m
}

fn tiny_batch<B: Backend>(d: &B::Device) -> Batch<B> {
    let f = |v: Vec<f64>, s: [usize; 2]| Tensor::<B, 2>::from_data(TensorData::new(v, s), d);
    Batch {
        states: f(vec![0.3, -0.7, 1.2, 0.4, -0.5, 0.9], [3, 2]),
        tasks: Tensor::from_data(TensorData::new(vec![0i64, 1, 1], [3]), d),
        chunks: f(
            vec![
                0.1, -0.4, 0.7, 0.2, -0.3, 0.5, 0.0, 0.9, -0.8, 0.35, 0.6, -0.1,
            ],
            [3, 4],
        ),
        noise: f(vec![0.0; 12], [3, 4]),
        t: Tensor::from_data(TensorData::new(vec![0.5f64; 3], [3]), d),
    }
}

fn loss_of(head: &NinaHead<F64>) -> f64 {
    let d = Default::default();
    let p = Policy::Nina(NinaPolicy { head: head.clone() });
    p.loss(&tiny_batch::<F64>(&d), 0.0, true)
        .into_data()
        .convert::<f64>()
        .into_vec::<f64>()
        .unwrap()[0]
}

/// Adds `eps` to one element of one parameter, in f64.
struct Nudge {
    id: ParamId,
    index: usize,
    eps: f64,
}

impl burn::module::ModuleMapper<F64> for Nudge {
    fn map_float<const D: usize>(&mut self, p: Param<Tensor<F64, D>>) -> Param<Tensor<F64, D>> {
        if p.id != self.id {
            return p;
        }
        let (index, eps) = (self.index, self.eps);
        p.map(|t| {
            let shape = t.shape();
            let device = t.device();
            let mut v: Vec<f64> = t.into_data().convert::<f64>().into_vec().unwrap();
            v[index] += eps;
            Tensor::from_data(TensorData::new(v, shape), &device)
        })
    }
}

/// The gradient from autodiff for (param id, flat index in burn's layout).
fn grad_of(grads: &burn::optim::GradientsParams, id: ParamId, index: usize, rank: usize) -> f64 {
    let v: Vec<f64> = if rank == 1 {
        grads
            .get::<F64, 1>(id)
            .unwrap()
            .into_data()
            .convert::<f64>()
            .into_vec()
            .unwrap()
    } else {
        grads
            .get::<F64, 2>(id)
            .unwrap()
            .into_data()
            .convert::<f64>()
            .into_vec()
            .unwrap()
    };
    v[index]
}

#[test]
fn gradients_match_finite_differences_on_a_tiny_flow() {
    for backbone in [Backbone::Mlp, Backbone::Trans] {
        let m = tiny(backbone);
        let d = Default::default();
        let p = Policy::Nina(NinaPolicy {
            head: NinaHead::<AdF64>::new(&m, &d),
        });
        let loss = p.loss(&tiny_batch::<AdF64>(&d), 0.0, true);
        let grads = burn::optim::GradientsParams::from_grads(loss.backward(), &p);
        let Policy::Nina(np) = &p else { unreachable!() };
        let inner: NinaHead<F64> = np.head.valid();
        let h = &np.head;
        // (name, param id, rank, flat index in burn's layout; Linear weights are [in, out] there)
        let mut cases: Vec<(String, ParamId, usize, usize)> = vec![
            ("cond_proj.weight".into(), h.cond_proj.weight.id, 2, 7),
            (
                "cond_proj.bias".into(),
                h.cond_proj.bias.as_ref().unwrap().id,
                1,
                0,
            ),
            (
                "plu.s".into(),
                h.nf.steps[1].plu.as_ref().unwrap().s.id,
                1,
                3,
            ),
            (
                "plu.L (strict lower)".into(),
                h.nf.steps[0].plu.as_ref().unwrap().l.id,
                2,
                2 * 4 + 1,
            ),
            (
                "plu.U (strict upper)".into(),
                h.nf.steps[0].plu.as_ref().unwrap().u.id,
                2,
                3,
            ),
            (
                "encoder Linear".into(),
                h.encoder.as_ref().unwrap().layers[0].weight.id,
                2,
                6,
            ),
            (
                "encoder task embedding".into(),
                h.encoder
                    .as_ref()
                    .unwrap()
                    .task_embedding
                    .as_ref()
                    .unwrap()
                    .id,
                2,
                2,
            ),
        ];
        match &h.nf.steps[0].coupling {
            nina_runtime::flow::realnvp::Coupling::Mlp(c) => {
                cases.push((
                    "scale_net.net.0.weight".into(),
                    c.scale_net.l0.weight.id,
                    2,
                    1,
                ));
                cases.push((
                    "shift_net.net.1 (LayerNorm gamma)".into(),
                    c.shift_net.n1.gamma.id,
                    1,
                    2,
                ));
                cases.push((
                    "shift_net.net.6.bias".into(),
                    c.shift_net.l6.bias.as_ref().unwrap().id,
                    1,
                    1,
                ));
            }
            nina_runtime::flow::realnvp::Coupling::Trans(c) => {
                cases.push((
                    "ff_mult.3.bias".into(),
                    c.net.ff_mult.l3.bias.as_ref().unwrap().id,
                    1,
                    1,
                ));
                cases.push((
                    "self_attn v weight".into(),
                    c.net.subblocks[0].self_attn.v.weight.id,
                    2,
                    4,
                ));
                cases.push((
                    "cross_attn v weight".into(),
                    c.net.subblocks[0].cross_attn.v.weight.id,
                    2,
                    5,
                ));
                cases.push(("norm3 gamma".into(), c.net.norm3.gamma.id, 1, 0));
            }
        }
        let eps = 1e-6;
        for (name, id, rank, index) in cases {
            let g = grad_of(&grads, id, index, rank);
            let plus = inner.clone().map(&mut Nudge { id, index, eps });
            let minus = inner.clone().map(&mut Nudge {
                id,
                index,
                eps: -eps,
            });
            let fd = (loss_of(&plus) - loss_of(&minus)) / (2.0 * eps);
            let err = (g - fd).abs() / fd.abs().max(1e-6);
            println!("{backbone:?} {name:<34} autodiff {g:+.8e}  finite diff {fd:+.8e}  rel err {err:.1e}");
            assert!(
                err < 1e-5,
                "{backbone:?} {name}: autodiff {g} vs finite differences {fd}"
            );
        }
    }
}

/// The action-noise clamp: on, the loss scores clamp(x + sigma eps, -1, 1) (the same as scoring the
/// clamped chunk with no noise); off, it scores x + sigma eps itself, which differs once a value
/// leaves [-1, 1].
#[test]
fn the_noise_clamp_scores_the_clamped_chunk_and_off_scores_it_raw() {
    let m = tiny(Backbone::Trans);
    let d = Default::default();
    let p = Policy::Nina(NinaPolicy {
        head: NinaHead::<F64>::new(&m, &d),
    });
    let value = |b: &Batch<F64>, sigma: f64, clamp: bool| -> f64 {
        p.loss(b, sigma, clamp)
            .into_data()
            .convert::<f64>()
            .into_vec::<f64>()
            .unwrap()[0]
    };
    // 0.9 + 0.2 = 1.1 and -0.8 - 0.2 = -1.0: two values leave or touch the box.
    let sign: Vec<f64> = [
        1.0, -1.0, 1.0, 1.0, -1.0, 1.0, 1.0, 1.0, -1.0, 1.0, 1.0, -1.0,
    ]
    .into();
    let mut b = tiny_batch::<F64>(&d);
    b.noise = Tensor::from_data(TensorData::new(sign, [3, 4]), &d);
    let (on, off) = (value(&b, 0.2, true), value(&b, 0.2, false));
    let mut pre = tiny_batch::<F64>(&d);
    pre.chunks = (b.chunks.clone() + b.noise.clone() * 0.2).clamp(-1.0, 1.0);
    assert!((on - value(&pre, 0.0, false)).abs() < 1e-12, "{on}");
    let mut raw = tiny_batch::<F64>(&d);
    raw.chunks = b.chunks.clone() + b.noise.clone() * 0.2;
    assert!((off - value(&raw, 0.0, false)).abs() < 1e-12, "{off}");
    assert!(
        (on - off).abs() > 1e-6,
        "clamp on {on} and off {off} must differ here"
    );
    // Inside the box the clamp changes nothing.
    let small = tiny_batch::<F64>(&d);
    assert_eq!(value(&small, 0.0, true), value(&small, 0.0, false));
}
