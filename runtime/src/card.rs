//! A model card a person can read beside the model file, in the Hugging Face convention (YAML front
//! matter: licence, library, tags, datasets, metrics; then what it is, how it was trained, its
//! results, how to run it), generated from what the file itself holds: the embedded card
//! (`nina.model_card`), the config or architecture, the kind, and the tensors' shapes. It needs no
//! weights loaded and no burn, so every build writes the same card for every kind of file:
//! `nina card MODEL`, and nina-train beside every export.

use crate::error::Result;
use crate::io::names::meta;
use crate::io::TensorFile;
use serde_json::Value;
use std::fmt::Write;

/// The project's licence, which the weights it trains carry (the data's own terms are in the card).
pub const LICENSE: &str = "apache-2.0";

fn num(v: &Value) -> Option<f64> {
    v.as_f64()
}

/// A YAML double-quoted scalar: every backslash, quote and control character escaped, so a value
/// cannot end the scalar, add a key or end the front matter (`---`).
fn yaml_str(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for c in s.chars() {
        match c {
            '\\' => out.push_str("\\\\"),
            '"' => out.push_str("\\\""),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            '\u{85}' | '\u{2028}' | '\u{2029}' | '\u{feff}' => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
            c if c.is_control() => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// A YAML scalar for a name from the card (a tag, a dataset, a metric): plain where it is a plain
/// identifier (`lasa`, `nll_per_dim`, `lerobot/pusht`), else double-quoted ([`yaml_str`]), so that no
/// value can be read as anything but one string.
fn yaml_scalar(s: &str) -> String {
    let plain = s.starts_with(|c: char| c.is_ascii_alphabetic())
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.' | '/'))
        && !matches!(
            s.to_ascii_lowercase().as_str(),
            "true" | "false" | "yes" | "no" | "on" | "off" | "y" | "n" | "null"
        );
    if plain {
        s.to_string()
    } else {
        yaml_str(s)
    }
}

/// Text from the card in Markdown: `&`, `<` and `>` as entities, so a card cannot inject HTML; the
/// Markdown itself (emphasis, code, lists in notes) is kept.
fn md_text(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            c => out.push(c),
        }
    }
    out
}

/// [`md_text`] on one line (a heading, a table cell): line breaks and other control characters
/// become spaces, and `|` is escaped so a value stays in its cell.
fn md_cell(s: &str) -> String {
    md_text(s)
        .chars()
        .map(|c| if c.is_control() { ' ' } else { c })
        .collect::<String>()
        .replace('|', "\\|")
}

/// An inline code span holding `s` literally, on one line: fenced by one backtick more than the
/// longest run inside it (CommonMark), padded where it starts or ends with one.
fn md_code(s: &str) -> String {
    let s: String = s
        .chars()
        .map(|c| if c.is_control() { ' ' } else { c })
        .collect();
    let mut longest = 0;
    let mut run = 0;
    for c in s.chars() {
        run = if c == '`' { run + 1 } else { 0 };
        longest = longest.max(run);
    }
    let fence = "`".repeat(longest + 1);
    let pad = if s.starts_with('`') || s.ends_with('`') {
        " "
    } else {
        ""
    };
    // A `|` in a code span still splits a table row (GFM): escaped, it shows as `|`.
    format!("{fence}{pad}{}{pad}{fence}", s.replace('|', "\\|"))
}

/// A file name in an indented code block: control characters (a line break would end the block)
/// shown as `?`.
fn code_line(s: &str) -> String {
    s.chars()
        .map(|c| if c.is_control() { '?' } else { c })
        .collect()
}

/// Parameters of the head and of the encoder, from the tensors' shapes.
fn counts(f: &TensorFile) -> (usize, usize) {
    let mut head = 0;
    let mut enc = 0;
    for n in f.names() {
        let numel: usize = f.shape(&n).map_or(0, |s| s.iter().product());
        if n.starts_with("encoder.") {
            enc += numel;
        } else if !n.ends_with(".perm") && !n.ends_with(".inv_perm") {
            head += numel;
        }
    }
    (head, enc)
}

/// The Markdown card of the model file `f`, named `file_name` (as it sits in `models/`).
pub fn markdown(f: &TensorFile, file_name: &str) -> Result<String> {
    let md = f.metadata();
    let json = |k: &str| {
        md.get(k)
            .and_then(|s| serde_json::from_str::<Value>(s).ok())
    };
    let card = json(meta::MODEL_CARD).unwrap_or(Value::Null);
    let kind = crate::io::policy_kind(f)?;
    let config = json(meta::CONFIG);
    let arch = json("nina.arch");
    let encoder = json(meta::ENCODER);
    let (head, enc) = counts(f);
    let name = card
        .get("name")
        .and_then(Value::as_str)
        .unwrap_or(file_name.trim_end_matches(".safetensors"));
    let card_kind = card
        .get("kind")
        .and_then(Value::as_str)
        .unwrap_or(kind.as_str());
    let data = card.get("data").cloned().unwrap_or(Value::Null);
    let data_name = data.get("name").and_then(Value::as_str);
    let metrics = card.get("metrics").cloned().unwrap_or(Value::Null);
    let training = card.get("training").cloned().unwrap_or(Value::Null);

    let facts = Facts {
        kind,
        card_kind,
        name,
        data_name,
        scalar_metrics: scalar_metrics(&metrics),
        file_name,
    };
    let mut s = String::new();
    front_matter(&mut s, &facts);
    overview(
        &mut s,
        &facts,
        config.as_ref(),
        arch.as_ref(),
        encoder.as_ref(),
        head,
        enc,
    );
    data_section(&mut s, &data);
    training_section(&mut s, &training, &card);
    results_section(&mut s, &facts, &metrics, &card);
    how_to_run(&mut s, &facts, encoder.as_ref());
    Ok(s)
}

/// What the sections share.
struct Facts<'a> {
    kind: crate::PolicyKind,
    card_kind: &'a str,
    name: &'a str,
    data_name: Option<&'a str>,
    scalar_metrics: Vec<(String, f64)>,
    file_name: &'a str,
}

