//! The table `nina bench` prints: one row per record, grouped by model and batch.

use super::records::{BenchFile, Record};

pub fn short(s: &str, n: usize) -> String {
    if s.chars().count() > n {
        format!("{}...", s.chars().take(n - 3).collect::<String>())
    } else {
        s.to_string()
    }
}

pub fn ok(r: &Record) -> bool {
    r.status == "ok"
}

/// A record's achieved GFLOP/s (its own flop count, or that of a record of the same model and batch:
/// a peer's or the browser's) and, for a CPU record on a machine whose peak at its thread count was
/// measured, its share of that peak.
pub fn achieved(f: &BenchFile, r: &Record) -> Option<(f64, Option<f64>)> {
    let gflop = if r.gflop > 0.0 {
        r.gflop
    } else {
        f.results
            .iter()
            .find(|o| o.gflop > 0.0 && o.model == r.model && o.batch == r.batch)?
            .gflop
    };
    if r.median_ms <= 0.0 {
        return None;
    }
    let rate = gflop / (r.median_ms / 1e3);
    let peak = f
        .fma_peak
        .iter()
        .find(|p| r.threads > 0 && p.threads == r.threads && p.machine == r.machine)
        .map(|p| 100.0 * rate / p.gflops);
    Some((rate, peak))
}

/// The Markdown report: every record, the fast paths' speed-up over burn op by op, and each NinA
/// model's speed-up over each diffusion preset on the same adapter.
pub fn table(f: &BenchFile) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "\nmachine: {} ({} cores, {}), nina {} ({} build)\n\n",
        f.machine.cpu,
        f.machine.cores,
        f.machine.os,
        f.versions["nina"].as_str().unwrap_or("?"),
        f.versions["profile"].as_str().unwrap_or("?")
    ));
    for p in &f.fma_peak {
        s.push_str(&format!(
            "FMA peak on {}: {:.1} GFLOP/s on {} thread{} ({})\n",
            p.machine,
            p.gflops,
            p.threads,
            if p.threads == 1 { "" } else { "s" },
            p.kernel
        ));
    }
    if !f.fma_peak.is_empty() {
        s.push('\n');
    }
    s.push_str("| model | path | adapter | api | batch | setup ms | first call ms | median ms | p10 ms | p90 ms | per sample us | GFLOP/s | % of FMA peak | dispatches | submissions | max abs diff | status |\n");
    s.push_str(
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|\n",
    );
    for r in &f.results {
        if !(ok(r) || r.status == "mismatch") {
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | | | | | | | | | | | | {} |\n",
                r.model, r.path, r.adapter, r.api, r.batch, r.status
            ));
            continue;
        }
        let (rate, share) = match achieved(f, r) {
            Some((g, p)) => (
                format!("{g:.1}"),
                p.map_or(String::new(), |p| format!("{p:.0}%")),
            ),
            None => (String::new(), String::new()),
        };
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.1} | {:.2} | {:.4} | {:.4} | {:.4} | {:.1} | {} | {} | {} | {} | {:.1e} | {} |\n",
            r.model, r.path, r.adapter, r.api, r.batch, r.setup_ms, r.first_call_ms, r.median_ms, r.p10_ms, r.p90_ms, r.per_sample_us, rate, share, r.dispatches, r.submissions, r.max_abs_diff, r.status
        ));
    }
    let same_place = |a: &Record, b: &Record| {
        a.adapter == b.adapter && a.api == b.api && a.machine == b.machine && a.batch == b.batch
    };
    let mut lines = Vec::new();
    for r in f.results.iter().filter(|r| ok(r)) {
        let base = match r.path.as_str() {
            "cpu" => "burn-ndarray",
            "wgsl" => "burn-wgpu",
            _ => continue,
        };
        if let Some(b) = f
            .results
            .iter()
            .find(|b| b.path == base && b.model == r.model && same_place(b, r) && ok(b))
        {
            lines.push(format!(
                "| {} | {} | {} {} | {} vs {} | {:.1}x |\n",
                r.model,
                r.batch,
                r.adapter,
                r.api,
                r.path,
                b.path,
                b.median_ms / r.median_ms
            ));
        }
    }
    if !lines.is_empty() {
        s.push_str("\nFast paths against burn op by op on the same adapter:\n\n| model | batch | adapter | paths | speed-up |\n|---|---:|---|---|---:|\n");
        lines.into_iter().for_each(|l| s.push_str(&l));
    }
    // NinA's best path on each adapter against each diffusion preset on the same adapter.
    let mut lines = Vec::new();
    for n in f
        .results
        .iter()
        .filter(|r| ok(r) && r.model.starts_with("nina"))
    {
        let best = f
            .results
            .iter()
            .filter(|b| ok(b) && b.model == n.model && same_place(b, n))
            .min_by(|a, b| a.median_ms.total_cmp(&b.median_ms));
        if best.map(|b| b.path != n.path).unwrap_or(true) {
            continue;
        }
        for d in f
            .results
            .iter()
            .filter(|d| ok(d) && d.model.starts_with("flower") && same_place(d, n))
        {
            lines.push(format!(
                "| {} ({}) | {} ({}) | {} {} | {} | {:.1}x |\n",
                n.model,
                n.path,
                d.model,
                d.path,
                n.adapter,
                n.api,
                n.batch,
                d.median_ms / n.median_ms
            ));
        }
    }
    if !lines.is_empty() {
        s.push_str("\nNinA against the diffusion baseline (4 Euler steps) on the same adapter, per chunk:\n\n| NinA | diffusion | adapter | batch | speed-up |\n|---|---|---|---:|---:|\n");
        lines.into_iter().for_each(|l| s.push_str(&l));
    }
    s
}
