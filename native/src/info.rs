use anyhow::Result;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Model file (ours or a reference state_dict), or a preset name.
    model: String,
    /// config.json for a reference state_dict without embedded config.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let path = std::path::Path::new(&a.model);
    if path.is_file() {
        if let Some(b) = nina_runtime::baseline::BaselineFile::open(path)? {
            return baseline(&a, &b);
        }
    }
    let m = crate::load::model(&a.model, a.config.as_deref(), 0)?;
    let (all, trainable) = m.param_counts();
    let tensors = m.meta.tensor_count.max(m.tensors().len());
    if a.json {
        let v = serde_json::json!({
            "model": a.model,
            "config": m.config,
            "format": m.meta.format.as_str(),
            "params": all,
            "trainable_params": trainable,
            "tensors": tensors,
            "unused_tensors": m.meta.unused_tensors,
            "encoder": m.encoder.as_ref().map(|e| &e.config),
            "action_stats": m.meta.action_stats,
            "model_card": m.meta.model_card,
            "source": m.meta.source,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let c = &m.config;
    println!("model       {}", a.model);
    println!("format      {}", m.meta.format.as_str());
    println!("flow        {}", c.describe());
    println!(
        "params      {all} ({trainable} trainable; the {} frozen are the PLU P/P_inv)",
        all - trainable
    );
    println!("tensors     {tensors}");
    println!(
        "chunk       T={} x D={} (F={})",
        c.act_window_size,
        c.action_dim,
        c.flat_dim()
    );
    println!(
        "condition   h: {} -> cond_proj -> c: {}",
        c.vlm_dim, c.cond_dim
    );
    if let Some(e) = &m.encoder {
        println!(
            "encoder     state {} + task embedding {}x{} -> {:?} -> {}",
            e.config.state_dim, e.config.num_tasks, e.config.task_dim, e.config.hidden, c.vlm_dim
        );
    }
    if !m.meta.unused_tensors.is_empty() {
        let n = m.meta.unused_tensors.len();
        let shown: Vec<_> = m.meta.unused_tensors.iter().take(5).cloned().collect();
        println!(
            "unused      {n} tensors not part of the head: {}{}",
            shown.join(", "),
            if n > 5 { ", ..." } else { "" }
        );
    }
    if let Some(s) = &m.meta.source {
        println!("source      {s}");
    }
    if let Some(card) = &m.meta.model_card {
        println!("model card  {}", serde_json::to_string(card)?);
    }
    Ok(())
}

/// A trained baseline file (`nina.kind` = flower or mse, written by nina-train).
fn baseline(a: &Args, b: &nina_runtime::baseline::BaselineFile) -> Result<()> {
    let c = &b.shape;
    if a.json {
        let v = serde_json::json!({
            "model": a.model,
            "kind": b.kind.as_str(),
            "chunk": [c.act_window_size, c.action_dim],
            "vlm_dim": c.vlm_dim,
            "params": b.head_params(),
            "encoder_params": b.encoder_params(),
            "encoder": b.encoder.as_ref().map(|e| &e.config),
            "action_stats": b.action_stats,
            "model_card": b.model_card,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("model       {}", a.model);
    println!(
        "kind        {} (a comparison policy; no exact likelihood)",
        b.kind.as_str()
    );
    println!(
        "params      {} (+ {} in the encoder)",
        b.head_params(),
        b.encoder_params()
    );
    println!(
        "chunk       T={} x D={}, conditioning width {}",
        c.act_window_size, c.action_dim, c.vlm_dim
    );
    if let Some(card) = &b.model_card {
        println!("model card  {}", serde_json::to_string(card)?);
    }
    Ok(())
}