/// The card's numeric metrics, without the bookkeeping fields.
fn scalar_metrics(metrics: &Value) -> Vec<(String, f64)> {
    metrics
        .as_object()
        .map(|m| {
            m.iter()
                .filter(|(k, _)| {
                    !matches!(k.as_str(), "held_out_episodes" | "episodes" | "temperature")
                })
                .filter_map(|(k, v)| num(v).map(|x| (k.clone(), x)))
                .collect()
        })
        .unwrap_or_default()
}

/// YAML front matter in the Hugging Face convention.
fn front_matter(s: &mut String, f: &Facts<'_>) {
    let (kind, card_kind, name, data_name) = (f.kind, f.card_kind, f.name, f.data_name);
    let scalar_metrics = &f.scalar_metrics;
    let _ = writeln!(s, "---");
    let _ = writeln!(s, "license: {LICENSE}");
    let _ = writeln!(s, "library_name: nina");
    let _ = writeln!(s, "pipeline_tag: robotics");
    let _ = writeln!(s, "tags:");
    let mut tags = vec!["robotics", "imitation-learning", "action-chunking"];
    tags.push(match kind {
        crate::PolicyKind::Nina => "normalizing-flow",
        crate::PolicyKind::Flower => "diffusion",
        crate::PolicyKind::Mse => "regression",
    });
    tags.push(card_kind);
    for t in tags {
        let _ = writeln!(s, "  - {}", yaml_scalar(t));
    }
    if let Some(d) = data_name {
        let _ = writeln!(s, "datasets:\n  - {}", yaml_scalar(d));
    }
    if !scalar_metrics.is_empty() {
        let _ = writeln!(
            s,
            "model-index:\n  - name: {}\n    results:\n      - task:\n          type: robotics",
            yaml_str(name)
        );
        if let Some(d) = data_name {
            let d = yaml_scalar(d);
            let _ = writeln!(
                s,
                "        dataset:\n          name: {d}\n          type: {d}"
            );
        }
        let _ = writeln!(s, "        metrics:");
        for (k, v) in scalar_metrics.iter() {
            let _ = writeln!(
                s,
                "          - type: {}\n            value: {v}",
                yaml_scalar(k)
            );
        }
    }
    let _ = writeln!(s, "---\n");
}

