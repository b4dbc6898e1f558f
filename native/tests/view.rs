//! `nina view` through the real binary: the headless screenshot on a wgpu adapter (lavapipe in CI) is the
//! same picture twice on the same seed and has the rollouts drawn where they must be; the rollouts it
//! writes with --json are `nina sample`'s numbers (the first call exactly, a re-plan too, on the CPU path
//! and on the fused kernels); the MetaWorld chunk plot; the window path under Xvfb when it is installed.
//! Without a wgpu adapter the tests skip, saying so, unless NINA_REQUIRE_ADAPTER=1 (tests/run.sh sets it
//! where lavapipe is installed).

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

const LASA: &str = "../models/lasa-mlp.safetensors";
const MT10: &str = "../models/mt10-mlp.safetensors";

fn model(rel: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(rel)
        .to_string_lossy()
        .into_owned()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nina-view-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn cmd() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_nina"));
    let lvp = "/usr/share/vulkan/icd.d/lvp_icd.x86_64.json";
    if std::env::var_os("VK_ICD_FILENAMES").is_none() && Path::new(lvp).exists() {
        c.env("VK_ICD_FILENAMES", lvp);
    }
    c
}

fn nina(args: &[&str]) -> (bool, String, String) {
    let out = cmd().args(args).output().expect("nina runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Runs `nina view ...`; `None` (with the reason printed) where there is no adapter to draw with.
fn view(args: &[&str]) -> Option<String> {
    let mut all = vec!["view"];
    all.extend_from_slice(args);
    let (ok, out, err) = nina(&all);
    if !ok && err.contains("no wgpu adapter to draw with") {
        assert!(
            std::env::var("NINA_REQUIRE_ADAPTER").as_deref() != Ok("1"),
            "NINA_REQUIRE_ADAPTER=1 but: {err}"
        );
        eprintln!("skipped: {}", err.trim());
        return None;
    }
    assert!(ok, "nina {all:?} failed: {err}");
    Some(out)
}

fn json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// `nina sample`'s chunks and log p for one observation.
fn sample(backend: &str, obs: &[f32], task: u64, n: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let j = tmp(&format!("sample-{backend}-{seed}-{n}.json"));
    let obs: Vec<String> = obs.iter().map(|v| v.to_string()).collect();
    let (ok, _, err) = nina(&[
        "sample",
        "--model",
        &model(if obs.len() == 2 { LASA } else { MT10 }),
        "--obs",
        &obs.join(","),
        "--task",
        &task.to_string(),
        "--n",
        &n.to_string(),
        "--seed",
        &seed.to_string(),
        "--backend",
        backend,
        "--json",
        j.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let v = json(&j);
    (floats(&v["expected"]), floats(&v["expected_log_prob"]))
}

/// Every chunk the view drew for sample `i`'s chunk `c` equals `nina sample` on its observation and seed.
fn check_chunk(v: &Value, backend: &str, i: usize, c: usize) {
    let s = &v["rollout"]["samples"][i];
    let obs = floats(&s["obs"][c]);
    let seed = s["seeds"][c].as_u64().unwrap();
    let task = v["task"].as_u64().unwrap();
    let k = v["k"].as_u64().unwrap() as usize;
    // The first chunk is one call of n = K (sample i is row i); a re-plan is a call of n = 1.
    let (n, row) = if c == 0 { (k, i) } else { (1, 0) };
    let (acts, lps) = sample(backend, &obs, task, n, seed);
    let td = acts.len() / n;
    assert_eq!(
        floats(&s["chunks"][c]),
        acts[row * td..(row + 1) * td].to_vec(),
        "{backend}: sample {i} chunk {c}"
    );
    assert_eq!(
        s["logps"][c].as_f64().unwrap() as f32,
        lps[row],
        "{backend}: log p of sample {i} chunk {c}"
    );
}

fn read_png(p: &Path) -> (u32, u32, Vec<u8>) {
    let d = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(p).unwrap()));
    let mut r = d.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

#[test]
fn screenshot_is_stable_draws_the_rollouts_and_equals_nina_sample() {
    let (a, b, j) = (tmp("a.png"), tmp("b.png"), tmp("a.json"));
    let common = [
        model(LASA),
        "--backend".into(),
        "cpu".into(),
        "--seed".into(),
        "3".into(),
        "--no-timing-text".into(),
        "--screenshot".into(),
    ];
    let args = |png: &Path, extra: &[&str]| {
        let mut v: Vec<String> = common.to_vec();
        v.push(png.to_str().unwrap().into());
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let first = args(&a, &["--frames", "2", "--json", j.to_str().unwrap()]);
    let Some(out) = view(&first.iter().map(String::as_str).collect::<Vec<_>>()) else {
        return;
    };
    assert!(out.contains("fps"), "{out}");
    let second = args(&b, &[]);
    view(&second.iter().map(String::as_str).collect::<Vec<_>>()).unwrap();
    let (pa, pb) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert!(pa == pb, "two screenshots on the same seed differ");

    let v = json(&j);
    assert_eq!(v["picture"], "lasa");
    assert_eq!(v["path"], "cpu");
    let (w, h, px) = read_png(&a);
    assert_eq!(
        [w, h],
        [
            v["size"][0].as_u64().unwrap() as u32,
            v["size"][1].as_u64().unwrap() as u32
        ]
    );
    let plot = floats(&v["plot_px"]);
    let (l, t, s) = (f64::from(plot[0]), f64::from(plot[1]), f64::from(plot[2]));
    let at = |x: i64, y: i64| {
        let o =
            ((y.clamp(0, h as i64 - 1) as u32 * w + x.clamp(0, w as i64 - 1) as u32) * 3) as usize;
        [px[o], px[o + 1], px[o + 2]]
    };
    // A sample's colour (the page's palette) near each of its states: saturated, not grey or white.
    let coloured = |p: [u8; 3]| p.iter().max().unwrap() - p.iter().min().unwrap() > 40;
    let mut total = 0;
    let mut hit = 0;
    for smp in v["rollout"]["samples"].as_array().unwrap() {
        for st in smp["states"].as_array().unwrap() {
            let (x, y) = (st[0].as_f64().unwrap(), st[1].as_f64().unwrap());
            if x.abs() > 1.0 || y.abs() > 1.0 {
                continue;
            }
            let (cx, cy) = (
                (l + (x + 1.0) / 2.0 * s) as i64,
                (t + (1.0 - y) / 2.0 * s) as i64,
            );
            total += 1;
            let near = (-2..=2).any(|dy| (-2..=2).any(|dx| coloured(at(cx + dx, cy + dy))));
            hit += usize::from(near);
        }
    }
    assert!(total > 50, "{total} states drawn");
    assert!(
        hit * 100 >= total * 98,
        "only {hit} of {total} states have a sample's colour near them"
    );
    // Far from every path (the bottom-left of the square) only background and grid.
    let (cx, cy) = ((l + 0.06 * s) as i64, (t + 0.94 * s) as i64);
    for dy in -5..=5 {
        for dx in -5..=5 {
            assert!(
                !coloured(at(cx + dx, cy + dy)),
                "colour where no rollout goes"
            );
        }
    }
    // The numbers are nina sample's: every first chunk (one call of n = K) and a re-plan of two samples.
    let k = v["k"].as_u64().unwrap() as usize;
    for i in 0..k {
        check_chunk(&v, "cpu", i, 0);
    }
    check_chunk(&v, "cpu", 0, 1);
    check_chunk(&v, "cpu", k - 1, 2);
}

#[test]
fn fused_kernels_share_the_drawing_device_and_equal_nina_sample() {
    let (p, j) = (tmp("wgsl.png"), tmp("wgsl.json"));
    let Some(_) = view(&[
        &model(LASA),
        "--backend",
        "wgpu",
        "--max-chunks",
        "3",
        "-k",
        "4",
        "--screenshot",
        p.to_str().unwrap(),
        "--json",
        j.to_str().unwrap(),
    ]) else {
        return;
    };
    let v = json(&j);
    assert_eq!(v["path"], "wgsl");
    assert_eq!(v["shared_device"], true, "{}", v["status_line"]);
    assert!(v["status_line"]
        .as_str()
        .unwrap()
        .contains("drawn on the same wgpu device"));
    check_chunk(&v, "wgpu", 1, 0);
    check_chunk(&v, "wgpu", 2, 1);
}

#[test]
fn metaworld_plots_the_chunk_and_equals_nina_sample() {
    let (p, j) = (tmp("mt10.png"), tmp("mt10.json"));
    let Some(_) = view(&[
        &model(MT10),
        "--backend",
        "cpu",
        "--task",
        "2",
        "-k",
        "3",
        "--screenshot",
        p.to_str().unwrap(),
        "--json",
        j.to_str().unwrap(),
    ]) else {
        return;
    };
    let v = json(&j);
    assert_eq!(v["picture"], "chunks");
    assert_eq!(floats(&v["rollout"]["samples"][0]["obs"][0]).len(), 39);
    for i in 0..3 {
        check_chunk(&v, "cpu", i, 0);
    }
}

fn on_path(name: &str) -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join(name))
            .find(|f| f.exists())
    })
}

