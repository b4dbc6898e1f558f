//! The benchmark plot: median latency per chunk, one group per (machine, adapter, path), one bar per
//! model, log scale, one panel per batch size.

use crate::bench::records::Record;
use anyhow::{anyhow, Result};
use plotters::prelude::*;
use std::path::Path;

const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

fn group_label(r: &Record) -> String {
    let adapter = if r.adapter == "cpu" {
        "CPU".to_string()
    } else {
        format!("{} {}", short(&r.adapter), r.api)
    };
    if r.machine.is_empty() {
        format!("{} / {}", adapter, r.path)
    } else {
        format!("{}: {} / {}", r.machine, adapter, r.path)
    }
}

fn short(s: &str) -> String {
    s.split(['(', ','])
        .next()
        .unwrap_or(s)
        .trim()
        .chars()
        .take(18)
        .collect()
}

/// The plotted range of latencies, ms: a merged file may hold any finite value (1e308, 5e-324), which
/// is drawn at the nearer edge (its label keeps the value). Without the bound the axis of a range
/// such as [2.5e-324, inf) had no end of ticks and the plot never finished.
const PLOT_MIN_MS: f64 = 1e-6;
const PLOT_MAX_MS: f64 = 1e9;

/// Where a median is drawn: inside the plotted range.
fn drawn(ms: f64) -> f64 {
    ms.clamp(PLOT_MIN_MS, PLOT_MAX_MS)
}

/// A bar's label: the median as recorded, short whatever its size.
fn label(ms: f64) -> String {
    if !(1e-3..1e6).contains(&ms) {
        format!("{ms:.2e}")
    } else if ms < 1.0 {
        format!("{ms:.3}")
    } else {
        format!("{ms:.1}")
    }
}

/// Writes the plot of the successful records with a positive, finite median (others are skipped;
/// none at all is an error).
pub fn latency_svg(records: &[Record], path: &Path) -> Result<()> {
    let ok: Vec<&Record> = records
        .iter()
        .filter(|r| r.status == "ok" && r.median_ms > 0.0 && r.median_ms.is_finite())
        .collect();
    if ok.is_empty() {
        return Err(anyhow!("no successful records to plot"));
    }
    let mut batches: Vec<usize> = ok.iter().map(|r| r.batch).collect();
    batches.sort_unstable();
    batches.dedup();
    let mut models: Vec<String> = Vec::new();
    for r in &ok {
        if !models.contains(&r.model) {
            models.push(r.model.clone());
        }
    }
    let mut groups: Vec<String> = Vec::new();
    for r in &ok {
        let g = group_label(r);
        if !groups.contains(&g) {
            groups.push(g);
        }
    }
    let (w, ph) = (160 + 150 * groups.len() as u32, 420u32);
    let root = SVGBackend::new(path, (w.max(800), ph * batches.len() as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let panels = root.split_evenly((batches.len(), 1));
    let lo = ok
        .iter()
        .map(|r| drawn(r.median_ms))
        .fold(f64::MAX, f64::min)
        / 2.0;
    let hi = ok.iter().map(|r| drawn(r.median_ms)).fold(0.0, f64::max) * 2.0;
    for (panel, &batch) in panels.iter().zip(&batches) {
        let mut chart = ChartBuilder::on(panel)
            .caption(
                format!("median latency per chunk, batch {batch} (log scale)"),
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(60)
            .y_label_area_size(70)
            .build_cartesian_2d(0f64..groups.len() as f64, (lo..hi).log_scale())
            .map_err(|e| anyhow!("{e}"))?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(groups.len())
            .x_label_formatter(&|x| {
                let i = x.floor() as usize;
                if (x - x.floor() - 0.0).abs() < 1e-9 {
                    String::new()
                } else {
                    groups.get(i).cloned().unwrap_or_default()
                }
            })
            .y_desc("ms")
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
        let nb = models.len() as f64;
        for (mi, m) in models.iter().enumerate() {
            let colour = COLOURS[mi % COLOURS.len()];
            let bars = ok
                .iter()
                .filter(|r| &r.model == m && r.batch == batch)
                .filter_map(|r| {
                    let gi = groups.iter().position(|g| *g == group_label(r))? as f64;
                    let x0 = gi + 0.1 + 0.8 * mi as f64 / nb;
                    let x1 = x0 + 0.8 / nb;
                    Some(Rectangle::new(
                        [(x0, lo), (x1, drawn(r.median_ms))],
                        colour.filled(),
                    ))
                });
            let labels = ok
                .iter()
                .filter(|r| &r.model == m && r.batch == batch)
                .filter_map(|r| {
                    let gi = groups.iter().position(|g| *g == group_label(r))? as f64;
                    let x0 = gi + 0.1 + 0.8 * mi as f64 / nb;
                    Some(Text::new(
                        label(r.median_ms),
                        (x0, drawn(r.median_ms) * 1.15),
                        ("sans-serif", 10).into_font(),
                    ))
                });
            chart.draw_series(labels).map_err(|e| anyhow!("{e}"))?;
            chart
                .draw_series(bars)
                .map_err(|e| anyhow!("{e}"))?
                .label(m.clone())
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 10, y + 5)], colour.filled())
                });
        }
        // Group names under the bars.
        for (gi, g) in groups.iter().enumerate() {
            chart
                .draw_series(std::iter::once(Text::new(
                    g.clone(),
                    (gi as f64 + 0.05, lo),
                    ("sans-serif", 11).into_font(),
                )))
                .map_err(|e| anyhow!("{e}"))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperLeft)
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
    }
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}
