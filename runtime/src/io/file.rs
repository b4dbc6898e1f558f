//! Reading a whole file, the one way every front end reads model, data and config files: only a
//! regular file is opened (a FIFO would block the open until a writer came, `/dev/zero` or a
//! directory would be read until memory ran out), and its length is checked against a bound before
//! one byte is read (a sparse file of a terabyte is refused from its metadata, not read until an
//! allocation fails).

use crate::error::{NinaError, Result};
use std::io::{Error, ErrorKind, Read};
use std::path::Path;

/// The largest model or data file the runtime reads: 4 GiB (FLOWER-330M in f32 is 1.3 GB).
pub const MAX_MODEL_FILE_BYTES: u64 = 4 << 30;

/// The largest JSON side file the runtime reads (a `config.json`, a model card, a benchmark file).
pub const MAX_JSON_FILE_BYTES: u64 = 64 << 20;

fn size(bytes: u64) -> String {
    const GIB: f64 = (1u64 << 30) as f64;
    const MIB: f64 = (1u64 << 20) as f64;
    let b = bytes as f64;
    if b >= GIB {
        format!("{:.1} GiB", b / GIB)
    } else {
        format!("{:.1} MiB", b / MIB)
    }
}

/// What a file that is not a regular file is, for the message.
fn what(t: std::fs::FileType) -> &'static str {
    if t.is_dir() {
        return "a directory";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return "a named pipe (FIFO)";
        }
        if t.is_char_device() {
            return "a character device";
        }
        if t.is_block_device() {
            return "a block device";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    "not a file"
}

/// Reads all of `path`, which must be a regular file (symbolic links followed) of at most `max`
/// bytes; anything else is refused before it is opened, naming what it is. Errors are
/// [`NinaError::Io`] naming the path, as a failed read is.
pub fn read_bounded(path: &Path, max: u64) -> Result<Vec<u8>> {
    let io = |cause: Error| NinaError::Io {
        path: path.to_path_buf(),
        cause,
    };
    let check = |m: &std::fs::Metadata| -> Result<u64> {
        if !m.is_file() {
            return Err(io(Error::new(
                ErrorKind::InvalidInput,
                format!("{}, not a regular file", what(m.file_type())),
            )));
        }
        if m.len() > max {
            return Err(io(Error::new(
                ErrorKind::InvalidInput,
                format!(
                    "{} bytes ({}), more than the limit of {}",
                    m.len(),
                    size(m.len()),
                    size(max)
                ),
            )));
        }
        Ok(m.len())
    };
    // Checked before the open (opening a FIFO blocks) and again on the opened file (it may have
    // been replaced between the two).
    check(&std::fs::metadata(path).map_err(io)?)?;
    let file = std::fs::File::open(path).map_err(io)?;
    let len = check(&file.metadata().map_err(io)?)?;
    let mut bytes = Vec::new();
    bytes
        .try_reserve_exact(usize::try_from(len).unwrap_or(usize::MAX))
        .map_err(|_| {
            io(Error::new(
                ErrorKind::OutOfMemory,
                format!("cannot allocate {} to read it", size(len)),
            ))
        })?;
    // A file that grows while it is read is still read to the bound only.
    file.take(max.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() as u64 > max {
        return Err(io(Error::new(
            ErrorKind::InvalidInput,
            format!("grew past {} while it was read", size(max)),
        )));
    }
    Ok(bytes)
}

/// [`read_bounded`] for a text file (UTF-8).
pub fn read_text(path: &Path, max: u64) -> Result<String> {
    String::from_utf8(read_bounded(path, max)?).map_err(|_| NinaError::Io {
        path: path.to_path_buf(),
        cause: Error::new(ErrorKind::InvalidData, "stream did not contain valid UTF-8"),
    })
}
