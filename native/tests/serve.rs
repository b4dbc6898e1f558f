//! `nina serve` through a real server process on 127.0.0.1: round trips, seeded determinism across
//! connections and against the runtime itself, every kind of bad input, and 8 concurrent clients x 200
//! requests without a lost or mixed-up reply. Every wait is bounded.

use futures_util::{SinkExt, StreamExt};
use nina_runtime::exec::cpu::CpuExec;
use nina_runtime::Executor;
use rmpv::Value;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use tokio_tungstenite::tungstenite::Message;

fn model_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures/nina/mlp-paper/model.safetensors")
}

struct Server {
    child: Child,
    url: String,
    _stdout: BufReader<std::process::ChildStdout>,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start(extra: &[&str]) -> Server {
    start_model(&model_path(), extra)
}

fn start_model(model: &std::path::Path, extra: &[&str]) -> Server {
    spawn_server(model, extra, &[]).0
}

/// `nina serve --model MODEL --backend cpu --port 0 EXTRA` with `env` set; the server and its
/// listening line.
fn spawn_server(model: &std::path::Path, extra: &[&str], env: &[(&str, &str)]) -> (Server, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_nina"))
        .args([
            "serve",
            "--model",
            model.to_str().unwrap(),
            "--backend",
            "cpu",
            "--port",
            "0",
        ])
        .args(extra)
        .envs(env.iter().copied())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("nina serve starts");
    let mut line = String::new();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    stdout.read_line(&mut line).unwrap();
    let addr = line
        .split("ws://")
        .nth(1)
        .and_then(|s| s.split('/').next())
        .expect("listening line")
        .to_string();
    let srv = Server {
        child,
        url: format!("ws://{addr}/ws"),
        _stdout: stdout,
    };
    (srv, line)
}

fn frame(pairs: Vec<(&str, Value)>) -> Message {
    let v = Value::Map(
        pairs
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    );
    let mut b = Vec::new();
    rmpv::encode::write_value(&mut b, &v).unwrap();
    Message::Binary(b.into())
}

fn get<'a>(v: &'a Value, k: &str) -> &'a Value {
    match v {
        Value::Map(m) => m
            .iter()
            .find(|(kk, _)| kk.as_str() == Some(k))
            .map(|(_, v)| v)
            .unwrap_or(&Value::Nil),
        _ => &Value::Nil,
    }
}

/// A reply's floats: protocol 2's little-endian f32 `bin`, or protocol 1's msgpack array.
fn floats(v: &Value) -> Vec<f32> {
    match v {
        Value::Binary(b) => b
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        _ => v
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect(),
    }
}

fn h_for(i: u64) -> Vec<f32> {
    (0..1024)
        .map(|j| (((j as u64 * 31 + i * 17) % 97) as f32 / 48.5) - 1.0)
        .collect()
}