/// The title, what kind of policy it is, and its shape.
fn overview(
    s: &mut String,
    f: &Facts<'_>,
    config: Option<&Value>,
    arch: Option<&Value>,
    encoder: Option<&Value>,
    head: usize,
    enc: usize,
) {
    let (kind, card_kind, name, file_name) = (f.kind, f.card_kind, f.name, f.file_name);
    let _ = writeln!(s, "# {}\n", md_cell(name));
    let what = match kind {
        crate::PolicyKind::Nina => "A NinA normalizing-flow action decoder (RealNVP affine couplings with tanh-bounded scales and PLU layers): one pass through the inverse flow samples an action chunk, and the flow gives its exact log-likelihood.",
        crate::PolicyKind::Flower => "The FLOWER diffusion baseline (a DiT action expert sampled as a rectified flow in 4 Euler steps), trained on the same data for comparison with NinA; it has no exact likelihood.",
        crate::PolicyKind::Mse => "An MSE regression head (three Linear layers with GELU) trained on the same data for comparison with NinA: one deterministic chunk, no likelihood.",
    };
    let _ = writeln!(s, "{what}\n");
    let _ = writeln!(s, "| | |\n|---|---|");
    let _ = writeln!(s, "| file | {} |", md_code(file_name));
    let _ = writeln!(
        s,
        "| kind | `{}` (`nina.kind`), trained as {} |",
        kind.as_str(),
        md_code(card_kind)
    );
    if let Some(c) = config.and_then(|c| crate::FlowConfig::from_json(&c.to_string()).ok()) {
        let _ = writeln!(s, "| flow | {} |", c.describe());
        let _ = writeln!(
            s,
            "| chunk | T = {} steps x D = {} actions |",
            c.act_window_size, c.action_dim
        );
    } else if let Some(a) = arch {
        let g = |k: &str| a.get(k).and_then(Value::as_u64).unwrap_or(0);
        let _ = writeln!(
            s,
            "| chunk | T = {} steps x D = {} actions, conditioning width {} |",
            g("horizon"),
            g("action_dim"),
            g("vlm_dim")
        );
    }
    let _ = writeln!(
        s,
        "| parameters | {head} in the head, {enc} in the observation encoder |"
    );
    if let Some(e) = encoder {
        let g = |k: &str| e.get(k).cloned().unwrap_or(Value::Null);
        let _ = writeln!(
            s,
            "| observation | raw state of {} values{} |",
            md_cell(&g("state_dim").to_string()),
            match g("num_tasks").as_u64() {
                Some(n) if n > 0 => format!(" and a task id in 0..{}", n - 1),
                _ => String::new(),
            }
        );
    }
    let _ = writeln!(s);
}

fn data_section(s: &mut String, data: &Value) {
    match data {
        Value::Object(d) => {
            let _ = writeln!(s, "## Data\n");
            if let Some(src) = d.get("source").and_then(Value::as_str) {
                let _ = writeln!(s, "{}.\n", md_text(src));
            }
            let tasks = d.get("tasks").and_then(Value::as_array).map_or(0, Vec::len);
            let tr = d.get("train_episodes").and_then(Value::as_u64);
            let ho = d.get("held_out_episodes").and_then(Value::as_u64);
            let mut line = Vec::new();
            if tasks > 0 {
                line.push(format!("{tasks} tasks"));
            }
            if let Some(t) = tr {
                line.push(format!("{t} training episodes"));
            }
            if let Some(h) = ho {
                line.push(format!("{h} held out"));
            }
            if !line.is_empty() {
                let _ = writeln!(s, "{}.\n", line.join(", "));
            }
            if let Some(l) = d.get("license").and_then(Value::as_str) {
                let _ = writeln!(s, "Licence of the data: {}\n", md_text(l));
            }
        }
        Value::String(d) => {
            let _ = writeln!(s, "## Data\n\n{}\n", md_text(d));
        }
        _ => {}
    }
}

/// The held-out loss curve (`heldout_losses`: [step, loss] pairs, as nina-train records them):
/// at most 12 points evenly spaced over the run, the best and the last always among them.
fn heldout_curve(s: &mut String, card: &Value) {
    let Some(points) = card.get("heldout_losses").and_then(Value::as_array) else {
        return;
    };
    let curve: Vec<(u64, f64)> = points
        .iter()
        .filter_map(|p| Some((p.get(0)?.as_u64()?, p.get(1)?.as_f64()?)))
        .collect();
    if curve.is_empty() {
        return;
    }
    let best = (0..curve.len())
        .min_by(|&a, &b| curve[a].1.total_cmp(&curve[b].1))
        .unwrap_or(0);
    let step = curve.len().div_ceil(12).max(1);
    let mut shown: Vec<usize> = (0..curve.len()).step_by(step).collect();
    shown.extend([best, curve.len() - 1]);
    shown.sort_unstable();
    shown.dedup();
    let _ = writeln!(
        s,
        "Held-out loss of the EMA weights during training ({} evaluations; the best marked):\n",
        curve.len()
    );
    let _ = writeln!(s, "| step | held-out loss |\n|---:|---:|");
    for i in shown {
        let (k, l) = curve[i];
        let mark = if i == best { " (best)" } else { "" };
        let _ = writeln!(s, "| {k} | {l:.4}{mark} |");
    }
    let _ = writeln!(s);
}

