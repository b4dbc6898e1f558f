//! The training crate on the CPU: gradients against finite differences, a falling loss, export ->
//! runtime agreement, exact resume, every policy kind's round trip, and bad dataset files.

use burn::module::{AutodiffModule, Module, Param, ParamId};
use burn::prelude::*;
use burn::tensor::backend::AutodiffBackend;
use nina_runtime::encoder::{EncoderConfig, ObsEncoder};
use nina_runtime::flow::NinaHead;
use nina_runtime::{Backbone, FlowConfig, NinaModel};
use nina_train::data::{synthetic, Dataset};
use nina_train::eval::{BurnSampler, NinaSampler, Sampler};
use nina_train::models::{Batch, NinaPolicy};
use nina_train::{export, Arch, Hyper, Kind, Policy, Size, Trainer};
use std::path::PathBuf;
use std::sync::Arc;

type F64 = burn::backend::NdArray<f64>;
type AdF64 = burn::backend::Autodiff<F64>;
type Cpu = nina_train::CpuBackend;

/// Training tests run one at a time: burn's backend RNG (dropout) is process-wide, so trainings in
/// parallel test threads would draw from each other's streams and lose reproducibility. (One
/// `nina-train` process trains one model.)
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

fn lasa() -> Arc<Dataset> {
    Arc::new(
        Dataset::open(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/lasa.safetensors"))
            .unwrap(),
    )
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nina-train-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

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
    p.loss(&tiny_batch::<F64>(&d), 0.0)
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
    // Also serial: the f64 and f32 ndarray backends share one device and its default float type.
    let _guard = serial();
    for backbone in [Backbone::Mlp, Backbone::Trans] {
        let m = tiny(backbone);
        let d = Default::default();
        let p = Policy::Nina(NinaPolicy {
            head: NinaHead::<AdF64>::new(&m, &d),
        });
        let loss = p.loss(&tiny_batch::<AdF64>(&d), 0.0);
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

fn arch(kind: Kind, data: &Dataset) -> Arch {
    Arch {
        kind,
        size: Size::Small,
        horizon: 10,
        action_dim: data.action_dim,
        encoder: nina_train::encoder_for(data, 8, 32),
        vlm_dim: 16,
    }
}

fn hyper(steps: usize) -> Hyper {
    Hyper {
        steps,
        batch: 32,
        lr: 3e-3,
        seed: 5,
        checkpoint_every: 0,
        ..Hyper::default()
    }
}

#[test]
fn the_loss_falls_over_a_short_run() {
    let _guard = serial();
    let data = lasa();
    let mut t = Trainer::<Cpu>::new(
        arch(Kind::NinaMlp, &data),
        hyper(80),
        data,
        "lasa",
        Default::default(),
    )
    .unwrap();
    let losses: Vec<f64> = (0..80).map(|_| t.step()).collect();
    let (first, last) = (
        losses[..10].iter().sum::<f64>() / 10.0,
        losses[70..].iter().sum::<f64>() / 10.0,
    );
    println!("NinA-MLP on LASA: mean loss of steps 1-10 {first:.3}, of steps 71-80 {last:.3}");
    assert!(last < first - 1.0, "loss did not fall: {first} -> {last}");
}

#[test]
fn exported_models_give_the_training_codes_samples_in_the_runtime() {
    let _guard = serial();
    let data = lasa();
    for kind in [Kind::NinaMlp, Kind::NinaTransformer] {
        let mut t = Trainer::<Cpu>::new(
            arch(kind, &data),
            hyper(3),
            data.clone(),
            "lasa",
            Default::default(),
        )
        .unwrap();
        for _ in 0..3 {
            t.step();
        }
        let path = tmp("export").join(format!("{}.safetensors", kind.as_str()));
        let ema = t.valid_ema();
        export::save(
            &ema,
            &t.state.arch,
            serde_json::json!({"name": "test"}),
            None,
            &path,
        )
        .unwrap();
        let loaded = nina_runtime::io::load_model(&path, None).unwrap();
        assert!(loaded.encoder.is_some());
        assert_eq!(loaded.meta.model_card.as_ref().unwrap()["name"], "test");
        let mut runtime = NinaSampler::new(loaded);
        let mut training = BurnSampler {
            policy: ema,
            arch: t.state.arch.clone(),
            device: Default::default(),
        };
        let mut worst = 0.0f32;
        for (i, s) in data.samples(true).iter().step_by(97).take(8).enumerate() {
            let task = data.episodes[s.episode].task;
            let a = runtime.chunk(data.state(*s), task, i as u64).unwrap();
            let b = training.chunk(data.state(*s), task, i as u64).unwrap();
            worst = worst.max(
                a.iter()
                    .zip(&b)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f32::max),
            );
        }
        println!(
            "{}: runtime vs training code, same noise: max |diff| {worst:.2e}",
            kind.as_str()
        );
        assert!(worst <= 1e-5, "{}: {worst}", kind.as_str());
    }
}

fn param_values<B: Backend, M: Module<B>>(m: &M) -> Vec<f32> {
    struct V(Vec<f32>);
    impl<B: Backend> burn::module::ModuleVisitor<B> for V {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<B, D>>) {
            self.0.extend(
                p.val()
                    .into_data()
                    .convert::<f32>()
                    .into_vec::<f32>()
                    .unwrap(),
            );
        }
    }
    let mut v = V(Vec::new());
    m.visit(&mut v);
    v.0
}

#[test]
fn resume_gives_the_same_state_as_an_uninterrupted_run() {
    let _guard = serial();
    let data = lasa();
    for kind in [Kind::NinaTransformer, Kind::Flower] {
        let mut straight = Trainer::<Cpu>::new(
            arch(kind, &data),
            hyper(6),
            data.clone(),
            "lasa",
            Default::default(),
        )
        .unwrap();
        for _ in 0..6 {
            straight.step();
        }
        let mut again = Trainer::<Cpu>::new(
            arch(kind, &data),
            hyper(6),
            data.clone(),
            "lasa",
            Default::default(),
        )
        .unwrap();
        for _ in 0..6 {
            again.step();
        }
        let (a0, b0) = (
            param_values(&straight.model.valid()),
            param_values(&again.model.valid()),
        );
        let d0 = a0
            .iter()
            .zip(&b0)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        println!("{}: two uninterrupted runs differ by {d0:e}", kind.as_str());
        let dir = tmp(&format!("resume-{}", kind.as_str()));
        let mut first = Trainer::<Cpu>::new(
            arch(kind, &data),
            hyper(6),
            data.clone(),
            "lasa",
            Default::default(),
        )
        .unwrap();
        for _ in 0..3 {
            first.step();
        }
        first.save(&dir).unwrap();
        drop(first);
        let mut resumed = Trainer::<Cpu>::resume(&dir, data.clone(), Default::default()).unwrap();
        assert_eq!(resumed.state.step, 3);
        for _ in 0..3 {
            resumed.step();
        }
        let (a, b) = (
            param_values(&straight.model.valid()),
            param_values(&resumed.model.valid()),
        );
        let (ea, eb) = (
            param_values(&straight.ema.model),
            param_values(&resumed.ema.model),
        );
        assert_eq!(a.len(), b.len());
        let d = a
            .iter()
            .zip(&b)
            .chain(ea.iter().zip(&eb))
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        println!(
            "{}: resumed vs uninterrupted after 6 steps: max |diff| over weights and EMA {d:e}",
            kind.as_str()
        );
        assert_eq!(d, 0.0, "{}: resume diverged", kind.as_str());
    }
}

#[test]
fn baselines_train_export_and_load() {
    let _guard = serial();
    let data = lasa();
    for kind in [Kind::Flower, Kind::Mse] {
        let mut t = Trainer::<Cpu>::new(
            arch(kind, &data),
            hyper(30),
            data.clone(),
            "lasa",
            Default::default(),
        )
        .unwrap();
        let l: Vec<f64> = (0..30).map(|_| t.step()).collect();
        assert!(l.iter().all(|v| v.is_finite()));
        assert!(
            l[25..].iter().sum::<f64>() < l[..5].iter().sum::<f64>(),
            "{}: {:?}",
            kind.as_str(),
            l
        );
        let path = tmp("baselines").join(format!("{}.safetensors", kind.as_str()));
        let ema = t.valid_ema();
        export::save(&ema, &t.state.arch, serde_json::json!({}), None, &path).unwrap();
        let (back, a2, nina) =
            export::load::<burn::backend::NdArray<f32>>(&path, &Default::default()).unwrap();
        assert!(nina.is_none() && a2.as_ref() == Some(&t.state.arch));
        let s = data.samples(true)[0];
        let mut x = BurnSampler {
            policy: ema,
            arch: t.state.arch.clone(),
            device: Default::default(),
        };
        let mut y = BurnSampler {
            policy: back,
            arch: t.state.arch.clone(),
            device: Default::default(),
        };
        assert_eq!(
            x.chunk(data.state(s), 0, 1).unwrap(),
            y.chunk(data.state(s), 0, 1).unwrap(),
            "{}",
            kind.as_str()
        );
    }
}

#[test]
fn bad_dataset_files_give_clear_errors() {
    let dir = tmp("bad");
    let good =
        std::fs::read(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/lasa.safetensors"))
            .unwrap();
    let p = dir.join("truncated.safetensors");
    std::fs::write(&p, &good[..good.len() / 3]).unwrap();
    let e = Dataset::open(&p).err().unwrap().to_string();
    assert!(
        e.contains("truncated.safetensors") && e.contains("not a valid safetensors"),
        "{e}"
    );
    let e = Dataset::open(&dir.join("missing.safetensors"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("cannot read"), "{e}");
    // A valid safetensors file that is not a dataset.
    let e = Dataset::open(
        &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/nina-mlp-fixture.safetensors"),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("nina.dataset"), "{e}");
    // Broken tensors in an otherwise valid dataset.
    let d = synthetic(2, 2, 5, 3, 0);
    let write = |name: &str, offsets: Vec<i64>, actions_scale: f32, drop: Option<&str>| {
        use nina_runtime::io::{tensors, OutTensor};
        let mut t = vec![
            ("states".to_string(), OutTensor::f32(&[15, 2], &d.states)),
            (
                "actions".to_string(),
                OutTensor::f32(
                    &[15, 2],
                    &d.actions
                        .iter()
                        .map(|a| a * actions_scale)
                        .collect::<Vec<_>>(),
                ),
            ),
            (
                "episode_offsets".to_string(),
                OutTensor::i64(&[4], &offsets),
            ),
            ("episode_task".to_string(), OutTensor::i64(&[3], &[0, 0, 0])),
            (
                "episode_split".to_string(),
                OutTensor::i64(&[3], &[0, 0, 1]),
            ),
        ];
        t.retain(|(n, _)| Some(n.as_str()) != drop);
        let mut md = std::collections::HashMap::new();
        md.insert(
            "nina.dataset".to_string(),
            r#"{"name":"t","tasks":["a"]}"#.to_string(),
        );
        let p = dir.join(name);
        std::fs::write(&p, tensors::serialize(&t, md).unwrap()).unwrap();
        Dataset::open(&p).err().map(|e| e.to_string())
    };
    assert!(write("ok.safetensors", vec![0, 5, 10, 15], 1.0, None).is_none());
    let e = write("offsets.safetensors", vec![0, 5, 3, 15], 1.0, None).unwrap();
    assert!(e.contains("episode 1") && e.contains("offsets"), "{e}");
    let e = write("range.safetensors", vec![0, 5, 10, 15], 3.0, None).unwrap();
    assert!(e.contains("[-1, 1]"), "{e}");
    let e = write(
        "nostates.safetensors",
        vec![0, 5, 10, 15],
        1.0,
        Some("states"),
    )
    .unwrap();
    assert!(e.contains("missing tensor `states`"), "{e}");
}

#[allow(dead_code)]
fn _assert_autodiff<B: AutodiffBackend>() {}
