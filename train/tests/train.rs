//! The training crate on the CPU: a falling loss, export -> runtime agreement, exact resume, every
//! policy kind's round trip, and bad dataset files (gradients: gradients.rs).

use burn::module::{AutodiffModule, Module, Param};
use burn::prelude::*;
use burn::tensor::backend::AutodiffBackend;
use nina_train::data::{synthetic, Dataset};
use nina_train::eval::{BurnSampler, NinaSampler, Sampler};
use nina_train::{export, Arch, Hyper, Kind, Reschedule, Size, Trainer};
use std::path::PathBuf;
use std::sync::Arc;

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

fn arch(kind: Kind, data: &Dataset) -> Arch {
    Arch {
        kind,
        size: Size::Small,
        horizon: 10,
        action_dim: data.action_dim,
        encoder: nina_train::encoder_for(data, 8, 32),
        vlm_dim: 16,
        flow_steps: None,
    }
}

/// A CPU trainer on `data` (named "lasa" in its state).
fn trainer(arch: Arch, hyper: Hyper, data: &Arc<Dataset>) -> Trainer<Cpu> {
    Trainer::<Cpu>::new(arch, hyper, data.clone(), "lasa", Default::default()).unwrap()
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
    let mut t = trainer(arch(Kind::NinaMlp, &data), hyper(80), &data);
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
        let mut t = trainer(arch(kind, &data), hyper(3), &data);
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
        let loaded = nina_runtime::NinaModel::open(&path, None).unwrap();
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
        let mut straight = trainer(arch(kind, &data), hyper(6), &data);
        for _ in 0..6 {
            straight.step();
        }
        let mut again = trainer(arch(kind, &data), hyper(6), &data);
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
        let mut first = trainer(arch(kind, &data), hyper(6), &data);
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
            param_values(&straight.valid_ema()),
            param_values(&resumed.valid_ema()),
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

/// `--flow-steps`: the flow gets that many coupling steps, the exported file says so and loads with
/// them in the runtime; a run saved before the field existed reads as the preset.
#[test]
fn flow_steps_override_the_preset_and_survive_export() {
    let _guard = serial();
    let data = lasa();
    let preset = arch(Kind::NinaTransformer, &data);
    assert_eq!(preset.flow_config().n_layers, 6);
    let a = Arch {
        flow_steps: Some(3),
        ..preset.clone()
    };
    assert_eq!(a.flow_config().n_layers, 3);
    let mut old = serde_json::to_value(&preset).unwrap();
    assert!(
        old.get("flow_steps").is_none(),
        "None is not written: {old}"
    );
    old.as_object_mut().unwrap().remove("flow_steps");
    let back: Arch = serde_json::from_value(old).unwrap();
    assert_eq!(back, preset);
    let flower = Arch {
        flow_steps: Some(3),
        ..arch(Kind::Flower, &data)
    };
    let err = Trainer::<Cpu>::new(flower, hyper(1), data.clone(), "lasa", Default::default())
        .err()
        .expect("flow steps on FLOWER must be refused")
        .to_string();
    assert!(err.contains("not flower"), "{err}");
    let t = trainer(a, hyper(1), &data);
    let path = tmp("flow-steps").join("m.safetensors");
    let arch = t.state.arch.clone();
    export::save(&t.valid_ema(), &arch, serde_json::json!({}), None, &path).unwrap();
    let m = nina_runtime::NinaModel::open(&path, None).unwrap();
    assert_eq!(m.config.n_layers, 3);
    assert_eq!(m.steps.len(), 3);
}

/// `--extend-to`: a finished run continues to a new total on the longer run's schedule (a warm
/// restart); a total below the saved step is refused with a message naming that step.
#[test]
fn a_finished_run_extends_on_the_longer_schedule() {
    use nina_train::optim::TriStage;
    let _guard = serial();
    let data = lasa();
    let dir = tmp("extend");
    let h = hyper(4);
    let mut t = trainer(arch(Kind::NinaMlp, &data), h.clone(), &data);
    for _ in 0..4 {
        t.step();
    }
    t.save(&dir).unwrap();
    let before = param_values(&t.model.valid());
    drop(t);
    let same = Trainer::<Cpu>::resume(&dir, data.clone(), Default::default()).unwrap();
    assert_eq!((same.state.step, same.state.hyper.steps), (4, 4));
    drop(same);
    let mut t =
        Trainer::<Cpu>::resume_with(&dir, data.clone(), Default::default(), extend(20, None))
            .unwrap();
    assert_eq!((t.state.step, t.state.hyper.steps), (4, 20));
    let (short, long) = (
        TriStage::reference(h.lr, 4).lr(4),
        TriStage::reference(h.lr, 20).lr(4),
    );
    assert!((t.lr() - long).abs() < 1e-12 && (long - short).abs() > 1e-4 * h.lr);
    assert_eq!(
        param_values(&t.model.valid()),
        before,
        "resume changed the weights"
    );
    while t.state.step < t.state.hyper.steps {
        t.step();
    }
    assert_eq!(t.state.step, 20);
    assert_ne!(param_values(&t.model.valid()), before);
    let err = Trainer::<Cpu>::resume_with(&dir, data.clone(), Default::default(), extend(2, None))
        .err()
        .expect("extending below the saved step must fail")
        .to_string();
    assert!(err.contains("already at step 4"), "{err}");
    // `--cooldown`: the extended run anneals to zero over its last 8 steps, from where the 20-step
    // schedule is at step 12; one that does not fit is refused.
    let mut t =
        Trainer::<Cpu>::resume_with(&dir, data.clone(), Default::default(), extend(20, Some(8)))
            .unwrap();
    assert_eq!(t.state.hyper.cooldown, 8);
    assert!((t.lr() - long).abs() < 1e-12, "the cooldown starts later");
    let top = TriStage::reference(h.lr, 20).lr(12);
    let mut lrs = Vec::new();
    while t.state.step < 20 {
        lrs.push(t.lr());
        t.step();
    }
    assert!((lrs[8] - top).abs() < 1e-12, "{lrs:?}");
    assert!((lrs[15] - top / 8.0).abs() < 1e-12, "{lrs:?}");
    assert!(lrs[8..].windows(2).all(|w| w[1] < w[0]), "{lrs:?}");
    assert_eq!(t.lr(), 0.0);
    t.save(&dir).unwrap();
    let again = Trainer::<Cpu>::resume(&dir, data.clone(), Default::default()).unwrap();
    assert_eq!(
        again.state.hyper.cooldown, 8,
        "the cooldown is saved with the run"
    );
    let err =
        Trainer::<Cpu>::resume_with(&dir, data.clone(), Default::default(), extend(30, Some(31)))
            .err()
            .expect("a cooldown longer than the run must fail")
            .to_string();
    assert!(
        err.contains("cooldown of 31 steps does not fit in a run of 30"),
        "{err}"
    );
    // `--resume --sigma`: the action-noise amplitude is replaced from the saved step on (the batch
    // and its noise draws are the step's own, so only sigma can change the loss), saved with the
    // run; a negative or NaN amplitude is refused.
    let first_loss = |sigma: Option<f64>| {
        let change = Reschedule {
            extend_to: Some(21),
            sigma,
            ..Default::default()
        };
        let mut t =
            Trainer::<Cpu>::resume_with(&dir, data.clone(), Default::default(), change).unwrap();
        (t.step(), t)
    };
    let (kept, _) = first_loss(None);
    let (same, _) = first_loss(Some(h.sigma));
    let (wider, t) = first_loss(Some(0.3));
    assert_eq!(
        kept, same,
        "an explicit sigma equal to the run's changes nothing"
    );
    assert!((wider - kept).abs() > 1e-3, "{kept} vs {wider}");
    assert_eq!(t.state.hyper.sigma, 0.3);
    t.save(&dir).unwrap();
    let again = Trainer::<Cpu>::resume(&dir, data.clone(), Default::default()).unwrap();
    assert_eq!(again.state.hyper.sigma, 0.3, "sigma is saved with the run");
    // The run remembers which resume changed what, and from which step (for the model card); a
    // plain resume adds nothing.
    let steps: Vec<(usize, Option<usize>, Option<usize>, Option<f64>)> = again
        .state
        .reschedules
        .iter()
        .map(|(k, r)| (*k, r.extend_to, r.cooldown, r.sigma))
        .collect();
    assert_eq!(
        steps,
        [
            (4, Some(20), Some(8), None),
            (20, Some(21), None, Some(0.3))
        ]
    );
    for bad in [-0.01, f64::NAN] {
        let change = Reschedule {
            sigma: Some(bad),
            ..Default::default()
        };
        let err = Trainer::<Cpu>::resume_with(&dir, data.clone(), Default::default(), change)
            .err()
            .expect("a bad sigma must fail")
            .to_string();
        assert!(
            err.contains("action noise sigma must be a finite number >= 0"),
            "{err}"
        );
    }
    // A state.json saved before `reschedules` existed resumes with an empty list.
    let path = dir.join("state.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert!(v.as_object_mut().unwrap().remove("reschedules").is_some());
    std::fs::write(&path, v.to_string()).unwrap();
    let old = Trainer::<Cpu>::resume(&dir, data, Default::default()).unwrap();
    assert!(old.state.reschedules.is_empty() && old.state.hyper.sigma == 0.3);
}

fn extend(steps: usize, cooldown: Option<usize>) -> Reschedule {
    Reschedule {
        extend_to: Some(steps),
        cooldown,
        noise_clamp: None,
        sigma: None,
    }
}

#[test]
fn baselines_train_export_and_load() {
    let _guard = serial();
    let data = lasa();
    for kind in [Kind::Flower, Kind::Mse] {
        let mut t = trainer(arch(kind, &data), hyper(30), &data);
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
            export::load::<<Cpu as AutodiffBackend>::InnerBackend>(&path, &Default::default())
                .unwrap();
        assert!(nina.is_none() && a2.as_ref() == Some(&t.state.arch));
        if kind == Kind::Flower {
            // The RMSNorm weights train (parameters, as the reference's are), not constants left at 1.
            // (Not the cross-attention's q/k norms: with one context token its softmax is 1 whatever
            // the keys, so their gradient is zero, in the reference too.)
            let bytes = std::fs::read(&path).unwrap();
            let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
            for name in [
                "cond_norm.weight",
                "dit.0.norm1.weight",
                "dit.0.norm3.weight",
                "dit.0.self_attn.q_norm.weight",
                "dit.0.self_attn.k_norm.weight",
            ] {
                let t = st.tensor(name).unwrap();
                let v: Vec<f32> = t
                    .data()
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                    .collect();
                assert!(
                    v.iter().any(|x| (x - 1.0).abs() > 1e-5),
                    "{name} stayed at its initial 1: {v:?}"
                );
            }
        }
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
        let want = x.chunk(data.state(s), 0, 1).unwrap();
        assert_eq!(
            want,
            y.chunk(data.state(s), 0, 1).unwrap(),
            "{}",
            kind.as_str()
        );

        // The runtime's executor for the same file (what `nina serve` runs) gives the same chunk for
        // the same noise, and says it has no likelihood.
        let b = nina_runtime::baseline::BaselineFile::open(&path)
            .unwrap()
            .expect("a baseline file");
        assert_eq!(b.kind.as_str(), kind.as_str());
        let cfg = &t.state.arch;
        assert_eq!(
            (b.shape.act_window_size, b.shape.action_dim),
            (cfg.horizon, cfg.action_dim)
        );
        let h = b
            .encoder
            .as_ref()
            .expect("encoder")
            .encode(data.state(s), &[0])
            .unwrap();
        let mut z = vec![0.0; cfg.horizon * cfg.action_dim];
        nina_runtime::policy::gaussian_noise(
            &mut <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1),
            &mut z,
            1.0,
        );
        let backend = if kind == Kind::Mse {
            "cpu"
        } else {
            "burn-ndarray"
        };
        let mut exec = b.executor(backend, None).unwrap();
        let out = exec.inverse(&h, 1, &z, 1).unwrap();
        let got: Vec<f32> = out.actions.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        let err = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        eprintln!(
            "{}: runtime executor vs training sampler max |diff| {err:e}",
            kind.as_str()
        );
        assert!(err < 1e-5, "{}: {err}", kind.as_str());
        assert!(out.log_prob.iter().all(|v| v.is_nan()));
        let e = exec.forward(&h, 1, &got, 1).unwrap_err().to_string();
        assert!(e.contains("no exact log-likelihood"), "{e}");
        let e = b
            .executor("wgpu", None)
            .err()
            .expect("no fused path")
            .to_string();
        assert!(e.contains("--backend"), "{e}");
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
        &PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../tests/fixtures/nina/mlp-paper/model.safetensors"),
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

/// `eval --split train` scores the training demonstrations and `held-out` the held-out ones: every
/// episode of the split once, with the split named in the report.
#[test]
fn rollouts_score_the_chosen_split() {
    use nina_train::eval::{report, rollouts, Split};
    /// Stands still: every rollout stays at its demonstration's first state.
    struct Still(usize);
    impl Sampler for Still {
        fn chunk(&mut self, _: &[f32], _: usize, _: u64) -> anyhow::Result<Vec<f32>> {
            Ok(vec![0.0; self.0])
        }
    }
    let data = lasa();
    let mut still = Still(10 * data.action_dim);
    for split in [Split::HeldOut, Split::Train] {
        let tasks = rollouts(&mut still, &data, 10, 0, split).unwrap();
        let want = data
            .episodes
            .iter()
            .filter(|e| e.held_out == (split == Split::HeldOut))
            .count();
        assert_eq!(tasks.len(), want, "{split:?}");
        // Standing still is far from every handwriting demonstration.
        assert!(tasks.iter().all(|t| t.dtw_mm.is_finite() && t.dtw_mm > 1.0));
        let r = report("mse", None, tasks, &data, split);
        assert_eq!((r.split, r.episodes), (split, want));
        let json = serde_json::to_value(&r).unwrap();
        let name = if split == Split::Train {
            "train"
        } else {
            "held-out"
        };
        assert_eq!(json["split"], name);
    }
}

#[test]
fn a_run_starts_from_an_exported_policy() {
    let _guard = serial();
    let data = lasa();
    let dir = tmp("init");
    let mut deep = arch(Kind::NinaTransformer, &data);
    deep.flow_steps = Some(4);
    for a in [
        arch(Kind::NinaMlp, &data),
        arch(Kind::NinaTransformer, &data),
        deep,
        arch(Kind::Flower, &data),
        arch(Kind::Mse, &data),
    ] {
        let kind = a.kind.as_str();
        let mut src = trainer(a, hyper(15), &data);
        for _ in 0..15 {
            src.step();
        }
        let path = dir.join(format!(
            "{kind}-{:?}.safetensors",
            src.state.arch.flow_steps
        ));
        let card = serde_json::json!({"name": "source", "training": {"steps": 15}, "data": {"file": "lasa"}});
        export::save(&src.valid_ema(), &src.state.arch, card, None, &path).unwrap();

        let mut t =
            Trainer::<Cpu>::from_export(&path, hyper(5), data.clone(), "lasa", Default::default())
                .unwrap();
        // NinA files hold no `nina.arch`: the architecture is rebuilt from the flow config.
        assert_eq!(t.state.arch, src.state.arch, "{kind}");
        // The run's weights, and its EMA's, are the file's (the source's EMA weights).
        let want = param_values(&src.valid_ema());
        assert_eq!(param_values(&t.model.valid()), want, "{kind}");
        assert_eq!(param_values(&t.valid_ema()), want, "{kind}");
        let init = t.state.init.clone().expect("the run records its init");
        assert_eq!(
            (
                init["name"].as_str(),
                init["steps"].as_u64(),
                init["kind"].as_str()
            ),
            (Some("source"), Some(15), Some(kind))
        );
        assert_eq!(
            init["file"].as_str(),
            Some(path.display().to_string().as_str())
        );
        // It starts where the source left off: on the same seeded batch, a lower loss than fresh
        // weights (15 steps at lr 3e-3 are past the first loss; 40 took 3.5 min of CI in debug).
        let mut fresh = trainer(src.state.arch.clone(), hyper(5), &data);
        let (from_file, from_scratch) = (t.step(), fresh.step());
        println!("{kind}: first loss from the export {from_file:.3}, from fresh weights {from_scratch:.3}");
        assert!(
            from_file < from_scratch,
            "{kind}: {from_file} vs {from_scratch}"
        );

        // A dataset of other sizes is refused, naming each mismatch.
        let other = Arc::new(synthetic(data.state_dim, 3, 12, 4, 0));
        let e =
            Trainer::<Cpu>::from_export(&path, hyper(5), other, "synthetic", Default::default())
                .err()
                .expect("mismatched data")
                .to_string();
        assert!(
            e.contains("does not fit this dataset")
                && e.contains("action size 2 (the dataset's: 3)")
                && e.contains(&format!(
                    "task count {} (the dataset's: 0)",
                    data.num_tasks()
                )),
            "{e}"
        );
    }
    // A file that is no policy at all.
    let junk = dir.join("junk.safetensors");
    std::fs::write(&junk, b"not a safetensors file").unwrap();
    assert!(
        Trainer::<Cpu>::from_export(&junk, hyper(5), data.clone(), "lasa", Default::default())
            .is_err()
    );
}

/// `Hyper::threads`: a step cut into shards on their own threads is the one-shard step up to the
/// rounding of the gradients' average (the same batch and noise), a sharded run resumes bit for
/// bit, and a Transformer with dropout refuses shards (its masks would race on one generator).
#[test]
fn data_parallel_shards_train_the_same_run() {
    let _guard = serial();
    let data = lasa();
    for kind in [Kind::NinaMlp, Kind::NinaTransformer, Kind::Mse] {
        let h = |threads| Hyper {
            threads,
            dropout: 0.0,
            ..hyper(6)
        };
        let mut one = trainer(arch(kind, &data), h(1), &data);
        let mut three = trainer(arch(kind, &data), h(3), &data);
        let (a, b): (Vec<f64>, Vec<f64>) = (0..6).map(|_| (one.step(), three.step())).unzip();
        let rel = |x: f64, y: f64| (x - y).abs() / x.abs().max(1.0);
        println!("{}: 1 shard {a:.5?}, 3 shards {b:.5?}", kind.as_str());
        assert!(
            rel(a[0], b[0]) < 1e-5,
            "{}: the first step's loss differs: {} against {}",
            kind.as_str(),
            a[0],
            b[0]
        );
        for (x, y) in a.iter().zip(&b) {
            assert!(
                rel(*x, *y) < 1e-3,
                "{}: losses {a:?} against {b:?}",
                kind.as_str()
            );
        }
        // A sharded run resumes exactly.
        let dir = tmp(&format!("shards-{}", kind.as_str()));
        let mut first = trainer(arch(kind, &data), h(3), &data);
        for _ in 0..3 {
            first.step();
        }
        first.save(&dir).unwrap();
        let mut resumed = Trainer::<Cpu>::resume(&dir, data.clone(), Default::default()).unwrap();
        assert_eq!(resumed.state.hyper.threads, 3);
        for _ in 0..3 {
            resumed.step();
        }
        assert_eq!(
            param_values(&three.model.valid()),
            param_values(&resumed.model.valid()),
            "{}: a resumed sharded run diverged",
            kind.as_str()
        );
    }
    let err = Trainer::<Cpu>::new(
        arch(Kind::NinaTransformer, &data),
        Hyper {
            threads: 2,
            dropout: 0.1,
            ..hyper(6)
        },
        data.clone(),
        "lasa",
        Default::default(),
    )
    .err()
    .expect("shards with dropout are refused");
    assert!(
        err.to_string().contains("--dropout 0"),
        "unexpected error: {err}"
    );
}

/// `--eval-every` records the held-out loss of the EMA weights (the same chunks and noise each
/// time), `--patience` stops a run whose held-out loss stopped improving, and a stopped run
/// resumes as stopped.
#[test]
fn heldout_loss_is_recorded_and_patience_stops_a_stalled_run() {
    let _guard = serial();
    let data = lasa();
    // lr 0: the weights never move, so the held-out loss never improves on its first value.
    let h = Hyper {
        lr: 0.0,
        eval_every: 2,
        patience: 2,
        ..hyper(20)
    };
    let dir = tmp("patience");
    let mut t = trainer(arch(Kind::NinaMlp, &data), h, &data);
    t.run(&dir, true).unwrap();
    assert_eq!(t.state.stopped_early, Some(6), "{:?}", t.state.heldout);
    assert_eq!(t.state.step, 6);
    let curve: Vec<f64> = t.state.heldout.iter().map(|p| p.1).collect();
    assert_eq!(curve.len(), 3);
    assert!(
        curve
            .iter()
            .all(|&v| (v - curve[0]).abs() < 1e-5 * curve[0].abs().max(1.0)),
        "{curve:?}"
    );
    let mut again = Trainer::<Cpu>::resume(&dir, data.clone(), Default::default()).unwrap();
    again.run(&dir, true).unwrap();
    assert_eq!(again.state.step, 6, "a stopped run stays stopped");
    // With learning, the held-out loss falls and no stop comes.
    let mut learning = trainer(
        arch(Kind::NinaMlp, &data),
        Hyper {
            eval_every: 10,
            patience: 3,
            ..hyper(40)
        },
        &data,
    );
    learning.run(&tmp("patience-learning"), true).unwrap();
    let c = &learning.state.heldout;
    assert_eq!((learning.state.step, c.len()), (40, 4), "{c:?}");
    assert!(c[3].1 < c[0].1, "held-out loss did not fall: {c:?}");
    assert!(nina_train::trainer::stalled(
        &[(1, 1.0), (2, 1.0), (3, 1.5)],
        2
    ));
    assert!(!nina_train::trainer::stalled(
        &[(1, 1.0), (2, 1.0), (3, 0.5)],
        2
    ));
    assert!(!nina_train::trainer::stalled(&[(1, 1.0), (2, 2.0)], 0));
}

/// Every float parameter's gradient, flattened in visiting order.
fn param_grads<B: AutodiffBackend, M: AutodiffModule<B>>(
    m: &M,
    grads: &burn::optim::GradientsParams,
) -> Vec<Vec<f32>> {
    struct G<'a>(&'a burn::optim::GradientsParams, Vec<Vec<f32>>);
    impl<B: AutodiffBackend> burn::module::ModuleVisitor<B> for G<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<B, D>>) {
            let g = self.0.get::<B::InnerBackend, D>(p.id);
            self.1
                .push(g.map_or_else(Vec::new, |g| g.into_data().to_vec::<f32>().unwrap()));
        }
    }
    let mut g = G(grads, Vec::new());
    m.visit(&mut g);
    g.1
}

