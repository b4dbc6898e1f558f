//! `nina card MODEL`: the Markdown model card (Hugging Face convention, YAML front matter) generated from
//! what the file embeds; the shipped models carry theirs beside them (`models/NAME.md`), and nina-train
//! writes one with every export.

use anyhow::{Context, Result};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Model file.
    model: PathBuf,
    /// Write the card here (default: print it).
    #[arg(long)]
    output: Option<PathBuf>,
}

pub fn run(a: Args) -> Result<()> {
    let f = nina_runtime::io::TensorFile::open(&a.model)?;
    let name = a.model.file_name().map_or_else(
        || "model.safetensors".into(),
        |n| n.to_string_lossy().into_owned(),
    );
    let md = nina_runtime::card::markdown(&f, &name)?;
    match &a.output {
        Some(p) => {
            std::fs::write(p, &md).with_context(|| format!("cannot write {}", p.display()))?;
            eprintln!("wrote {}", p.display());
        }
        None => crate::outln!("{}", md.trim_end()),
    }
    Ok(())
}
