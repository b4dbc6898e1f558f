//! `nina`: inspect, run, benchmark and serve NinA flow policies.

mod adapters;
mod bench;
mod card;
mod convert;
mod flags;
mod infer;
mod info;
mod load;
mod out;
mod plot;
mod sample;
mod serve;
mod view;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "nina",
    version,
    about = "NinA normalizing-flow action decoders: inspect, run, benchmark, serve"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Config, parameter count, file format and tensor count of a model file.
    Info(info::Args),
    /// Run a model on the vectors of a fixture-shaped safetensors file (h, z, actions) and write
    /// `sample` (inverse of z, unclamped), `latent` and `log_prob`.
    Infer(infer::Args),
    /// Sample action chunks for one observation (state or h), printed or as JSON with the noise.
    Sample(sample::Args),
    /// Write a model in our self-describing format (e.g. a reference state_dict plus its config.json).
    Convert(convert::Args),
    /// The model card (Markdown with YAML front matter, the Hugging Face convention) from what the file
    /// embeds.
    Card(card::Args),
    /// Serve a policy over WebSocket + msgpack (docs/protocol.md), with an HTTP health endpoint.
    Serve(serve::Args),
    /// Every wgpu adapter (name, API, type, driver, limits, f16) and the CPU path.
    Adapters(adapters::Args),
    /// Time every execution path (and adapter) on the paper's model sizes, checking outputs.
    Bench(bench::Args),
    /// Draw K sampled closed-loop rollouts (LASA) or chunks in a window, or headless to a PNG.
    View(view::Args),
}

fn main() {
    // Before any thread exists: silence Mesa's device-select layer on headless machines.
    nina_runtime::exec::wgsl::gpu::quiet_headless_vulkan();
    // A flag's value out of its range is one `error:` line and exit code 1 (flags::parse).
    let cli: Cli = flags::parse();
    let result: Result<()> = match cli.cmd {
        Cmd::Info(a) => info::run(a),
        Cmd::Infer(a) => infer::run(a),
        Cmd::Convert(a) => convert::run(a),
        Cmd::Card(a) => card::run(a),
        Cmd::Sample(a) => sample::run(a),
        Cmd::Bench(a) => bench::run(a),
        Cmd::Adapters(a) => adapters::run(a),
        Cmd::Serve(a) => serve::run(a),
        Cmd::View(a) => view::run(a),
    };
    // One line naming the problem (the context chain joined), exit code 1; usage errors (an unknown
    // flag, a missing argument) are clap's (exit code 2).
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