/// The fused pieces of a step on burn-flex (GELU as one node with flex's exact backward, the layer
/// norm backward in one pass per row) give the gradients that burn-ndarray's composed ops give, on
/// the same weights and batch; the fused AdamW gives burn's AdamW's bits, and the one-pass EMA the
/// tensor expression's.
#[test]
fn the_fused_step_matches_the_plain_one() {
    use burn::optim::{AdamWConfig, GradientsParams, SimpleOptimizer};
    use nina_runtime::flow::convert::has_exact_fused_gelu;
    use nina_train::optim::FusedAdamW;
    type Nd = nina_train::NdarrayBackend;
    type Inner = <Cpu as AutodiffBackend>::InnerBackend;
    let _guard = serial();
    assert!(has_exact_fused_gelu::<Cpu>(&Default::default()));
    assert!(has_exact_fused_gelu::<Inner>(&Default::default()));
    assert!(!has_exact_fused_gelu::<Nd>(&Default::default()));
    // flex's f32 erf, tanh and exp (nina's vectorisable ones) against f64 libm.
    let xs: Vec<f32> = (0..=20_000).map(|i| -10.0 + i as f32 / 1000.0).collect();
    let x = Tensor::<Inner, 1>::from_floats(xs.as_slice(), &Default::default());
    let vals = |t: Tensor<Inner, 1>| t.into_data().to_vec::<f32>().unwrap();
    let (erf, tanh, exp) = (vals(x.clone().erf()), vals(x.clone().tanh()), vals(x.exp()));
    for (i, &v) in xs.iter().enumerate() {
        let v = v as f64;
        assert!(
            (erf[i] as f64 - libm::erf(v)).abs() < 1e-6,
            "erf({v}) = {}",
            erf[i]
        );
        assert!(
            (tanh[i] as f64 - v.tanh()).abs() < 1e-6,
            "tanh({v}) = {}",
            tanh[i]
        );
        assert!(
            ((exp[i] as f64 - v.exp()) / v.exp()).abs() < 3e-7,
            "exp({v}) = {}",
            exp[i]
        );
    }
    let data = lasa();
    for kind in [Kind::NinaMlp, Kind::NinaTransformer, Kind::Flower] {
        let h = Hyper {
            dropout: 0.0,
            sigma: 0.0,
            ..hyper(4)
        };
        let flex = trainer(arch(kind, &data), h.clone(), &data);
        let nd = Trainer::<Nd>::new(
            arch(kind, &data),
            h,
            data.clone(),
            "lasa",
            Default::default(),
        )
        .unwrap();
        assert_eq!(param_values(&flex.model), param_values(&nd.model));
        let (lf, ln) = (
            flex.model.loss(&flex.batch(3), 0.0, true),
            nd.model.loss(&nd.batch(3), 0.0, true),
        );
        let (vf, vn) = (
            lf.clone().into_scalar() as f64,
            ln.clone().into_scalar() as f64,
        );
        let gf = param_grads(
            &flex.model,
            &GradientsParams::from_grads(lf.backward(), &flex.model),
        );
        let gn = param_grads(
            &nd.model,
            &GradientsParams::from_grads(ln.backward(), &nd.model),
        );
        assert!(
            (vf - vn).abs() <= 1e-4 * vn.abs().max(1.0),
            "{}: loss {vf} on flex, {vn} on ndarray",
            kind.as_str()
        );
        assert_eq!(gf.len(), gn.len());
        let scale = gn.iter().flatten().fold(0f32, |m, v| m.max(v.abs()));
        let mut worst = 0f32;
        for (a, b) in gf.iter().zip(&gn) {
            assert_eq!(a.len(), b.len(), "{}: a gradient is missing", kind.as_str());
            for (x, y) in a.iter().zip(b) {
                worst = worst.max((x - y).abs());
            }
        }
        println!(
            "{}: loss {vf:.6} / {vn:.6}, gradients max |flex - ndarray| {worst:.2e} (largest {scale:.2e})",
            kind.as_str()
        );
        assert!(
            scale > 0.0 && worst <= 1e-4 * scale,
            "{}: {worst} of {scale}",
            kind.as_str()
        );
    }

    // AdamW: five steps on the same values, fused (host) against burn's, with and without decay.
    let d = Default::default();
    let t = |seed: u64| {
        Tensor::<Inner, 2>::random([7, 33], burn::tensor::Distribution::Normal(0.0, 1.0), &d)
            .mul_scalar(seed as f64 * 0.5 + 0.1)
    };
    for wd in [0.05f32, 0.0] {
        let cfg = AdamWConfig::new()
            .with_beta_1(0.9)
            .with_beta_2(0.95)
            .with_epsilon(1e-8)
            .with_weight_decay(wd);
        let plain = cfg.build();
        let params = nina_train::optim::AdamWParams {
            beta_1: 0.9,
            beta_2: 0.95,
            epsilon: 1e-8,
            weight_decay: wd,
        };
        let fused = FusedAdamW::new(params, true);
        let mut p1 = t(1);
        let mut p2 = p1.clone();
        let (mut s1, mut s2) = (None, None);
        for k in 0..5u64 {
            let g = t(k + 2);
            let lr = 1e-3 * (k + 1) as f64;
            (p1, s1) = plain.step(lr, p1, g.clone(), s1);
            (p2, s2) = fused.step(lr, p2, g, s2);
        }
        let bits = |x: Tensor<Inner, 2>| x.into_data().to_vec::<f32>().unwrap();
        assert_eq!(bits(p1), bits(p2), "AdamW (wd {wd}): parameters");
        let (s1, s2) = (s1.unwrap().momentum, s2.unwrap().momentum);
        assert_eq!(s1.time, s2.time);
        assert_eq!(bits(s1.moment_1), bits(s2.moment_1), "AdamW (wd {wd}): m");
        assert_eq!(bits(s1.moment_2), bits(s2.moment_2), "AdamW (wd {wd}): v");
    }

    // The whole step: the one-pass optimiser and EMA (host) against burn's tensor operations, four
    // steps each, then a checkpoint of the host path resumed for two more: the same bits.
    for (kind, threads) in [(Kind::NinaMlp, 1), (Kind::Mse, 1), (Kind::NinaMlp, 2)] {
        let h = Hyper {
            threads,
            ..hyper(6)
        };
        let mut host = trainer(arch(kind, &data), h.clone(), &data);
        let mut tensor = trainer(arch(kind, &data), h, &data).with_tensor_step();
        for _ in 0..4 {
            assert_eq!(host.step(), tensor.step(), "{}: loss", kind.as_str());
        }
        assert_eq!(
            param_values(&host.model),
            param_values(&tensor.model),
            "{}",
            kind.as_str()
        );
        assert_eq!(
            param_values(&host.valid_ema()),
            param_values(&tensor.valid_ema()),
            "{}: EMA",
            kind.as_str()
        );
        assert_ne!(
            param_values(&host.valid_ema()),
            param_values(&host.model.valid())
        );
        let dir = tmp(&format!("host-step-{}", kind.as_str()));
        host.save(&dir).unwrap();
        let mut resumed = Trainer::<Cpu>::resume(&dir, data.clone(), Default::default()).unwrap();
        for _ in 0..2 {
            assert_eq!(
                resumed.step(),
                tensor.step(),
                "{}: resumed loss",
                kind.as_str()
            );
        }
        assert_eq!(param_values(&resumed.model), param_values(&tensor.model));
        assert_eq!(
            param_values(&resumed.valid_ema()),
            param_values(&tensor.valid_ema())
        );
    }
}
