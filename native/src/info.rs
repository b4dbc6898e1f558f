//! `nina info`: what a model file is, in a screenful: the flow, its size, and a short summary of the
//! model card (data, training, headline metrics); `--json` prints everything, the whole card included.

use crate::outln;
use anyhow::Result;
use nina_runtime::policy::load::Loaded;
use nina_runtime::policy::PolicyInfo;
use serde_json::Value;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Model file (ours or a reference state_dict), or a preset name.
    model: String,
    /// config.json for a reference state_dict without embedded config.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print everything as JSON (the whole model card included) instead of the summary.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    match crate::load::loaded(&a.model, a.config.as_deref(), 0)? {
        Loaded::Nina(m) => nina(&a, &m),
        #[cfg(feature = "burn")]
        Loaded::Baseline(b) => baseline(&a, &b),
        // The runtime has burn (another crate of the workspace asked for it) but this nina does not.
        #[allow(unreachable_patterns)]
        other => anyhow::bail!(
            "{}: a `{}` policy; this nina was built without the cargo feature `burn` (cargo build --release -p nina-cli --features burn)",
            a.model,
            other.kind().as_str()
        ),
    }
}

fn nina(a: &Args, m: &nina_runtime::NinaModel) -> Result<()> {
    let info = PolicyInfo::of_model(m);
    let all = info.params;
    let trainable = info.trainable_params.unwrap_or(all);
    let tensors = info.tensors.max(m.tensors().len());
    if a.json {
        let mut v = info.describe(&m.config, m.encoder.as_ref().map(|e| &e.config));
        v["model"] = a.model.clone().into();
        v["trainable_params"] = trainable.into();
        v["tensors"] = tensors.into();
        outln!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let c = &m.config;
    outln!("model       {}", a.model);
    outln!("format      {}", info.format);
    outln!("flow        {}", c.describe());
    outln!(
        "params      {all} ({trainable} trainable; the {} frozen are the PLU P/P_inv)",
        all - trainable
    );
    outln!("tensors     {tensors}");
    outln!(
        "chunk       T={} x D={} (F={})",
        c.act_window_size,
        c.action_dim,
        c.flat_dim()
    );
    outln!(
        "condition   h: {} -> cond_proj -> c: {}",
        c.vlm_dim,
        c.cond_dim
    );
    if let Some(e) = &m.encoder {
        outln!(
            "encoder     state {} + task embedding {}x{} -> {:?} -> {}",
            e.config.state_dim,
            e.config.num_tasks,
            e.config.task_dim,
            e.config.hidden,
            c.vlm_dim
        );
    }
    if !info.unused_tensors.is_empty() {
        let n = info.unused_tensors.len();
        let shown: Vec<_> = info.unused_tensors.iter().take(5).cloned().collect();
        outln!(
            "unused      {n} tensors not part of the head: {}{}",
            shown.join(", "),
            if n > 5 { ", ..." } else { "" }
        );
    }
    if let Some(s) = &info.source {
        outln!("source      {s}");
    }
    card_summary(info.model_card.as_ref());
    Ok(())
}

/// A trained baseline file (`nina.kind` = flower or mse, written by nina-train).
#[cfg(feature = "burn")]
fn baseline(a: &Args, b: &nina_runtime::baseline::BaselineFile) -> Result<()> {
    let c = &b.shape;
    if a.json {
        let mut v = PolicyInfo::of_baseline(b).describe(c, b.encoder.as_ref().map(|e| &e.config));
        v["model"] = a.model.clone().into();
        v["chunk"] = serde_json::json!([c.act_window_size, c.action_dim]);
        v["vlm_dim"] = c.vlm_dim.into();
        outln!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    outln!("model       {}", a.model);
    outln!(
        "kind        {} (a comparison policy; no exact likelihood)",
        b.kind.as_str()
    );
    outln!(
        "params      {} (+ {} in the encoder)",
        b.head_params(),
        b.encoder_params()
    );
    outln!(
        "chunk       T={} x D={}, conditioning width {}",
        c.act_window_size,
        c.action_dim,
        c.vlm_dim
    );
    card_summary(b.model_card.as_ref());
    Ok(())
}

/// The card's headline: name and kind, data, training length, and its scalar metrics.
fn card_summary(card: Option<&Value>) {
    let Some(card) = card else {
        outln!("card        none embedded");
        return;
    };
    let s = |v: &Value, k: &str| v.get(k).and_then(Value::as_str).map(str::to_string);
    let n = |v: &Value, k: &str| v.get(k).and_then(Value::as_f64);
    let name = s(card, "name").unwrap_or_else(|| "(unnamed)".into());
    match s(card, "kind") {
        Some(k) => outln!("card        {name} ({k})"),
        None => outln!("card        {name}"),
    }
    match card.get("data") {
        Some(Value::String(d)) => outln!("data        {d}"),
        Some(d @ Value::Object(_)) => {
            let tasks = d.get("tasks").and_then(Value::as_array).map_or(0, Vec::len);
            let mut line = s(d, "name").unwrap_or_default();
            if tasks > 0 {
                line += &format!(", {tasks} tasks");
            }
            if let Some(e) = n(d, "train_episodes") {
                line += &format!(", {e} training episodes");
            }
            if let Some(e) = n(d, "held_out_episodes") {
                line += &format!(", {e} held out");
            }
            outln!("data        {line}");
            if let Some(l) = s(d, "license") {
                outln!("licence     {}", clip(&l, 120));
            }
        }
        _ => {}
    }
    match card.get("training") {
        Some(Value::String(t)) => outln!("training    {t}"),
        Some(t @ Value::Object(_)) => {
            let mut parts = Vec::new();
            if let Some(v) = n(t, "steps") {
                parts.push(format!("{v} steps"));
            }
            if let Some(v) = n(t, "batch") {
                parts.push(format!("batch {v}"));
            }
            if let Some(v) = n(t, "peak_lr") {
                parts.push(format!("peak lr {v}"));
            }
            if let Some(v) = n(t, "seed") {
                parts.push(format!("seed {v}"));
            }
            if let Some(v) = n(t, "wall_s") {
                parts.push(format!("{v:.0} s"));
            }
            if let Some(init) = t.get("init").and_then(|i| s(i, "name")) {
                parts.push(format!("from {init}"));
            }
            outln!("training    {}", parts.join(", "));
        }
        _ => {}
    }
    if let Some(Value::Object(m)) = card.get("metrics") {
        let mut parts: Vec<String> = m
            .iter()
            .filter_map(|(k, v)| match v {
                Value::Number(x) if k != "held_out_episodes" && k != "episodes" => {
                    x.as_f64().map(|x| format!("{k} {}", trim(x)))
                }
                _ => None,
            })
            .collect();
        if let Some(e) = m.get("held_out_episodes").and_then(Value::as_u64) {
            parts.push(format!("on {e} held-out episodes"));
        }
        if !parts.is_empty() {
            outln!("metrics     {}", parts.join(", "));
        }
    }
    outln!("            (`nina info --json` prints the whole card: losses, per-task metrics)");
}

/// The first `n` characters, with an ellipsis when cut.
fn clip(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        format!("{}...", s.chars().take(n - 3).collect::<String>())
    }
}

fn trim(x: f64) -> String {
    if x.fract() == 0.0 && x.abs() < 1e9 {
        format!("{x:.0}")
    } else {
        format!("{x:.4}")
    }
}