fn h_value(h: &[f32]) -> Value {
    Value::Binary(h.iter().flat_map(|v| v.to_le_bytes()).collect())
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn connect(url: &str) -> Ws {
    tokio_tungstenite::connect_async(url)
        .await
        .expect("connects")
        .0
}

async fn call(ws: &mut Ws, m: Message) -> Value {
    ws.send(m).await.unwrap();
    loop {
        match tokio::time::timeout(Duration::from_secs(30), ws.next())
            .await
            .expect("reply in time")
        {
            Some(Ok(Message::Binary(b))) => return rmpv::decode::read_value(&mut &b[..]).unwrap(),
            Some(Ok(_)) => continue,
            other => panic!("connection ended: {other:?}"),
        }
    }
}

fn infer(id: u64, h: &[f32], seed: Option<u64>) -> Message {
    let mut p = vec![
        ("type", Value::from("infer")),
        ("id", Value::from(id)),
        ("h", h_value(h)),
        ("return_log_prob", Value::Boolean(true)),
    ];
    if let Some(s) = seed {
        p.push(("seed", Value::from(s)));
    }
    frame(p)
}

/// What the runtime itself returns for a seeded request (the server must be bit-identical).
fn local(seed: u64, h: &[f32]) -> Vec<f32> {
    local_n(seed, h, 1)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn round_trip_metadata_and_seeded_determinism() {
    let srv = start(&[]);
    let mut ws = connect(&srv.url).await;
    let md = call(
        &mut ws,
        frame(vec![
            ("type", Value::from("metadata")),
            ("id", Value::from("m1")),
        ]),
    )
    .await;
    assert_eq!(get(&md, "id").as_str(), Some("m1"));
    assert_eq!(get(get(&md, "config"), "n_layers").as_u64(), Some(28));
    assert!(get(&md, "backend").as_str().unwrap().starts_with("cpu"));
    let h = h_for(1);
    let r = call(&mut ws, infer(7, &h, Some(42))).await;
    assert_eq!(get(&r, "id").as_u64(), Some(7));
    assert_eq!(get(&r, "shape").as_array().unwrap().len(), 4);
    assert_eq!(
        floats(get(&r, "actions")),
        local(42, &h),
        "server and runtime differ for the same seed"
    );
    assert!(get(get(&r, "timing_ms"), "server").as_f64().unwrap() > 0.0);
    assert_eq!(floats(get(&r, "log_prob")).len(), 1);
    // reset(seed) then unseeded requests: the same chunks on a new connection.
    let mut seqs = Vec::new();
    for _ in 0..2 {
        let mut c = connect(&srv.url).await;
        let ok = call(
            &mut c,
            frame(vec![
                ("type", Value::from("reset")),
                ("seed", Value::from(5u64)),
            ]),
        )
        .await;
        assert_eq!(get(&ok, "ok").as_bool(), Some(true));
        let mut seq = Vec::new();
        for i in 0..3 {
            seq.push(floats(get(
                &call(&mut c, infer(i, &h, None)).await,
                "actions",
            )));
        }
        seqs.push(seq);
    }
    assert_eq!(seqs[0], seqs[1]);
    assert_ne!(seqs[0][0], seqs[0][1], "the stream advances");
    // log_prob of the returned (unclamped) chunk equals the one reported with the sample.
    let r = call(
        &mut ws,
        frame(vec![
            ("type", Value::from("infer")),
            ("h", h_value(&h)),
            ("seed", Value::from(9u64)),
            ("clamp", Value::Boolean(false)),
            ("return_log_prob", Value::Boolean(true)),
        ]),
    )
    .await;
    let x = floats(get(&r, "actions"));
    let lp = call(
        &mut ws,
        frame(vec![
            ("type", Value::from("log_prob")),
            ("h", h_value(&h)),
            (
                "actions",
                Value::Array(x.iter().map(|&v| Value::F32(v)).collect()),
            ),
        ]),
    )
    .await;
    let (a, b) = (
        floats(get(&r, "log_prob"))[0],
        floats(get(&lp, "log_prob"))[0],
    );
    assert!((a - b).abs() < 1e-3 * a.abs().max(1.0), "{a} vs {b}");
    let health = reqwest_free_get(&srv.url.replace("ws://", "").replace("/ws", "")).await;
    assert!(health.contains("\"status\":\"ok\""), "{health}");
}

/// GET /health over a raw TCP socket (no HTTP client dependency).
async fn reqwest_free_get(addr: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(
        format!("GET /health HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes(),
    )
    .await
    .unwrap();
    let mut out = String::new();
    tokio::time::timeout(Duration::from_secs(10), s.read_to_string(&mut out))
        .await
        .unwrap()
        .unwrap();
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_error_replies_and_never_takes_the_server_down() {
    let srv = start(&["--max-frame-bytes", "65536"]);
    let mut ws = connect(&srv.url).await;
    let h = h_for(2);
    let cases: Vec<(Message, &str)> = vec![
        (
            Message::Binary(vec![0x85, 0xa4, 0x74].into()),
            "malformed msgpack",
        ),
        (
            Message::Binary(vec![0x93, 0x01, 0x02, 0x03].into()),
            "must be a msgpack map",
        ),
        (Message::Text("{\"type\":\"infer\"}".into()), "text frames"),
        (
            frame(vec![("type", Value::from("fly"))]),
            "unknown request type",
        ),
        (
            frame(vec![("type", Value::from("infer"))]),
            "missing field `h`",
        ),
        (
            frame(vec![
                ("type", Value::from("infer")),
                ("h", h_value(&h[..100])),
            ]),
            "expected 1 x 1024",
        ),
        (
            frame(vec![
                ("type", Value::from("infer")),
                ("h", Value::from("no")),
            ]),
            "field `h`",
        ),
        (
            frame(vec![
                ("type", Value::from("infer")),
                ("h", h_value(&[f32::NAN; 1024])),
            ]),
            "non-finite",
        ),
        (
            frame(vec![
                ("type", Value::from("infer")),
                ("h", h_value(&h)),
                ("num_samples", Value::from(0u64)),
            ]),
            "num_samples",
        ),
        (
            frame(vec![
                ("type", Value::from("infer")),
                ("h", h_value(&h)),
                ("noise", h_value(&[0.0; 3])),
            ]),
            "input `noise`",
        ),
        (
            frame(vec![
                ("type", Value::from("infer")),
                ("obs", h_value(&[0.0; 2])),
            ]),
            "no observation encoder",
        ),
        (
            frame(vec![("type", Value::from("log_prob")), ("h", h_value(&h))]),
            "missing field `actions`",
        ),
    ];
    for (m, want) in cases {
        let r = call(&mut ws, m).await;
        assert_eq!(get(&r, "type").as_str(), Some("error"), "{want}: {r}");
        assert!(
            get(&r, "error").as_str().unwrap().contains(want),
            "{want}: {r}"
        );
    }
    // Still serving on the same connection.
    let r = call(&mut ws, infer(1, &h, Some(1))).await;
    assert_eq!(get(&r, "type").as_str(), Some("infer"));
    // A client that sends and disconnects at once.
    {
        let mut gone = connect(&srv.url).await;
        gone.send(infer(2, &h, Some(2))).await.unwrap();
    }
    // An oversized frame closes that connection (1009) and no other.
    let mut big = connect(&srv.url).await;
    let _ = big.send(Message::Binary(vec![0u8; 100_000].into())).await;
    let closed = tokio::time::timeout(Duration::from_secs(10), async {
        loop {
            match big.next().await {
                Some(Ok(Message::Close(Some(f)))) => return Some(u16::from(f.code)),
                Some(Ok(_)) => continue,
                _ => return None,
            }
        }
    })
    .await
    .expect("closed in time");
    assert!(closed.is_none() || closed == Some(1009), "{closed:?}");
    let r = call(&mut ws, infer(3, &h, Some(3))).await;
    assert_eq!(floats(get(&r, "actions")), local(3, &h));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eight_clients_two_hundred_requests_each_nothing_lost_or_mixed() {
    let srv = start(&["--batch-window-us", "200"]);
    let url = srv.url.clone();
    let expected: Vec<Vec<f32>> = (0..8u64).map(|c| local(c * 1000, &h_for(c))).collect();
    let mut tasks = Vec::new();
    for c in 0..8u64 {
        let url = url.clone();
        let want = expected[c as usize].clone();
        tasks.push(tokio::spawn(async move {
            let mut ws = connect(&url).await;
            let h = h_for(c);
            let mut batched = 0u64;
            for i in 0..200u64 {
                let id = c * 10_000 + i;
                // Every request of client c uses seed c*1000, so each reply must equal `want`.
                let r = call(&mut ws, infer(id, &h, Some(c * 1000))).await;
                assert_eq!(
                    get(&r, "id").as_u64(),
                    Some(id),
                    "reply out of order or mixed up"
                );
                assert_eq!(
                    floats(get(&r, "actions")),
                    want,
                    "client {c} request {i}: wrong chunk"
                );
                batched = batched.max(get(&r, "batched_with").as_u64().unwrap());
            }
            batched
        }));
    }
    let mut max_batch = 0;
    for t in tasks {
        max_batch = max_batch.max(
            tokio::time::timeout(Duration::from_secs(300), t)
                .await
                .expect("clients finish")
                .unwrap(),
        );
    }
    println!("largest batch served: {max_batch} requests");
    assert!(max_batch >= 2, "concurrent requests were never batched");
}

/// A trained baseline (the shipped MetaWorld MSE head, `nina.kind` = mse) is served like a NinA model:
/// metadata says its kind, `obs` requests go through its encoder, the chunks equal the runtime's own
/// executor on the same file, and likelihood requests get an error reply naming the reason. (The
/// baseline executors are in the build with burn, which CI's test step has.)
#[cfg(feature = "burn")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serves_a_trained_baseline_and_refuses_likelihoods() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/mt10-mse.safetensors");
    let b = nina_runtime::baseline::BaselineFile::open(&path)
        .unwrap()
        .expect("a baseline file");
    let srv = start_model(&path, &[]);
    let mut ws = connect(&srv.url).await;
    let meta = call(
        &mut ws,
        frame(vec![
            ("type", Value::from("metadata")),
            ("id", Value::from(1)),
        ]),
    )
    .await;
    let model = get(&meta, "model");
    assert_eq!(get(model, "kind").as_str(), Some("mse"), "{meta}");
    assert_eq!(get(get(&meta, "encoder"), "state_dim").as_u64(), Some(39));
    let cfg = get(&meta, "config");
    assert_eq!(get(cfg, "act_window_size").as_u64(), Some(10));
    assert_eq!(get(cfg, "action_dim").as_u64(), Some(4));

    let obs: Vec<f32> = (0..39).map(|i| (i as f32 * 0.37).sin() * 0.5).collect();
    let obs_v = Value::Array(obs.iter().map(|&v| Value::F32(v)).collect());
    let reply = call(
        &mut ws,
        frame(vec![
            ("type", Value::from("infer")),
            ("id", Value::from(2)),
            ("obs", obs_v.clone()),
            ("task", Value::from(3)),
        ]),
    )
    .await;
    assert_eq!(get(&reply, "type").as_str(), Some("infer"), "{reply}");
    let got = floats(get(&reply, "actions"));
    let h = b.encoder.as_ref().unwrap().encode(&obs, &[3]).unwrap();
    let want = b
        .executor("cpu", None)
        .unwrap()
        .inverse(&h, 1, &vec![0.0; 40], 1)
        .unwrap()
        .actions;
    assert_eq!(got.len(), 40);
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w.clamp(-1.0, 1.0)).abs() < 1e-6, "{g} vs {w}");
    }

    let reply = call(
        &mut ws,
        frame(vec![
            ("type", Value::from("infer")),
            ("id", Value::from(3)),
            ("obs", obs_v.clone()),
            ("task", Value::from(3)),
            ("return_log_prob", Value::Boolean(true)),
        ]),
    )
    .await;
    assert_eq!(get(&reply, "type").as_str(), Some("error"), "{reply}");
    let msg = get(&reply, "error")
        .as_str()
        .unwrap_or_default()
        .to_string();
    assert!(msg.contains("no exact log-likelihood"), "{reply}");

    let actions = Value::Binary(want.iter().flat_map(|v| v.to_le_bytes()).collect());
    let reply = call(
        &mut ws,
        frame(vec![
            ("type", Value::from("log_prob")),
            ("id", Value::from(4)),
            ("obs", obs_v),
            ("task", Value::from(3)),
            ("actions", actions),
        ]),
    )
    .await;
    assert_eq!(get(&reply, "type").as_str(), Some("error"), "{reply}");
    let msg = get(&reply, "error")
        .as_str()
        .unwrap_or_default()
        .to_string();
    assert!(msg.contains("no exact log-likelihood"), "{reply}");
}

/// The requests that stalled or aborted the server, each now an error reply in well under a second,
/// with the server still answering: a 30-byte frame asking for 4096 x 4096 chunks, a result bigger
/// than the reply limit, explicit noise that overflows the flow.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn requests_for_absurd_work_are_refused_fast() {
    let mt10 = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/mt10-mlp.safetensors");
    let srv = start_model(&mt10, &["--max-rows", "100000000"]);
    let mut ws = connect(&srv.url).await;
    let tiny = frame(vec![
        ("type", Value::from("infer")),
        ("h", Value::Array(vec![Value::F32(0.5)])),
        ("batch", Value::from(4096u64)),
        ("num_samples", Value::from(4096u64)),
    ]);
    if let Message::Binary(b) = &tiny {
        assert!(b.len() <= 64, "the hostile frame is {} bytes", b.len());
    }
    let t0 = std::time::Instant::now();
    let r = call(&mut ws, tiny).await;
    let e = get(&r, "error").as_str().unwrap_or_default().to_string();
    assert!(
        e.contains("input `h`") || e.contains("max result bytes"),
        "{r}"
    );
    let obs: Vec<f32> = (0..512 * 39)
        .map(|i| ((i % 13) as f32 - 6.0) / 10.0)
        .collect();
    let big = frame(vec![
        ("type", Value::from("infer")),
        ("obs", h_value(&obs)),
        ("batch", Value::from(512u64)),
        ("num_samples", Value::from(4096u64)),
    ]);
    let r = call(&mut ws, big).await;
    let e = get(&r, "error").as_str().unwrap_or_default().to_string();
    assert!(
        e.contains("max result bytes") && e.contains("--max-result-bytes"),
        "{r}"
    );
    let noise = vec![3e38f32; 40];
    let r = call(
        &mut ws,
        frame(vec![
            ("type", Value::from("infer")),
            ("obs", h_value(&obs[..39])),
            ("task", Value::from(2u64)),
            ("noise", h_value(&noise)),
        ]),
    )
    .await;
    let e = get(&r, "error").as_str().unwrap_or_default().to_string();
    assert!(e.contains("non-finite") && e.contains("noise"), "{r}");
    assert!(
        t0.elapsed() < Duration::from_secs(3),
        "the refusals took {:?}",
        t0.elapsed()
    );
    // Still serving, on this connection and a new one.
    let ok = frame(vec![
        ("type", Value::from("infer")),
        ("obs", h_value(&obs[..39])),
        ("task", Value::from(2u64)),
        ("seed", Value::from(5u64)),
    ]);
    let r = call(&mut ws, ok.clone()).await;
    assert_eq!(get(&r, "type").as_str(), Some("infer"), "{r}");
    let mut ws2 = connect(&srv.url).await;
    let r2 = call(&mut ws2, ok).await;
    assert_eq!(floats(get(&r, "actions")), floats(get(&r2, "actions")));
}

