//! Every shipped model has a Markdown card beside it (`models/NAME.md`, the Hugging Face convention)
//! that equals what `nina card` generates from the file's own metadata: the card a person reads cannot
//! drift from the card the file embeds. Regenerate with
//! `for m in models/*.safetensors; do nina card $m --output ${m%.safetensors}.md; done`.

use nina_runtime::io::TensorFile;
use std::path::PathBuf;

#[test]
fn every_shipped_model_has_its_generated_card_beside_it() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap().flatten() {
        let p = e.path();
        if p.extension().is_none_or(|x| x != "safetensors") {
            continue;
        }
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        let want = nina_runtime::card::markdown(&TensorFile::open(&p).unwrap(), &name).unwrap();
        let md = p.with_extension("md");
        let got = std::fs::read_to_string(&md)
            .unwrap_or_else(|_| panic!("{} has no card beside it ({})", name, md.display()));
        assert!(
            got.trim_end() == want.trim_end(),
            "{} differs from what `nina card models/{name}` generates",
            md.display()
        );
        assert!(
            got.starts_with("---\nlicense: "),
            "{}: no YAML front matter",
            md.display()
        );
        n += 1;
    }
    assert!(n >= 7, "expected the shipped models, found {n}");
}
