use anyhow::{Context, Result};
use nina_runtime::io;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The input: a reference state_dict (with --config or a config.json beside it) or our format.
    #[command(flatten)]
    m: crate::load::ModelFlags,
    /// Output file in our self-describing format (config and card in the metadata).
    #[arg(long)]
    output: PathBuf,
    /// A JSON model card to embed (a file path).
    #[arg(long)]
    card: Option<PathBuf>,
    /// Free-text provenance to embed as `nina.source`.
    #[arg(long)]
    source: Option<String>,
}

pub fn run(a: Args) -> Result<()> {
    let mut m = crate::load::model(&a.m.model, a.m.config.as_deref(), 0)?;
    if let Some(card) = &a.card {
        let text = io::read_text(card, io::MAX_JSON_FILE_BYTES)?;
        m.meta.model_card = Some(
            serde_json::from_str(&text)
                .with_context(|| format!("{} is not JSON", card.display()))?,
        );
    }
    if a.source.is_some() {
        m.meta.source = a.source.clone();
    }
    m.save(&a.output)?;
    let (all, _) = m.param_counts();
    eprintln!(
        "wrote {} ({}, {all} params, {} tensors)",
        a.output.display(),
        m.config.describe(),
        m.tensors().len()
    );
    Ok(())
}