/// An HTTP request by hand (the WebSocket handshake, or /health) with the given extra headers;
/// returns the status line and the body.
async fn http_get(url: &str, path: &str, headers: &[(&str, &str)]) -> (u16, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let addr = url
        .trim_start_matches("ws://")
        .split('/')
        .next()
        .unwrap()
        .to_string();
    let mut s = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let mut req = format!("GET {path} HTTP/1.1\r\n");
    if !headers.iter().any(|(k, _)| k.eq_ignore_ascii_case("host")) {
        req += &format!("Host: {addr}\r\n");
    }
    for (k, v) in headers {
        req += &format!("{k}: {v}\r\n");
    }
    req += "\r\n";
    s.write_all(req.as_bytes()).await.unwrap();
    let mut buf = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(10), s.read_to_end(&mut buf)).await;
    let text = String::from_utf8_lossy(&buf).into_owned();
    let code = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = text.split("\r\n\r\n").nth(1).unwrap_or("").to_string();
    (code, body)
}

const WS_HEADERS: [(&str, &str); 4] = [
    ("Upgrade", "websocket"),
    ("Connection", "Upgrade"),
    ("Sec-WebSocket-Version", "13"),
    ("Sec-WebSocket-Key", "dGhlIHNhbXBsZSBub25jZQ=="),
];

fn ws_headers<'a>(more: &[(&'a str, &'a str)]) -> Vec<(&'a str, &'a str)> {
    WS_HEADERS
        .iter()
        .copied()
        .chain(more.iter().copied())
        .collect()
}

