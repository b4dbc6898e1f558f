//! Standard output for the commands: a closed pipe (`nina info MODEL | head -1`) ends the program
//! quietly with success, as Unix tools do, instead of a panic; any other write failure is an error.

use std::fmt::Arguments;
use std::io::Write;

/// Writes one line to stdout.
pub fn line(args: Arguments<'_>) {
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_fmt(args).and_then(|_| out.write_all(b"\n")) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        eprintln!("error: cannot write to stdout: {e}");
        std::process::exit(1);
    }
}

/// `println!` through [`line`].
#[macro_export]
macro_rules! outln {
    ($($t:tt)*) => { $crate::out::line(format_args!($($t)*)) };
}