/// The window path (winit + the wgpu surface) under Xvfb, when it is installed. With xdotool too, it is
/// driven as a person would: a click in the plot moves the start, `.` takes the next seed, `q` quits;
/// without, it draws 3 frames and closes. Either way its rollouts are the screenshot's for the same
/// start and seed.
#[test]
fn window_under_xvfb() {
    let Some(xvfb) = on_path("Xvfb") else {
        // .ci/run installs it: in CI a missing Xvfb is a failure, not a skip.
        assert!(
            std::env::var_os("CI").is_none(),
            "Xvfb is not installed (apt-get install xvfb; .ci/run does)"
        );
        eprintln!("skipped: Xvfb is not installed (apt-get install xvfb)");
        return;
    };
    let display = format!(":{}", 90 + std::process::id() % 400);
    let mut x = Command::new(xvfb)
        .args([
            display.as_str(),
            "-screen",
            "0",
            "1280x800x24",
            "-nolisten",
            "tcp",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("Xvfb starts");
    let sock = format!("/tmp/.X11-unix/X{}", &display[1..]);
    for _ in 0..100 {
        if Path::new(&sock).exists() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let xdotool = on_path("xdotool");
    if xdotool.is_none() {
        eprintln!("window test without input: xdotool is not installed (apt-get install xdotool)");
    }
    let j = tmp("win.json");
    let frames = if xdotool.is_some() { "900" } else { "3" };
    let mut child = cmd()
        .env("DISPLAY", &display)
        .env_remove("WAYLAND_DISPLAY")
        .args([
            "view",
            &model(LASA),
            "--backend",
            "cpu",
            "--frames",
            frames,
            "--json",
            j.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("nina runs");
    if let Some(xd) = &xdotool {
        let xdo = |args: &[&str]| {
            let o = Command::new(xd)
                .env("DISPLAY", &display)
                .args(args)
                .output()
                .expect("xdotool runs");
            String::from_utf8_lossy(&o.stdout).trim().to_string()
        };
        // The default 960x680 window: the plot's square is 600 px at (20, 20), so pixel (170, 170) is
        // the state (-0.5, 0.5).
        // Polled, not `search --sync` (which waits forever if the window never opens).
        let mut wid = String::new();
        let t0 = std::time::Instant::now();
        while wid.is_empty() && t0.elapsed().as_secs() < 30 && child.try_wait().unwrap().is_none() {
            wid = xdo(&["search", "--name", "nina view"])
                .lines()
                .next()
                .unwrap_or("")
                .to_string();
            if wid.is_empty() {
                std::thread::sleep(std::time::Duration::from_millis(100));
            }
        }
        if !wid.is_empty() {
            xdo(&["windowfocus", &wid]);
            std::thread::sleep(std::time::Duration::from_millis(200));
            xdo(&["mousemove", "170", "170", "click", "1"]);
            std::thread::sleep(std::time::Duration::from_millis(300));
            xdo(&["key", "period"]);
            std::thread::sleep(std::time::Duration::from_millis(300));
            xdo(&["key", "q"]);
        }
    }
    let t0 = std::time::Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed().as_secs() > 60 {
            let _ = child.kill();
            break child.wait().unwrap();
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    let _ = x.kill();
    let _ = x.wait();
    let mut err = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
    if !status.success() && err.contains("no wgpu adapter to draw with") {
        assert!(
            std::env::var("NINA_REQUIRE_ADAPTER").as_deref() != Ok("1"),
            "{err}"
        );
        eprintln!("skipped: {}", err.trim());
        return;
    }
    assert!(status.success(), "the window path failed: {err}");
    let v = json(&j);
    assert_eq!(v["mode"], "window");
    assert!(v["surface_format"].is_string());
    let (start, seed) = if xdotool.is_some() {
        assert_eq!(
            v["start"],
            serde_json::json!([-0.5, 0.5]),
            "the click did not move the start"
        );
        assert_eq!(v["seed"], 1, "`.` did not take the next seed");
        assert!(
            v["frames"].as_u64().unwrap() < 900,
            "`q` did not close the window"
        );
        ("-0.5,0.5", "1")
    } else {
        assert_eq!(v["frames"], 3);
        ("0.5,-0.3", "0")
    };
    let (sj, sp) = (tmp("win-shot.json"), tmp("win-shot.png"));
    view(&[
        &model(LASA),
        "--backend",
        "cpu",
        "--start",
        start,
        "--seed",
        seed,
        "--screenshot",
        sp.to_str().unwrap(),
        "--json",
        sj.to_str().unwrap(),
    ])
    .unwrap();
    let s = json(&sj);
    assert_eq!(
        v["rollout"]["samples"], s["rollout"]["samples"],
        "window and screenshot rollouts differ"
    );
}