/// A page on another origin cannot drive the server (browsers apply no same-origin rule to
/// WebSockets); an allowed origin can. With a token, a request without it (or with a wrong one) is
/// refused, and the Bearer header or `?token=` lets it in.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn origins_and_tokens_are_checked_in_the_handshake() {
    let srv = start(&["--allow-origin", "http://localhost:8780"]);
    let (code, body) = http_get(
        &srv.url,
        "/ws",
        &ws_headers(&[("Origin", "http://evil.example")]),
    )
    .await;
    assert_eq!(code, 403, "{body}");
    assert!(
        body.contains("origin `http://evil.example` is not allowed"),
        "{body}"
    );
    let (code, _) = http_get(
        &srv.url,
        "/ws",
        &ws_headers(&[("Origin", "http://localhost:8780")]),
    )
    .await;
    assert_eq!(code, 101);
    let (code, _) = http_get(&srv.url, "/ws", &ws_headers(&[])).await;
    assert_eq!(
        code, 101,
        "a client without an Origin (a robot, Python) is not affected"
    );
    let (code, _) = http_get(&srv.url, "/health", &[("Origin", "http://evil.example")]).await;
    assert_eq!(code, 403);
    drop(srv);

    let (srv, _) = spawn_server(&model_path(), &[], &[("NINA_TOKEN", "s3cret-token")]);
    let (code, body) = http_get(&srv.url, "/ws", &ws_headers(&[])).await;
    assert_eq!(code, 401, "{body}");
    assert!(body.contains("needs a token"), "{body}");
    let (code, body) = http_get(
        &srv.url,
        "/ws",
        &ws_headers(&[("Authorization", "Bearer nope")]),
    )
    .await;
    assert_eq!(code, 401, "{body}");
    assert!(body.contains("wrong token"), "{body}");
    let (code, _) = http_get(
        &srv.url,
        "/ws",
        &ws_headers(&[("Authorization", "Bearer s3cret-token")]),
    )
    .await;
    assert_eq!(code, 101);
    let (code, _) = http_get(&srv.url, "/ws?token=s3cret-token", &ws_headers(&[])).await;
    assert_eq!(code, 101);
    let (code, _) = http_get(&srv.url, "/health", &[]).await;
    assert_eq!(code, 401);
    let (code, body) = http_get(
        &srv.url,
        "/health",
        &[("Authorization", "Bearer s3cret-token")],
    )
    .await;
    assert_eq!(code, 200, "{body}");
    // The token is not on the command line (process lists), and a real client gets through.
    let cmdline =
        std::fs::read_to_string(format!("/proc/{}/cmdline", srv.child.id())).unwrap_or_default();
    assert!(!cmdline.contains("s3cret"), "{cmdline}");
    let req = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
        srv.url.as_str(),
    )
    .map(|mut r| {
        r.headers_mut()
            .insert("authorization", "Bearer s3cret-token".parse().unwrap());
        r
    })
    .unwrap();
    let mut ws = tokio_tungstenite::connect_async(req).await.unwrap().0;
    let r = call(&mut ws, infer(1, &h_for(1), Some(3))).await;
    assert_eq!(get(&r, "type").as_str(), Some("infer"), "{r}");
}

/// Idle sockets past the connection limit are turned away (a 503 naming the limit) while /health
/// still answers; a socket that never sends its handshake is dropped after the handshake timeout; an
/// idle WebSocket is closed after the idle timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_peers_cannot_hold_the_server() {
    use tokio::io::AsyncReadExt;
    let srv = start(&[
        "--max-connections",
        "4",
        "--handshake-timeout",
        "1",
        "--idle-timeout",
        "1",
    ]);
    let addr = srv
        .url
        .trim_start_matches("ws://")
        .split('/')
        .next()
        .unwrap()
        .to_string();
    let mut idle = Vec::new();
    for _ in 0..4 {
        idle.push(tokio::net::TcpStream::connect(&addr).await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (code, body) = http_get(&srv.url, "/ws", &ws_headers(&[])).await;
    assert_eq!(code, 503, "{body}");
    assert!(
        body.contains("limit of 4") && body.contains("--max-connections"),
        "{body}"
    );
    let (code, body) = http_get(&srv.url, "/health", &[]).await;
    assert_eq!(code, 200, "/health answers past the limit: {body}");
    let h: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(h["connections"]["open"], 4, "{h}");
    assert!(h["connections"]["refused"].as_u64().unwrap() >= 2, "{h}");
    // The idle sockets are closed by the server after the handshake timeout.
    let t0 = std::time::Instant::now();
    for s in &mut idle {
        let mut b = [0u8; 16];
        let n = tokio::time::timeout(Duration::from_secs(5), s.read(&mut b)).await;
        assert!(
            matches!(n, Ok(Ok(0)) | Ok(Err(_))),
            "the idle socket was not closed: {n:?}"
        );
    }
    assert!(t0.elapsed() < Duration::from_secs(4), "{:?}", t0.elapsed());
    // Slots are free again; an idle WebSocket is closed with 1000 after the idle timeout.
    let mut ws = connect(&srv.url).await;
    let r = call(&mut ws, infer(1, &h_for(1), Some(3))).await;
    assert_eq!(get(&r, "type").as_str(), Some("infer"), "{r}");
    let end = tokio::time::timeout(Duration::from_secs(5), ws.next())
        .await
        .expect("closed in time");
    match end {
        Some(Ok(Message::Close(Some(f)))) => {
            assert_eq!(u16::from(f.code), 1000);
            assert!(f.reason.contains("idle"), "{}", f.reason);
        }
        other => panic!("expected an idle close, got {other:?}"),
    }
}

/// Many connections each holding a half-sent frame cannot add up past the pending-bytes budget: the
/// connection that would is closed with 1013, and the server keeps answering.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn half_sent_frames_share_one_budget() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let srv = start(&[
        "--max-frame-bytes",
        "1048576",
        "--max-pending-bytes",
        "2097152",
    ]);
    let addr = srv
        .url
        .trim_start_matches("ws://")
        .split('/')
        .next()
        .unwrap()
        .to_string();
    let mut socks = Vec::new();
    let mut closed_with = Vec::new();
    for i in 0..6 {
        let mut s = tokio::net::TcpStream::connect(&addr).await.unwrap();
        let hs = format!(
            "GET /ws HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n"
        );
        s.write_all(hs.as_bytes()).await.unwrap();
        let mut buf = [0u8; 1024];
        let n = s.read(&mut buf).await.unwrap();
        assert!(String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 101"));
        // A masked binary frame announcing 1 MiB - 16 bytes, of which all but 16 are sent.
        let len: u64 = (1 << 20) - 16;
        let mut hdr = vec![0x82u8, 0x80 | 127];
        hdr.extend_from_slice(&len.to_be_bytes());
        hdr.extend_from_slice(&[1, 2, 3, 4]);
        s.write_all(&hdr).await.unwrap();
        let body = vec![0x5au8; len as usize - 16];
        let _ = s.write_all(&body).await;
        tokio::time::sleep(Duration::from_millis(100)).await;
        // Did the server close this one?
        let mut b = [0u8; 256];
        if let Ok(Ok(n)) = tokio::time::timeout(Duration::from_millis(300), s.read(&mut b)).await {
            if n >= 4 && b[0] == 0x88 {
                closed_with.push((i, u16::from_be_bytes([b[2], b[3]])));
            }
        }
        socks.push(s);
    }
    assert!(
        !closed_with.is_empty(),
        "no connection was stopped by the budget"
    );
    assert!(
        closed_with.iter().all(|(_, c)| *c == 1013),
        "{closed_with:?}"
    );
    let (code, body) = http_get(&srv.url, "/health", &[]).await;
    assert_eq!(code, 200, "{body}");
    let h: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert!(
        h["connections"]["pending_frame_bytes"].as_u64().unwrap() <= 2 * 1048576,
        "{h}"
    );
    let mut ws = connect(&srv.url).await;
    let r = call(&mut ws, infer(1, &h_for(1), Some(3))).await;
    assert_eq!(get(&r, "type").as_str(), Some("infer"), "{r}");
}