fn training_section(s: &mut String, training: &Value, card: &Value) {
    match training {
        Value::Object(t) => {
            let _ = writeln!(s, "## Training\n");
            let _ = writeln!(s, "| | |\n|---|---|");
            for (k, v) in t {
                let shown = match v {
                    Value::String(x) => md_cell(x),
                    Value::Number(_) | Value::Bool(_) => v.to_string(),
                    Value::Null => continue,
                    other => md_code(&other.to_string()),
                };
                let _ = writeln!(s, "| {} | {shown} |", md_cell(k));
            }
            if let Some(l) = card.get("final_loss").and_then(Value::as_f64) {
                let _ = writeln!(s, "| final loss | {l} |");
            }
            let _ = writeln!(s);
            heldout_curve(s, card);
        }
        Value::String(t) => {
            let _ = writeln!(s, "## Training\n\n{}\n", md_text(t));
        }
        _ => {}
    }
}

fn results_section(s: &mut String, f: &Facts<'_>, metrics: &Value, card: &Value) {
    let (scalar_metrics, data_name) = (&f.scalar_metrics, f.data_name);
    if !scalar_metrics.is_empty() {
        let _ = writeln!(s, "## Results\n");
        let eps = metrics.get("held_out_episodes").and_then(Value::as_u64);
        let _ = writeln!(
            s,
            "On the held-out demonstrations{}, as the training run measured them:\n",
            eps.map(|e| format!(" ({e} episodes)")).unwrap_or_default()
        );
        let _ = writeln!(s, "| metric | value |\n|---|---|");
        for (k, v) in scalar_metrics.iter() {
            let _ = writeln!(s, "| {} | {v:.4} |", md_cell(k));
        }
        let _ = writeln!(s);
    }
    if data_name == Some("metaworld_mt10") {
        let _ = writeln!(s, "Success rates in MetaWorld (50 episodes per task through `nina serve`, with 95% confidence intervals) are in `docs/metaworld.md`.\n");
    } else if data_name == Some("lasa") {
        let _ = writeln!(
            s,
            "Rollout distances per shape and the temperature sweep are in `docs/training.md`.\n"
        );
    }
    if let Some(n) = card.get("notes").and_then(Value::as_str) {
        let _ = writeln!(s, "## Notes\n\n{}\n", md_text(n));
    }
}

fn how_to_run(s: &mut String, f: &Facts<'_>, encoder: Option<&Value>) {
    let (kind, file_name) = (f.kind, code_line(f.file_name));
    let _ = writeln!(s, "## How to run it\n");
    let obs = match encoder {
        Some(e) => {
            let sd = e.get("state_dim").and_then(Value::as_u64).unwrap_or(1) as usize;
            let mut v = vec!["0.1"; sd.min(64)];
            if sd <= 2 {
                v = vec!["0.5", "-0.3"][..sd].to_vec();
            }
            format!("--obs {} --task 0", v.join(","))
        }
        None => "--obs <vlm_dim comma-separated values>".to_string(),
    };
    let build = if kind == crate::PolicyKind::Nina {
        ""
    } else {
        " --features burn"
    };
    let _ = writeln!(s, "    cargo run --release -p nina-cli{build} -- sample --model models/{file_name} {obs} --n 4 --seed 7");
    let _ = writeln!(s, "    cargo run --release -p nina-cli{build} -- serve --model models/{file_name}    # WebSocket policy server (docs/protocol.md)\n");
    if kind == crate::PolicyKind::Nina {
        let _ = writeln!(
            s,
            "From Python (`pip install ./python`): {} (docs/python.md).\n",
            md_code(&format!("nina.load(\"models/{file_name}\")"))
        );
    }
    let _ = writeln!(
        s,
        "This card is generated from the file's own metadata by {}; `nina info --json` prints all of it.",
        md_code(&format!("nina card models/{file_name}"))
    );
}

#[cfg(test)]
mod tests {
    use super::heldout_curve;
    use serde_json::json;

    /// The held-out curve shows at most 12 points plus the best and the last, and marks the best.
    #[test]
    fn heldout_curve_shows_a_dozen_points_and_marks_the_best() {
        let curve: Vec<(u64, f64)> = (1..=40u64)
            .map(|k| (k * 100, if k == 23 { -9.0 } else { -(k as f64) / 10.0 }))
            .collect();
        let mut s = String::new();
        heldout_curve(&mut s, &json!({ "heldout_losses": curve }));
        let rows: Vec<&str> = s
            .lines()
            .filter(|l| l.starts_with("| ") && !l.starts_with("| step"))
            .collect();
        assert!(rows.len() <= 14, "{s}");
        assert!(s.contains("40 evaluations"), "{s}");
        assert!(rows.contains(&"| 2300 | -9.0000 (best) |"), "{s}");
        assert_eq!(rows.last(), Some(&"| 4000 | -4.0000 |"), "{s}");
        assert_eq!(rows.first(), Some(&"| 100 | -0.1000 |"), "{s}");
        let mut none = String::new();
        heldout_curve(&mut none, &json!({ "heldout_losses": [] }));
        heldout_curve(&mut none, &json!({}));
        assert!(none.is_empty());
    }
}
