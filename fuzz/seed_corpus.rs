//! Writes the seed corpora: the shipped models and the reference fixtures' models (model_file), their
//! metadata JSON (metadata_json), and recorded frames of every request type (request).
//!     cargo +nightly run --manifest-path fuzz/Cargo.toml --bin seed_corpus

#[path = "../native/src/serve/protocol.rs"]
#[allow(dead_code)]
mod protocol;

use std::path::Path;

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let corpus = root.join("fuzz/corpus");
    for d in ["model_file", "metadata_json", "request"] {
        std::fs::create_dir_all(corpus.join(d)).unwrap();
    }
    let mut models = Vec::new();
    for dir in ["models", "tests/fixtures/nina"] {
        for e in walk(&root.join(dir)) {
            if e.extension().is_some_and(|x| x == "safetensors") && e.file_name().is_some_and(|n| n != "vectors.safetensors") {
                models.push(e);
            }
        }
    }
    let mut n = 0;
    for (i, m) in models.iter().enumerate() {
        let bytes = std::fs::read(m).unwrap();
        std::fs::write(corpus.join("model_file").join(format!("model-{i}")), &bytes).unwrap();
        let hl = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header: serde_like::Header = serde_like::parse(&bytes[8..8 + hl]);
        for (k, v) in header.metadata {
            std::fs::write(corpus.join("metadata_json").join(format!("meta-{i}-{k}")), v).unwrap();
        }
        n += 1;
    }
    for e in walk(&root.join("tests/fixtures/nina")) {
        if e.file_name().is_some_and(|x| x == "config.json") {
            let name = e.parent().unwrap().file_name().unwrap().to_string_lossy().into_owned();
            std::fs::copy(&e, corpus.join("metadata_json").join(format!("config-{name}"))).unwrap();
        }
    }
    for (i, f) in protocol::sample_frames().iter().enumerate() {
        std::fs::write(corpus.join("request").join(format!("frame-{i}")), f).unwrap();
    }
    eprintln!("wrote {n} model files, their metadata and {} frames under {}", protocol::sample_frames().len(), corpus.display());
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

/// Just enough of a safetensors header to pull out `__metadata__` (no serde in this crate).
mod serde_like {
    pub struct Header {
        pub metadata: Vec<(String, String)>,
    }
    pub fn parse(h: &[u8]) -> Header {
        let text = String::from_utf8_lossy(h);
        let mut metadata = Vec::new();
        if let Some(start) = text.find("\"__metadata__\"") {
            let rest = &text[start..];
            // Values are JSON strings of JSON: split on the keys we know.
            for key in ["nina.config", "nina.encoder", "nina.flower_config", "nina.arch", "nina.model_card"] {
                if let Some(k) = rest.find(&format!("\"{key}\":\"")) {
                    let v = &rest[k + key.len() + 4..];
                    let mut out = String::new();
                    let mut esc = false;
                    for c in v.chars() {
                        if esc {
                            out.push(c);
                            esc = false;
                        } else if c == '\\' {
                            esc = true;
                        } else if c == '"' {
                            break;
                        } else {
                            out.push(c);
                        }
                    }
                    metadata.push((key.to_string(), out));
                }
            }
        }
        Header { metadata }
    }
}