/// A protocol violation (an unmasked client frame) closes with 1002; an oversized frame with 1009.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn protocol_violations_close_with_1002() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let srv = start(&["--max-frame-bytes", "65536"]);
    let addr = srv
        .url
        .trim_start_matches("ws://")
        .split('/')
        .next()
        .unwrap()
        .to_string();
    let mut s = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let hs = format!(
        "GET /ws HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n"
    );
    s.write_all(hs.as_bytes()).await.unwrap();
    let mut buf = [0u8; 1024];
    let _ = s.read(&mut buf).await.unwrap();
    s.write_all(&[0x82, 0x03, 1, 2, 3]).await.unwrap(); // unmasked: forbidden from a client
    let mut b = [0u8; 256];
    let n = tokio::time::timeout(Duration::from_secs(5), s.read(&mut b))
        .await
        .unwrap()
        .unwrap();
    assert!(n >= 4 && b[0] == 0x88, "{:?}", &b[..n]);
    assert_eq!(u16::from_be_bytes([b[2], b[3]]), 1002);
    let mut ws = connect(&srv.url).await;
    ws.send(Message::Binary(vec![0u8; 70000].into()))
        .await
        .unwrap();
    match tokio::time::timeout(Duration::from_secs(5), ws.next())
        .await
        .unwrap()
    {
        Some(Ok(Message::Close(Some(f)))) => assert_eq!(u16::from(f.code), 1009),
        other => panic!("expected 1009, got {other:?}"),
    }
}

/// A request that runs past the compute limit gets an error reply, `/health` answers 503 while the
/// call runs on, and 200 again once it is done.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_watchdog_answers_and_health_turns_503() {
    // A per-chunk cost far below the real one makes the prediction wrong, so the call really runs
    // past the limit (without it the request is refused up front: the next test).
    let srv = start(&[
        "--max-compute-ms",
        "50",
        "--max-result-bytes",
        "100000000",
        "--row-cost-us",
        "0.000001",
    ]);
    let mut ws = connect(&srv.url).await;
    let h: Vec<f32> = (0..64).flat_map(|i| h_for(i)).collect();
    let slow = frame(vec![
        ("type", Value::from("infer")),
        ("h", h_value(&h)),
        ("batch", Value::from(64u64)),
        ("num_samples", Value::from(256u64)),
        ("seed", Value::from(1u64)),
    ]);
    ws.send(slow).await.unwrap();
    // The noise is drawn, then the call starts; /health keeps answering and turns 503 once the
    // call has run past the limit.
    let t0 = std::time::Instant::now();
    let (code, body) = loop {
        let (code, body) = http_get(&srv.url, "/health", &[]).await;
        assert!(code == 200 || code == 503, "{code}: {body}");
        if code == 503 || t0.elapsed() > Duration::from_secs(60) {
            break (code, body);
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(code, 503, "{body}");
    let hv: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(hv["status"], "stuck", "{hv}");
    assert!(
        hv["model_thread"]["busy_for_s"].as_f64().unwrap() > 0.05,
        "{hv}"
    );
    let r = match tokio::time::timeout(Duration::from_secs(60), ws.next())
        .await
        .unwrap()
    {
        Some(Ok(Message::Binary(b))) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
        other => panic!("{other:?}"),
    };
    let e = get(&r, "error").as_str().unwrap_or_default().to_string();
    assert!(
        e.contains("compute limit of 50 ms") && e.contains("--max-compute-ms"),
        "{r}"
    );
    // While it is stuck, new work is refused at once.
    let r = call(&mut ws, infer(2, &h_for(2), Some(3))).await;
    let e = get(&r, "error").as_str().unwrap_or_default().to_string();
    assert!(
        e.contains("busy") || get(&r, "type").as_str() == Some("infer"),
        "{r}"
    );
    // Once the long call ends, health is back and requests are served.
    let t0 = std::time::Instant::now();
    loop {
        let (code, _) = http_get(&srv.url, "/health", &[]).await;
        if code == 200 {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "never recovered");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let r = call(&mut ws, infer(3, &h_for(3), Some(3))).await;
    assert_eq!(get(&r, "type").as_str(), Some("infer"), "{r}");
}

/// Replies carry floats as f32 `bin` by default (4 bytes a value, with the shape); `protocol: 1`
/// gives the old msgpack arrays; both hold the same values. Pipelined requests come back in order.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn compact_replies_and_pipelined_requests() {
    let srv = start(&[]);
    let mut ws = connect(&srv.url).await;
    let one = |proto: Option<u64>| {
        let mut p = vec![
            ("type", Value::from("infer")),
            ("h", h_value(&h_for(4))),
            ("num_samples", Value::from(8u64)),
            ("seed", Value::from(9u64)),
            ("return_log_prob", Value::Boolean(true)),
        ];
        if let Some(v) = proto {
            p.push(("protocol", Value::from(v)));
        }
        frame(p)
    };
    let bin = call(&mut ws, one(None)).await;
    let arr = call(&mut ws, one(Some(1))).await;
    assert!(
        matches!(get(&bin, "actions"), Value::Binary(b) if b.len() == 8 * 70 * 4),
        "{bin}"
    );
    assert!(get(&arr, "actions").is_array());
    assert_eq!(floats(get(&bin, "actions")), floats(get(&arr, "actions")));
    assert_eq!(floats(get(&bin, "log_prob")), floats(get(&arr, "log_prob")));
    let r = call(&mut ws, one(Some(7))).await;
    assert!(
        get(&r, "error")
            .as_str()
            .unwrap()
            .contains("field `protocol`"),
        "{r}"
    );
    // 20 requests sent before reading any reply: 20 replies, in order.
    for i in 0..20u64 {
        ws.send(infer(100 + i, &h_for(i), Some(i))).await.unwrap();
    }
    for i in 0..20u64 {
        let r = match tokio::time::timeout(Duration::from_secs(30), ws.next())
            .await
            .unwrap()
        {
            Some(Ok(Message::Binary(b))) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
            other => panic!("{other:?}"),
        };
        assert_eq!(get(&r, "id").as_u64(), Some(100 + i), "{r}");
    }
}

/// The address of a server's --health-addr listener, from its listening line.
fn start_with_health(extra: &[&str]) -> (Server, String) {
    let mut args = vec!["--health-addr", "127.0.0.1:0"];
    args.extend_from_slice(extra);
    let (srv, line) = spawn_server(&model_path(), &args, &[]);
    let health = line
        .split(", and http://")
        .nth(1)
        .and_then(|s| s.split('/').next())
        .unwrap_or_else(|| panic!("no health address in {line}"))
        .to_string();
    (srv, health)
}

async fn health_json(url: &str) -> serde_json::Value {
    let (code, body) = http_get(url, "/health", &[]).await;
    assert!(code == 200 || code == 503, "{code}: {body}");
    serde_json::from_str(&body).unwrap()
}

async fn next_reply(ws: &mut Ws) -> Value {
    loop {
        match tokio::time::timeout(Duration::from_secs(60), ws.next())
            .await
            .expect("reply in time")
        {
            Some(Ok(Message::Binary(b))) => return rmpv::decode::read_value(&mut &b[..]).unwrap(),
            Some(Ok(_)) => continue,
            other => panic!("connection ended: {other:?}"),
        }
    }
}

/// A request predicted (from the per-chunk time the server measured at start) to run past
/// --max-compute-ms is refused up front naming its predicted time; the model thread never starts it,
/// so /health stays 200 and the next request is served at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn work_predicted_past_the_compute_limit_is_refused_up_front() {
    let srv = start(&["--max-compute-ms", "50", "--max-result-bytes", "100000000"]);
    let mut ws = connect(&srv.url).await;
    let h: Vec<f32> = (0..64).flat_map(h_for).collect();
    let slow = frame(vec![
        ("type", Value::from("infer")),
        ("h", h_value(&h)),
        ("batch", Value::from(64u64)),
        ("num_samples", Value::from(256u64)),
    ]);
    let t0 = std::time::Instant::now();
    let r = call(&mut ws, slow).await;
    let e = get(&r, "error").as_str().unwrap_or_default().to_string();
    assert!(
        e.contains("16384 chunks")
            && e.contains("predicted to take")
            && e.contains("compute limit of 50 ms"),
        "{r}"
    );
    assert!(t0.elapsed() < Duration::from_secs(2), "{:?}", t0.elapsed());
    let hv = health_json(&srv.url).await;
    assert_eq!(hv["status"], "ok", "{hv}");
    assert_eq!(hv["model_thread"]["calls"], 0, "{hv}");
    let r = call(&mut ws, infer(2, &h_for(2), Some(3))).await;
    assert_eq!(floats(get(&r, "actions")), local(3, &h_for(2)), "{r}");
}

