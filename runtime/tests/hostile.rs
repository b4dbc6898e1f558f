//! Hostile input against the policy layer: each defect found by trying the front ends as an adversary
//! would, reproduced here, now refused with a clear error naming the input, before any work or
//! allocation it would cost, and never a NaN returned as a success.

use nina_runtime::io::{self, TensorFile};
use nina_runtime::policy::{BackendChoice, InputNames, Loaded, Noise, Observation, Request, Work};
use nina_runtime::{NinaError, NinaModel, Policy};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

/// Counts the bytes allocated on the thread that turns counting on.
struct Counting;
static COUNT: AtomicBool = AtomicBool::new(false);
static BYTES: AtomicUsize = AtomicUsize::new(0);
thread_local! {
    static ME: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNT.load(Ordering::Relaxed) && ME.with(|m| m.get()) {
            BYTES.fetch_add(l.size(), Ordering::Relaxed);
        }
        System.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        if COUNT.load(Ordering::Relaxed) && ME.with(|m| m.get()) {
            BYTES.fetch_add(new, Ordering::Relaxed);
        }
        System.realloc(p, l, new)
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// One counting section at a time.
static SECTION: Mutex<()> = Mutex::new(());

/// Runs `f` and returns its result with the bytes it allocated on this thread.
fn allocated<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let _g = SECTION.lock().unwrap_or_else(|p| p.into_inner());
    BYTES.store(0, Ordering::SeqCst);
    ME.with(|m| m.set(true));
    COUNT.store(true, Ordering::SeqCst);
    let out = f();
    COUNT.store(false, Ordering::SeqCst);
    ME.with(|m| m.set(false));
    (out, BYTES.load(Ordering::SeqCst))
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn shipped(name: &str) -> PathBuf {
    root().join("models").join(name)
}

fn cpu(name: &str) -> Policy {
    let loaded = Loaded::open(shipped(name).to_str().unwrap(), None, 0).unwrap();
    Policy::on(loaded, "cpu".parse::<BackendChoice>().unwrap()).unwrap()
}

fn msg(e: NinaError) -> String {
    e.to_string()
}

/// The 30-byte request that made the server draw 2.6 GB of noise before looking at `h`: refused
/// from the counts alone, allocating almost nothing.
#[test]
fn a_tiny_request_for_huge_work_is_refused_before_any_allocation() {
    let p = cpu("mt10-mlp.safetensors");
    let rules = p.rules().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let h = [0.5f32];
    let req = Request::sample(&h[..], 4096, 4096).with_names(InputNames::SERVER);
    let (r, bytes) = allocated(|| rules.prepare(req, &mut rng));
    let e = msg(r.unwrap_err());
    assert!(e.contains("num_samples") && e.contains("max rows"), "{e}");
    assert!(
        bytes < 16 << 10,
        "a refused request allocated {bytes} bytes"
    );
    // The right number of observations but a short h: refused by length before the encoder or
    // the noise.
    let req = Request::sample(&h[..], 4, 16).with_names(InputNames::SERVER);
    let (r, bytes) = allocated(|| rules.prepare(req, &mut rng));
    let e = msg(r.unwrap_err());
    assert!(e.contains("input `h`") && e.contains("got 1"), "{e}");
    assert!(
        bytes < 16 << 10,
        "a refused request allocated {bytes} bytes"
    );
}

/// A request inside the old documented limits (512 observations x 4096 samples of the MT10 model)
/// aborted the server building a 3.3 GB reply; the result-size limit refuses it, naming the limit.
#[test]
fn a_result_larger_than_the_limit_is_refused_naming_it() {
    let mut p = cpu("mt10-mlp.safetensors");
    p.set_limits(
        nina_runtime::Limits {
            max_rows: usize::MAX,
            ..nina_runtime::Limits::default()
        }
        .raised_by("--max-result-bytes"),
    );
    let v = p.config().vlm_dim;
    let h = vec![0.1f32; 512 * v];
    let rules = p.rules().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let req = Request::sample(&h[..], 512, 4096).with_names(InputNames::SERVER);
    let (r, bytes) = allocated(|| rules.prepare(req, &mut rng));
    let e = msg(r.unwrap_err());
    assert!(
        e.contains("max result bytes")
            && e.contains("--max-result-bytes")
            && e.contains("2097152 chunks"),
        "{e}"
    );
    assert!(
        bytes < 16 << 10,
        "a refused request allocated {bytes} bytes"
    );
}

/// Rewrites a model file's `key` metadata JSON with `edit`.
fn with_metadata(file: &str, key: &str, edit: impl Fn(&mut serde_json::Value)) -> Vec<u8> {
    let bytes = std::fs::read(shipped(file)).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut md = meta.metadata().clone().unwrap_or_default();
    let mut v: serde_json::Value = serde_json::from_str(&md[key]).unwrap();
    edit(&mut v);
    md.insert(key.to_string(), v.to_string());
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let tensors: Vec<(String, safetensors::tensor::TensorView)> =
        st.iter().map(|(n, t)| (n.to_string(), t)).collect();
    safetensors::serialize(tensors, Some(md)).unwrap()
}

fn load_bytes(label: &str, bytes: Vec<u8>) -> Result<(), String> {
    let f = TensorFile::from_bytes(label, bytes).map_err(msg)?;
    match io::policy_kind(&f).map_err(msg)? {
        nina_runtime::PolicyKind::Nina => nina_runtime::NinaModel::from_file(&f, None)
            .map(|_| ())
            .map_err(msg),
        _ => nina_runtime::baseline::BaselineFile::from_file(&f)
            .map(|_| ())
            .map_err(msg),
    }
}

/// Size fields of a file's metadata were used before any check: `n_layers` or `block_depth` of 1e12
/// aborted in `Vec::with_capacity`, 2^62 panicked, FLOWER's `rope_max_len` grew to tens of GB and a
/// huge `num_sampling_steps` never answered. Each is now refused at load, naming the field.
#[test]
fn absurd_metadata_sizes_are_refused_at_load() {
    let cases: Vec<(&str, &str, &str, serde_json::Value)> = vec![
        (
            "mt10-mlp.safetensors",
            "nina.config",
            "n_layers",
            1_000_000_000_000u64.into(),
        ),
        (
            "mt10-mlp.safetensors",
            "nina.config",
            "n_layers",
            (1u64 << 62).into(),
        ),
        (
            "mt10-transformer.safetensors",
            "nina.config",
            "block_depth",
            1_000_000_000_000u64.into(),
        ),
        (
            "mt10-mlp.safetensors",
            "nina.config",
            "vlm_dim",
            (1u64 << 62).into(),
        ),
        (
            "mt10-flower.safetensors",
            "nina.flower_config",
            "rope_max_len",
            300_000_000u64.into(),
        ),
        (
            "mt10-flower.safetensors",
            "nina.flower_config",
            "num_sampling_steps",
            1_000_000_000_000u64.into(),
        ),
        (
            "mt10-flower.safetensors",
            "nina.flower_config",
            "n_layers",
            1_000_000_000_000u64.into(),
        ),
    ];
    for (file, key, field, value) in cases {
        let bytes = with_metadata(file, key, |v| v[field] = value.clone());
        let t0 = std::time::Instant::now();
        let (r, alloc) = allocated(|| load_bytes("hostile.safetensors", bytes.clone()));
        let e = r.expect_err(field);
        assert!(
            e.contains(field) && e.contains("bound"),
            "{file} {field}={value}: {e}"
        );
        assert!(
            t0.elapsed().as_secs() < 5,
            "{field}: took {:?}",
            t0.elapsed()
        );
        // The file itself is read into memory; nothing near what the field asks for is allocated.
        assert!(
            alloc < 8 * bytes.len() + (1 << 20),
            "{field}: {alloc} bytes allocated"
        );
    }
}

/// A zeroed PLU `P` left samples unchanged but moved log p from -902 to 24: refused, naming the
/// tensor.
#[test]
fn a_plu_buffer_that_is_not_a_permutation_is_refused() {
    let f =
        TensorFile::open(&root().join("tests/fixtures/nina/mlp-small/model.safetensors")).unwrap();
    let cfg = nina_runtime::model::file::read_config(
        &root().join("tests/fixtures/nina/mlp-small/config.json"),
    )
    .unwrap();
    let model = NinaModel::from_tensors(&f, cfg.clone()).unwrap();
    for (name, edit) in [("nf.layers.2.P", 0usize), ("nf.layers.5.P_inv", 1)] {
        let mut t = model.tensors();
        for (n, tensor) in t.iter_mut() {
            if n == name {
                match edit {
                    0 => tensor.data.iter_mut().for_each(|b| *b = 0),
                    // Swap two rows of P_inv: still a permutation, but not P's inverse.
                    _ => {
                        let row = 70 * 4;
                        let (a, b) = tensor.data.split_at_mut(row);
                        a.swap_with_slice(&mut b[..row]);
                    }
                }
            }
        }
        let bytes = io::tensors::serialize(&t, Default::default()).unwrap();
        let err = nina_runtime::NinaModel::from_bytes("plu.safetensors", bytes, Some(cfg.clone()))
            .unwrap_err();
        assert!(
            matches!(&err, NinaError::Permutation { name: n, .. } if n == name),
            "{name}: {err}"
        );
    }
}

fn sample_err(p: &mut Policy, req: Request<'_>) -> String {
    match p.run(req) {
        Ok(o) => panic!(
            "expected an error, got a result (first value {:?})",
            o.values.first()
        ),
        Err(e) => msg(e),
    }
}

/// NaN actions were returned as successes (weights finite but extreme; explicit noise of 3e38; NaN
/// passes through the clamp). Each is an error naming the sample, and where the model overflowed.
#[test]
fn a_non_finite_result_is_an_error_naming_where_it_appeared() {
    // Explicit noise of 3e38: blamed on the noise.
    let mut p = cpu("lasa-mlp.safetensors");
    let f = p.config().flat_dim();
    let mut z = vec![0.1f32; 2 * f];
    z[f + 3] = 3e38;
    let req = Request::sample(Vec::new(), 1, 2)
        .with_obs(Observation::State {
            states: vec![0.5, -0.3].into(),
            tasks: vec![13].into(),
        })
        .with_noise(Noise::Given(z.as_slice().into()));
    let e = sample_err(&mut p, req);
    assert!(
        e.contains("non-finite") && e.contains("sample 1 of observation 0") && e.contains("noise"),
        "{e}"
    );
    // Extreme (finite) weights: the conditioning overflows.
    let mut m = nina_runtime::NinaModel::open(&shipped("lasa-mlp.safetensors"), None).unwrap();
    m.cond_proj.weight.iter_mut().for_each(|w| *w *= 1e38);
    let mut p = Policy::on(m, "cpu".parse::<BackendChoice>().unwrap()).unwrap();
    let req = Request::sample(Vec::new(), 1, 3).with_obs(Observation::State {
        states: vec![0.5, -0.3].into(),
        tasks: vec![13].into(),
    });
    let e = sample_err(&mut p, req.clone().with_noise(Noise::Seed(1)));
    assert!(
        e.contains("non-finite") && e.contains("weights overflow") && e.contains("first at"),
        "{e}"
    );
    // The unclamped path says the same (NaN does not pass as a success either way).
    let e = sample_err(&mut p, req.with_noise(Noise::Seed(1)).with_clamp(false));
    assert!(e.contains("non-finite"), "{e}");
    // A batch through the server's path: the bad request fails, the good one in the same batch
    // does not.
    let mut ok = cpu("lasa-mlp.safetensors");
    let good = ok
        .prepare(
            Request::sample(Vec::new(), 1, 2)
                .with_obs(Observation::State {
                    states: vec![0.5, -0.3].into(),
                    tasks: vec![13].into(),
                })
                .with_noise(Noise::Seed(3)),
        )
        .unwrap();
    let mut bad_z = vec![0.0f32; 2 * f];
    bad_z[0] = 3e38;
    let bad = ok
        .prepare(
            Request::sample(Vec::new(), 1, 2)
                .with_obs(Observation::State {
                    states: vec![0.5, -0.3].into(),
                    tasks: vec![13].into(),
                })
                .with_noise(Noise::Given(bad_z.into())),
        )
        .unwrap();
    let out = ok.execute_batch(&[good.clone(), bad]);
    assert_eq!(out[0].1, 2, "the two requests ran as one call");
    let first = out[0].0.as_ref().expect("the good request succeeds");
    assert!(first.values.iter().all(|v| v.is_finite()));
    assert_eq!(first.values, ok.execute(&good).unwrap().values);
    let e = out[1].0.as_ref().unwrap_err().to_string();
    assert!(e.contains("non-finite") && e.contains("noise"), "{e}");
}

/// Messages blamed the wrong input: an observation of 3e38 was "input `h`: non-finite", a
/// temperature of 3e38 "input `noise`". Each now names what the user gave.
#[test]
fn errors_name_the_input_the_user_gave() {
    let mut p = cpu("mt10-mlp.safetensors");
    let mut obs = vec![0.0f32; 39];
    obs[4] = 3e38;
    let req = Request {
        obs: Observation::Either {
            values: obs.as_slice().into(),
            tasks: vec![2].into(),
        },
        n_obs: 1,
        n_samples: Some(1),
        work: Work::Sample {
            noise: Noise::Seed(0),
            temperature: 1.0,
            clamp: true,
            log_prob: true,
        },
        names: InputNames::CLI,
    };
    let e = sample_err(&mut p, req.clone());
    assert!(e.contains("input `--obs`") && e.contains("encoder"), "{e}");
    let e = sample_err(
        &mut p,
        Request {
            obs: Observation::Either {
                values: vec![0.1f32; 39].into(),
                tasks: vec![2].into(),
            },
            ..req.clone()
        }
        .with_temperature(3e38),
    );
    assert!(
        e.contains("input `--temperature`") && e.contains("overflow"),
        "{e}"
    );
    for t in [-1.0, f32::NAN, f32::INFINITY] {
        let e = sample_err(&mut p, req.clone().with_temperature(t));
        assert!(
            e.contains("input `--temperature`") && e.contains("non-negative"),
            "{t}: {e}"
        );
    }
    let e = sample_err(
        &mut p,
        Request {
            obs: Observation::Either {
                values: vec![0.1f32; 39].into(),
                tasks: vec![10].into(),
            },
            ..req.clone()
        },
    );
    assert!(e.contains("input `--task`") && e.contains("0..9"), "{e}");
    let e = sample_err(
        &mut p,
        Request {
            obs: Observation::Either {
                values: vec![0.1f32; 7].into(),
                tasks: vec![0].into(),
            },
            ..req.clone()
        },
    );
    assert!(
        e.contains("input `--obs`") && e.contains("39") && e.contains("got 7"),
        "{e}"
    );
    let e = sample_err(
        &mut p,
        Request {
            n_samples: Some(4_611_686_018_427_387_904),
            ..req
        },
    );
    assert!(e.contains("input `--n`") && e.contains("limit"), "{e}");
}

/// A log-likelihood asked of a policy that has none is refused before any work.
#[test]
fn baselines_refuse_likelihoods_before_work() {
    let mut p = cpu("mt10-mse.safetensors");
    let v = p.config().vlm_dim;
    let f = p.config().flat_dim();
    let e = sample_err(
        &mut p,
        Request::log_prob(vec![0.0f32; v], 1, vec![0.0f32; f]).with_names(InputNames::SERVER),
    );
    assert!(
        e.contains("no exact log-likelihood") && e.contains("`mse`"),
        "{e}"
    );
    let e = sample_err(
        &mut p,
        Request::sample(vec![0.0f32; v], 1, 1).with_names(InputNames::SERVER),
    );
    assert!(e.contains("return_log_prob"), "{e}");
    let out = p
        .run(Request::sample(vec![0.0f32; v], 1, 2).with_log_prob(false))
        .unwrap();
    assert_eq!(out.values.len(), 2 * f);
    assert!(out.log_prob.is_none());
}

/// A request on given noise or chunks counts its own samples: the same output as the count given
/// outright, and a length that is not a whole number of chunks refused naming the array.
#[test]
fn given_noise_and_chunks_count_their_own_samples() {
    let mut p = cpu("lasa-mlp.safetensors");
    let (v, f) = (p.config().vlm_dim, p.config().flat_dim());
    let h = vec![0.1f32; 2 * v];
    let z: Vec<f32> = (0..2 * 3 * f)
        .map(|i| ((i % 17) as f32 - 8.0) / 8.0)
        .collect();
    let counted = p.run(Request::given_noise(&h[..], 2, &z[..])).unwrap();
    let given = Request::sample(&h[..], 2, 3).with_noise(Noise::Given(z[..].into()));
    let stated = p.run(given).unwrap();
    assert_eq!((counted.n_obs, counted.n_samples), (2, 3));
    assert_eq!(counted.values, stated.values);
    assert_eq!(counted.log_prob, stated.log_prob);
    let lp = p
        .run(Request::log_prob(&h[..], 2, &counted.values[..]))
        .unwrap();
    assert_eq!(lp.n_samples, 3);
    let e = msg(p.run(Request::given_noise(&h[..], 2, &z[1..])).unwrap_err());
    assert!(
        e.contains("input `z`") && e.contains("whole number of chunks"),
        "{e}"
    );
    let e = msg(p.run(Request::log_prob(&h[..], 2, Vec::new())).unwrap_err());
    assert!(
        e.contains("input `actions`") && e.contains("got 0 values"),
        "{e}"
    );
    let mut seeded = Request::sample(&h[..], 2, 3);
    seeded.n_samples = None;
    let e = msg(p.run(seeded).unwrap_err());
    assert!(
        e.contains("input `n`") && e.contains("give the number of samples"),
        "{e}"
    );
}

/// `nina serve` runs a large request as bounded slices of rows with other clients' requests between
/// them (`Policy::run_slice`): every slicing, whole observations or part of one, gives the unsliced
/// call's values and log p bit for bit, for sampling and for log p, on a flow, the MSE head and
/// (with burn) FLOWER; a call finished early is refused.
#[test]
fn sliced_calls_give_the_whole_calls_bits() {
    use nina_runtime::policy::SlicedCall;
    let mut models = vec![
        ("lasa-mlp.safetensors", "cpu"),
        ("lasa-transformer.safetensors", "cpu"),
        ("mt10-mse.safetensors", "cpu"),
    ];
    if cfg!(feature = "burn") {
        models.push(("mt10-flower.safetensors", "burn-ndarray"));
    }
    for (name, backend) in models {
        let loaded = Loaded::open(shipped(name).to_str().unwrap(), None, 0).unwrap();
        let mut p = Policy::on(loaded, backend.parse::<BackendChoice>().unwrap()).unwrap();
        let (n_obs, n) = (3, 5);
        let (states, tasks): (Vec<f32>, Vec<usize>) = match p.rules().encoder.as_ref() {
            Some(e) => {
                let d = e.config.state_dim;
                let s = (0..n_obs * d)
                    .map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.1)
                    .collect();
                (s, (0..n_obs).map(|i| i % 3).collect())
            }
            None => panic!("{name}: the shipped models have encoders"),
        };
        let obs = || Observation::State {
            states: states.clone().into(),
            tasks: tasks.clone().into(),
        };
        let sample = p
            .prepare(
                Request::sample(Vec::new(), n_obs, n)
                    .with_obs(obs())
                    .with_noise(Noise::Seed(11))
                    .with_log_prob(p.rules().kind.has_density()),
            )
            .unwrap();
        let whole = p.execute(&sample).unwrap();
        let mut requests = vec![("sample", sample, whole.clone())];
        // Flows only: the baselines have no density.
        if p.rules().kind.has_density() {
            let lp = p
                .prepare(Request::log_prob(Vec::new(), n_obs, whole.values.clone()).with_obs(obs()))
                .unwrap();
            let want = p.execute(&lp).unwrap();
            requests.push(("log_prob", lp, want));
        }
        for (what, prepared, want) in &requests {
            for max_rows in [1, 2, 4, 5, 7, 10, 15, 100] {
                let mut call = SlicedCall::new(prepared.clone());
                let mut slices = 0;
                while !call.is_done() {
                    let rows = p.run_slice(&mut call, max_rows).unwrap();
                    assert!(
                        (1..=max_rows).contains(&rows),
                        "{name} {what}: a slice of {rows} rows"
                    );
                    slices += 1;
                }
                assert!(
                    slices >= (n_obs * n).div_ceil(max_rows),
                    "{name} {what}: {slices} slices"
                );
                let got = p.finish_sliced(call).unwrap();
                assert_eq!(
                    got.values, want.values,
                    "{name} {what} in slices of {max_rows}"
                );
                let bits = |v: &Option<Vec<f32>>| {
                    v.as_ref()
                        .map(|v| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
                };
                assert_eq!(
                    bits(&got.log_prob),
                    bits(&want.log_prob),
                    "{name} {what} log p"
                );
                assert_eq!((got.n_obs, got.n_samples), (want.n_obs, want.n_samples));
            }
        }
        let mut call = SlicedCall::new(requests[0].1.clone());
        p.run_slice(&mut call, 2).unwrap();
        let e = p.finish_sliced(call).unwrap_err().to_string();
        assert!(e.contains("after 2 of its 15 rows"), "{e}");
    }
}

/// The CPU path's scratch after calls of any shape (one observation of many samples, many of one,
/// split across threads or not, both directions) stays within `working_bytes` for the largest call,
/// and the figure is not a wild overestimate: a fresh executor's one call of that size holds at
/// least a third of it. The server reserves this figure in its memory budget.
#[test]
fn the_cpu_paths_scratch_stays_within_working_bytes() {
    use nina_runtime::exec::cpu::CpuExec;
    use nina_runtime::Executor;
    let r = 96;
    for case in ["mlp-small", "trans-small"] {
        let path = root().join(format!("tests/fixtures/nina/{case}/model.safetensors"));
        let model = NinaModel::open(&path, None).unwrap();
        let (f, v) = (model.config.flat_dim(), model.config.vlm_dim);
        for threads in [1, 2, 3, 8] {
            let mut e = CpuExec::new(&model).with_threads(threads);
            let bound = e.working_bytes(r);
            assert_eq!(
                e.held_bytes(),
                0,
                "{case}: a fresh executor holds no scratch"
            );
            e.inverse(&vec![0.1; v], 1, &vec![0.2; r * f], r).unwrap();
            let first = e.held_bytes();
            assert!(
                first <= bound && first * 3 >= bound,
                "{case}, {threads} threads: one call of {r} samples holds {first} bytes; working_bytes says {bound}"
            );
            for (obs, n) in [
                (r, 1),
                (1, 15),
                (3, 32),
                (6, 16),
                (2, 17),
                (1, r - 1),
                (4, 24),
                (2, 48),
            ] {
                assert!(obs * n <= r);
                e.inverse(&vec![0.1; obs * v], obs, &vec![0.2; obs * n * f], n)
                    .unwrap();
                e.forward(&vec![0.1; obs * v], obs, &vec![0.2; obs * n * f], n)
                    .unwrap();
                assert!(
                    e.held_bytes() <= bound,
                    "{case}, {threads} threads: after {obs} x {n} the executor holds {} bytes, past working_bytes({r}) = {bound}",
                    e.held_bytes()
                );
            }
            assert!(
                e.working_bytes(2 * r) > bound,
                "working_bytes grows with the rows"
            );
        }
    }
}
