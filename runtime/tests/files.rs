//! The one place every front end reads a model, data or config file (`io::read_bounded`, through
//! `TensorFile::open`, `NinaModel::open`, `model::file::read_config`, nina-train's `Dataset::open` and `--init`): a path
//! that is not a regular file is refused before it is opened (a FIFO blocked the open forever), and a
//! file past the size bound is refused from its metadata (a sparse file was read until allocation
//! failed).

use nina_runtime::io::{self, TensorFile};
use std::path::PathBuf;
use std::time::{Duration, Instant};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("nina-files-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The error of `f`, which must come back quickly (a blocked open would hang here).
fn refused<T>(f: impl FnOnce() -> nina_runtime::Result<T>) -> String {
    let t0 = Instant::now();
    let e = match f() {
        Ok(_) => panic!("accepted"),
        Err(e) => e.to_string(),
    };
    assert!(
        t0.elapsed() < Duration::from_secs(2),
        "{e}: took {:?}",
        t0.elapsed()
    );
    e
}

#[cfg(unix)]
#[test]
fn a_fifo_a_device_and_a_directory_are_refused_before_opening() {
    let d = tmp("kinds");
    let fifo = d.join("model.safetensors");
    let _ = std::fs::remove_file(&fifo);
    assert!(std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    for (p, what) in [
        (fifo.clone(), "a named pipe (FIFO)"),
        (PathBuf::from("/dev/zero"), "a character device"),
        (d.clone(), "a directory"),
    ] {
        let want = format!("cannot read {}: {what}, not a regular file", p.display());
        assert_eq!(refused(|| TensorFile::open(&p)), want);
        assert_eq!(refused(|| nina_runtime::NinaModel::open(&p, None)), want);
        assert_eq!(refused(|| nina_runtime::model::file::read_config(&p)), want);
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_file_past_the_bound_is_refused_from_its_length() {
    let d = tmp("sparse");
    let p = d.join("huge.safetensors");
    let f = std::fs::File::create(&p).unwrap();
    f.set_len(io::MAX_MODEL_FILE_BYTES + 1).unwrap();
    let e = refused(|| TensorFile::open(&p));
    assert_eq!(
        e,
        format!(
            "cannot read {}: 4294967297 bytes (4.0 GiB), more than the limit of 4.0 GiB",
            p.display()
        )
    );
    // At the bound exactly it is read (here: 16 bytes against a bound of 16).
    f.set_len(16).unwrap();
    assert_eq!(io::read_bounded(&p, 16).unwrap(), vec![0u8; 16]);
    assert!(refused(|| io::read_bounded(&p, 15)).contains("16 bytes"));
    let _ = std::fs::remove_dir_all(&d);
}