/// One neighbour pipelining requests at the size limits, past its share of the memory budget,
/// gets error replies naming the budget; a well-behaved client on another connection meanwhile gets
/// every seeded reply right, and what the neighbour held is given back when it leaves.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_neighbour_at_the_size_limits_cannot_fail_another_client() {
    // The cost per chunk is pinned so that the requests are judged by memory alone on a loaded
    // machine too.
    let srv = start(&[
        "--max-memory-bytes",
        "33554432",
        "--max-in-flight",
        "8",
        "--row-cost-us",
        "1",
    ]);
    let mut bad = connect(&srv.url).await;
    let big = |i: u64| {
        frame(vec![
            ("type", Value::from("infer")),
            ("id", Value::from(i)),
            (
                "h",
                h_value(&(0..4).flat_map(|j| h_for(i + j)).collect::<Vec<_>>()),
            ),
            ("batch", Value::from(4u64)),
            ("num_samples", Value::from(3500u64)),
        ])
    };
    for i in 0..8 {
        bad.send(big(i)).await.unwrap();
    }
    let mut good = connect(&srv.url).await;
    for i in 0..20u64 {
        let r = call(&mut good, infer(i, &h_for(i), Some(i))).await;
        assert_eq!(floats(get(&r, "actions")), local(i, &h_for(i)), "{r}");
    }
    let mut refused = 0;
    for _ in 0..8 {
        let r = next_reply(&mut bad).await;
        if let Some(e) = get(&r, "error").as_str() {
            assert!(e.contains("--max-memory-bytes"), "{r}");
            refused += 1;
        }
    }
    assert!(refused >= 1, "no request was refused for the budget");
    drop(bad);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let hv = health_json(&srv.url).await;
    assert!(
        hv["memory"]["refused_requests"].as_u64().unwrap() >= 1,
        "{hv}"
    );
    // All given back but the executor's working memory, held from the start.
    let m = &hv["memory"];
    assert!(
        m["held_bytes"].as_u64().unwrap() - m["working_bytes"].as_u64().unwrap() < 1 << 20,
        "{hv}"
    );
}

/// The executor's working memory for the largest call is in the memory budget from the start
/// (held before any request), calls are planned within it, and without slices a request too
/// large for one call's share of the budget is refused naming the flags, before any work.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_executors_working_memory_is_held_in_the_budget() {
    let srv = start(&[
        "--slice-ms",
        "0",
        "--max-memory-bytes",
        "16777216",
        "--row-cost-us",
        "1",
    ]);
    let hv = health_json(&srv.url).await;
    let (m, t) = (&hv["memory"], &hv["model_thread"]);
    let working = m["working_bytes"].as_u64().unwrap();
    let call_rows = t["max_call_rows"].as_u64().unwrap();
    assert!(working > 0 && working <= 16777216 / 4, "{hv}");
    // Held from the start (beside the bytes of the /health request being read).
    let held = |hv: &serde_json::Value| hv["memory"]["held_bytes"].as_u64().unwrap();
    assert!(held(&hv) >= working && held(&hv) - working < 1024, "{hv}");
    // The paper-size fixture needs kilobytes a row: a quarter of 16 MiB holds fewer rows than
    // --max-rows allows, so the call size is cut to what fits.
    assert!(call_rows > 100 && call_rows < 65536, "{hv}");
    let mut c = connect(&srv.url).await;
    let ask = |id: u64, n: u64| {
        frame(vec![
            ("type", Value::from("infer")),
            ("id", Value::from(id)),
            ("h", h_value(&h_for(id))),
            ("num_samples", Value::from(n)),
        ])
    };
    let r = call(&mut c, ask(1, call_rows + 1)).await;
    let e = get(&r, "error").as_str().unwrap_or_default().to_string();
    assert!(
        e.contains(&format!("at most {call_rows} chunks")) && e.contains("--slice-ms"),
        "{r}"
    );
    let r = call(&mut c, ask(2, call_rows)).await;
    assert!(get(&r, "error").is_nil(), "{r}");
    tokio::time::sleep(Duration::from_millis(200)).await;
    let hv = health_json(&srv.url).await;
    assert!(held(&hv) >= working && held(&hv) - working < 1024, "{hv}");
}

/// A small request waits for the one call running when it arrives, not for a neighbour's queue of
/// large ones, and is never merged into their calls: with 8 large requests pipelined on one
/// connection (each predicted at 150 ms, so no two merge), a small request on another connection
/// runs in a call of its own and spends at most about one large call in the server.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_small_request_waits_for_one_call_not_for_the_queue() {
    // 500 samples + 1 observation = 501 units at 300 us: 150 ms predicted per large request (under
    // the 200 ms merge budget alone, past it two together); the small one, 2 units, is small.
    let srv = start(&["--row-cost-us", "300", "--max-in-flight", "8"]);
    let mut bad = connect(&srv.url).await;
    for i in 0..8u64 {
        let m = frame(vec![
            ("type", Value::from("infer")),
            ("id", Value::from(i)),
            ("h", h_value(&h_for(i))),
            ("num_samples", Value::from(500u64)),
        ]);
        bad.send(m).await.unwrap();
    }
    let reader = tokio::spawn(async move {
        let mut calls = Vec::new();
        for _ in 0..8 {
            let r = next_reply(&mut bad).await;
            assert!(get(&r, "error").is_nil(), "{r}");
            calls.push((
                get(get(&r, "timing_ms"), "compute").as_f64().unwrap(),
                get(&r, "batched_with").as_u64().unwrap(),
            ));
        }
        calls
    });
    tokio::time::sleep(Duration::from_millis(50)).await;
    let mut good = connect(&srv.url).await;
    let r = call(&mut good, infer(1, &h_for(1), Some(7))).await;
    assert_eq!(floats(get(&r, "actions")), local(7, &h_for(1)), "{r}");
    let large = reader.await.unwrap();
    assert!(
        large.iter().all(|&(_, n)| n == 1),
        "large requests merged: {large:?}"
    );
    let longest = large.iter().map(|&(ms, _)| ms).fold(0.0, f64::max);
    assert_eq!(get(&r, "batched_with").as_u64(), Some(1), "{r}");
    let server = get(get(&r, "timing_ms"), "server").as_f64().unwrap();
    assert!(
        server <= 1.5 * longest + 50.0,
        "the small request spent {server:.1} ms in the server; one large call took at most {longest:.1} ms"
    );
}

/// Requests of a client that left are dropped unrun: the model thread does not spend its time on
/// replies nobody will read, and /health counts them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn work_of_clients_that_left_is_not_computed() {
    // Unsliced (--slice-ms 0): queued requests dropped whole; slices dropped mid-request are the
    // next test's.
    let srv = start(&[
        "--max-result-bytes",
        "100000000",
        "--max-batch",
        "1",
        "--slice-ms",
        "0",
    ]);
    let mut ws = connect(&srv.url).await;
    for i in 0..8u64 {
        let m = frame(vec![
            ("type", Value::from("infer")),
            ("h", h_value(&h_for(i))),
            ("num_samples", Value::from(2000u64)),
        ]);
        ws.send(m).await.unwrap();
    }
    drop(ws);
    let t0 = std::time::Instant::now();
    let hv = loop {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let hv = health_json(&srv.url).await;
        if hv["model_thread"]["queued"] == 0 && hv["model_thread"]["busy_for_s"].is_null() {
            break hv;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "{hv}");
    };
    let calls = hv["model_thread"]["calls"].as_u64().unwrap();
    let cancelled = hv["model_thread"]["cancelled"].as_u64().unwrap();
    assert!(cancelled >= 1 && calls < 8, "{hv}");
    let mut ws = connect(&srv.url).await;
    let r = call(&mut ws, infer(1, &h_for(1), Some(4))).await;
    assert_eq!(floats(get(&r, "actions")), local(4, &h_for(1)), "{r}");
}

/// `n` seeded samples for one embedding, as the runtime computes them unsliced.
fn local_n(seed: u64, h: &[f32], n: usize) -> Vec<f32> {
    let m = nina_runtime::NinaModel::open(&model_path(), None).unwrap();
    let mut exec = CpuExec::new(&m).with_threads(1);
    let mut z = vec![0.0; 70 * n];
    nina_runtime::policy::gaussian_noise(
        &mut <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed),
        &mut z,
        1.0,
    );
    exec.inverse(h, 1, &z, n)
        .unwrap()
        .actions
        .iter()
        .map(|v| v.clamp(-1.0, 1.0))
        .collect()
}

/// A request predicted past --slice-ms runs as slices of rows (here 100 us a chunk and 1 ms
/// slices: 9 chunks a slice), with the same bits as the unsliced call; a small request sent
/// meanwhile is answered between its slices; a large request whose client leaves mid-request has
/// its remaining slices dropped, and /health counts them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn large_requests_run_in_slices_the_same_bits_and_stop_when_their_client_goes() {
    let srv = start(&[
        "--row-cost-us",
        "100",
        "--slice-ms",
        "1",
        "--max-result-bytes",
        "100000000",
    ]);
    let mut big = connect(&srv.url).await;
    let mut m = vec![
        ("type", Value::from("infer")),
        ("id", Value::from(1u64)),
        ("h", h_value(&h_for(3))),
        ("num_samples", Value::from(64u64)),
        ("seed", Value::from(5u64)),
    ];
    big.send(frame(m.clone())).await.unwrap();
    let mut small = connect(&srv.url).await;
    let r = call(&mut small, infer(2, &h_for(1), Some(7))).await;
    assert_eq!(floats(get(&r, "actions")), local(7, &h_for(1)), "{r}");
    let r = next_reply(&mut big).await;
    assert!(get(&r, "error").is_nil(), "{r}");
    assert_eq!(
        floats(get(&r, "actions")),
        local_n(5, &h_for(3), 64),
        "sliced != unsliced"
    );
    let hv = health_json(&srv.url).await;
    let slices = hv["model_thread"]["slices"].as_u64().unwrap();
    assert!(
        slices >= 8,
        "64 chunks in slices of 9 ran as {slices} slices: {hv}"
    );
    assert_eq!(hv["model_thread"]["slice_ms"], 1.0, "{hv}");

    // 4096 chunks (the most one observation may ask): about 455 slices; the client leaves once
    // they have started.
    m[3] = ("num_samples", Value::from(4096u64));
    m[1] = ("id", Value::from(3u64));
    big.send(frame(m)).await.unwrap();
    let t0 = std::time::Instant::now();
    // Leave once its slices have started.
    while health_json(&srv.url).await["model_thread"]["slices"]
        .as_u64()
        .unwrap()
        <= slices + 2
    {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the large request never started"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    drop(big);
    let t0 = std::time::Instant::now();
    let hv = loop {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let hv = health_json(&srv.url).await;
        if hv["model_thread"]["cancelled_slices"].as_u64().unwrap() > 0
            && hv["model_thread"]["busy_for_s"].is_null()
        {
            break hv;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "{hv}");
    };
    let ran = hv["model_thread"]["slices"].as_u64().unwrap() - slices;
    let dropped = hv["model_thread"]["cancelled_slices"].as_u64().unwrap();
    eprintln!("64 chunks ran as {slices} slices; 4096 chunks: {ran} slices ran, {dropped} dropped");
    assert!(
        ran < 400 && dropped >= 50,
        "ran {ran}, dropped {dropped}: {hv}"
    );
    let r = call(&mut small, infer(4, &h_for(1), Some(4))).await;
    assert_eq!(floats(get(&r, "actions")), local(4, &h_for(1)), "{r}");
}

/// Messages sent in continuation fragments with pings between them stay counted against the
/// server's partial-frame budget (a ping no longer resets a connection's count): two connections
/// each holding 3 MiB of fragments cannot both stay under a 4 MiB budget; one (or both) is closed
/// with 1013.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fragments_around_pings_stay_counted() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let srv = start(&[
        "--max-pending-bytes",
        "4194304",
        "--max-frame-bytes",
        "4194304",
    ]);
    let addr = srv
        .url
        .trim_start_matches("ws://")
        .split('/')
        .next()
        .unwrap()
        .to_string();
    let frame_of = |first: u8, body: &[u8]| {
        let mut f = vec![first, 0x80 | 127];
        f.extend_from_slice(&(body.len() as u64).to_be_bytes());
        f.extend_from_slice(&[0, 0, 0, 0]); // a zero mask: the payload goes as is
        f.extend_from_slice(body);
        f
    };
    let part = vec![0x5au8; 512 << 10];
    let ping = [0x89u8, 0x80, 0, 0, 0, 0];
    let mut socks = Vec::new();
    for _ in 0..2 {
        let mut s = tokio::net::TcpStream::connect(&addr).await.unwrap();
        let hs = format!(
            "GET /ws HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n"
        );
        s.write_all(hs.as_bytes()).await.unwrap();
        let mut buf = [0u8; 1024];
        let n = s.read(&mut buf).await.unwrap();
        assert!(String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 101"));
        for i in 0..6 {
            // Binary without FIN first, then continuations without FIN, a ping after each.
            let f = frame_of(if i == 0 { 0x02 } else { 0x00 }, &part);
            if s.write_all(&f).await.is_err() || s.write_all(&ping).await.is_err() {
                break;
            }
        }
        socks.push(s);
    }
    let mut codes = Vec::new();
    for s in &mut socks {
        let mut seen = Vec::new();
        let _ = tokio::time::timeout(Duration::from_secs(2), async {
            let mut b = [0u8; 4096];
            while let Ok(n) = s.read(&mut b).await {
                if n == 0 {
                    break;
                }
                seen.extend_from_slice(&b[..n]);
            }
        })
        .await;
        // Pongs (0x8a) may come first; find the close frame.
        let mut i = 0;
        while i + 1 < seen.len() {
            let len = (seen[i + 1] & 0x7f) as usize;
            if seen[i] == 0x88 && len >= 2 {
                codes.push(u16::from_be_bytes([seen[i + 2], seen[i + 3]]));
                break;
            }
            i += 2 + len;
        }
    }
    // At least one must be closed (both may be, when the second's bytes are read before the
    // first's last fragments); a ping resetting the count would close neither.
    assert!(
        !codes.is_empty() && codes.iter().all(|&c| c == 1013),
        "close codes of the two connections: {codes:?}"
    );
    let hv = health_json(&srv.url).await;
    assert!(
        hv["connections"]["pending_frame_bytes"].as_u64().unwrap() <= 4 << 20,
        "{hv}"
    );
}

/// --health-addr answers while every slot and overflow slot of the main address is held by silent
/// sockets.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_answers_on_its_own_address_whatever_the_peers_do() {
    let (srv, health) = start_with_health(&["--max-connections", "2", "--handshake-timeout", "5"]);
    let addr = srv
        .url
        .trim_start_matches("ws://")
        .split('/')
        .next()
        .unwrap()
        .to_string();
    let mut silent = Vec::new();
    for _ in 0..80 {
        silent.push(tokio::net::TcpStream::connect(&addr).await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (code, body) = http_get(&format!("ws://{health}/ws"), "/health", &[]).await;
    assert_eq!(code, 200, "{body}");
    let hv: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(hv["connections"]["open"], 2, "{hv}");
    assert!(hv["memory"]["budget_bytes"].as_u64().unwrap() > 0, "{hv}");
    let (code, _) = http_get(&format!("ws://{health}/ws"), "/ws", &ws_headers(&[])).await;
    assert_eq!(code, 404, "the health address serves nothing else");
}

/// Access without surprises: an empty token, `null` or `*` as an --allow-origin are refused at
/// start; --allow-unsafe-origin admits them with a warning; a Host the server does not answer to is
/// refused (DNS rebinding); the Bearer scheme is case-insensitive; a long `id` is not echoed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn access_control_without_surprises() {
    let model = model_path();
    let refused = |args: &[&str], env: Option<(&str, &str)>| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_nina"));
        c.args([
            "serve",
            "--model",
            model.to_str().unwrap(),
            "--port",
            "0",
            "--backend",
            "cpu",
        ])
        .args(args)
        .env_remove("NINA_TOKEN");
        if let Some((k, v)) = env {
            c.env(k, v);
        }
        let out = c.output().unwrap();
        assert_eq!(out.status.code(), Some(1), "{args:?} started");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let e = refused(&["--token", ""], None);
    assert!(e.contains("token is empty"), "{e}");
    let e = refused(&[], Some(("NINA_TOKEN", "")));
    assert!(e.contains("token is empty"), "{e}");
    let e = refused(&["--allow-origin", "null"], None);
    assert!(e.contains("--allow-unsafe-origin 'null'"), "{e}");
    let e = refused(&["--allow-origin", "*"], None);
    assert!(e.contains("every web site"), "{e}");

    let srv = start(&[
        "--allow-unsafe-origin",
        "null",
        "--allow-host",
        "policy.lab",
    ]);
    let (code, _) = http_get(&srv.url, "/ws", &ws_headers(&[("Origin", "null")])).await;
    assert_eq!(code, 101);
    let (code, body) = http_get(&srv.url, "/health", &[("Host", "rebind.evil.example")]).await;
    assert_eq!(code, 403, "{body}");
    assert!(
        body.contains("host `rebind.evil.example`") && body.contains("--allow-host"),
        "{body}"
    );
    for host in ["policy.lab:8765", "localhost", "[::1]:9"] {
        let (code, body) = http_get(&srv.url, "/health", &[("Host", host)]).await;
        assert_eq!(code, 200, "{host}: {body}");
    }
    let mut ws = connect(&srv.url).await;
    let long_id = "x".repeat(1000);
    let r = call(
        &mut ws,
        frame(vec![
            ("type", Value::from("metadata")),
            ("id", Value::from(long_id.as_str())),
        ]),
    )
    .await;
    assert!(
        get(&r, "error")
            .as_str()
            .unwrap_or_default()
            .contains("field `id`"),
        "{r}"
    );
    assert!(get(&r, "id").is_nil());
    drop(srv);

    let (srv, _) = spawn_server(&model, &[], &[("NINA_TOKEN", "s3cret-token")]);
    for auth in [
        "bearer s3cret-token",
        "BEARER s3cret-token",
        "Bearer s3cret-token",
    ] {
        let (code, body) = http_get(&srv.url, "/ws", &ws_headers(&[("Authorization", auth)])).await;
        assert_eq!(code, 101, "{auth}: {body}");
    }
}

/// Every numeric flag of `nina serve` has a range: a value outside it is one `error:` line naming
/// the flag, exit code 1, before anything is loaded.
#[test]
fn serve_flags_out_of_range_are_one_error_line() {
    for (flag, value) in [
        ("--idle-timeout", "1e20"),
        ("--idle-timeout", "nan"),
        ("--handshake-timeout", "1e20"),
        ("--handshake-timeout", "-1"),
        ("--max-connections", "18446744073709551615"),
        ("--max-frame-bytes", "0"),
        ("--batch-window-us", "100000000000"),
        ("--max-compute-ms", "0"),
        ("--max-memory-bytes", "1"),
        ("--row-cost-us", "inf"),
        ("--obs-key-state", ""),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_nina"))
            .args(["serve", "--model", "no-such-model.safetensors", flag, value])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
        assert_eq!(out.status.code(), Some(1), "{flag} {value}: {err}");
        assert_eq!(lines.len(), 1, "{flag} {value}: {err}");
        assert!(
            lines[0].starts_with("error:") && lines[0].contains(flag),
            "{flag} {value}: {err}"
        );
    }
}
