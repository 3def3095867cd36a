//! Writing a simulation's results: `trace.csv`, `summary.json`, the plots, and
//! the side-by-side table printed at the end.

use std::fmt::Write as _;
use std::fs::{self, File};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::simulate::{Run, Summary};
use crate::trace;

/// Errors writing results.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// A file could not be written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: io::Error,
    },
    /// A plot could not be drawn.
    #[error(transparent)]
    Plot(#[from] crate::plots::PlotError),
    /// A histogram file of the run folder could not be read.
    #[error(transparent)]
    Hlog(#[from] flowbound_runtime::hist::HlogError),
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> ReportError + '_ {
    move |source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes `rows` as `path` in the trace CSV format.
pub fn write_trace(path: &Path, rows: &[trace::TraceRow]) -> Result<(), ReportError> {
    let file = File::create(path).map_err(io_err(path))?;
    let mut w = BufWriter::new(file);
    let joints = rows.first().map_or(0, |r| r.joints);
    trace::write_header(&mut w, joints).map_err(io_err(path))?;
    let mut line = trace::CsvLine::new();
    for row in rows {
        row.write_csv_with(&mut line, &mut w)
            .map_err(io_err(path))?;
    }
    w.flush().map_err(io_err(path))
}

/// Writes one run into `dir` (created if needed): `trace.csv`,
/// `summary.json` and the PNG plots. Returns the files written, and the
/// figures left out ([`crate::plots::Figures`]).
pub fn write_run(dir: &Path, run: &Run, end_s: f64) -> Result<crate::plots::Figures, ReportError> {
    fs::create_dir_all(dir).map_err(io_err(dir))?;
    let trace_path = dir.join("trace.csv");
    write_trace(&trace_path, &run.rows)?;
    let mut figures = write_summary_and_plots(dir, &run.summary, &run.rows, end_s)?;
    figures.written.insert(0, trace_path);
    Ok(figures)
}

/// Writes `summary.json` and the PNG plots of `rows` into `dir`: the files
/// written (`summary.json` first), and the figures left out.
pub fn write_summary_and_plots(
    dir: &Path,
    summary: &Summary,
    rows: &[trace::TraceRow],
    end_s: f64,
) -> Result<crate::plots::Figures, ReportError> {
    let summary_path = dir.join("summary.json");
    let json = serde_json::to_string_pretty(summary).expect("summary serializes");
    fs::write(&summary_path, json + "\n").map_err(io_err(&summary_path))?;
    let mut figures = crate::plots::plot_run(dir, &summary.mode, rows, end_s)?;
    figures.written.insert(0, summary_path);
    Ok(figures)
}

/// Warns on stderr of each figure left out (a run of one row).
pub fn warn_not_drawn(figures: &crate::plots::Figures, rows: usize) {
    for e in &figures.not_drawn {
        eprintln!("flowbound: warning: {e} (the trace has {rows} row(s))");
    }
}

/// The supply's line of a launch summary (none where the machine models
/// only a flow limit): the peak power and pressure, and the engine.
pub fn supply_line(s: &crate::simulate::SupplySummary) -> Option<String> {
    if !s.modelled {
        return None;
    }
    let engine = match (s.engine_stalled_at_s, s.min_engine_rpm) {
        (Some(t), _) => format!("  ENGINE STALLED at {t:.3} s: the pump gave no flow after it"),
        (None, Some(rpm)) => format!("  engine min {rpm:.0} rpm, no stall"),
        (None, None) => String::new(),
    };
    Some(format!(
        "supply: peak pump power {:.1} kW commanded, {:.1} kW delivered  peak pressure {:.1} bar{engine}",
        s.peak_power_kw, s.peak_delivered_power_kw, s.peak_pressure_bar
    ))
}

/// The side-by-side table of runs, one column per run.
pub fn side_by_side(summaries: &[&Summary]) -> String {
    let mut out = String::new();
    let _ = write!(out, "{:<34}", "");
    for s in summaries {
        let _ = write!(out, "{:>12}", s.mode);
    }
    out.push('\n');
    let mut line = |label: &str, f: &dyn Fn(&Summary) -> String| {
        let _ = write!(out, "{label:<34}");
        for s in summaries {
            let _ = write!(out, "{:>12}", f(s));
        }
        out.push('\n');
    };
    line("completion time (s)", &|s| {
        if s.completed {
            format!("{:.3}", s.completion_time_s)
        } else {
            "incomplete".into()
        }
    });
    line("peak required flow (l/min)", &|s| {
        format!("{:.1}", s.peak_required_lpm)
    });
    line("peak commanded flow (l/min)", &|s| {
        format!("{:.1}", s.peak_commanded_lpm)
    });
    line("peak delivered pump flow (l/min)", &|s| {
        format!("{:.1}", s.peak_pump_lpm)
    });
    line("max tracking error (mm)", &|s| {
        format!("{:.1}", s.max_err_mm)
    });
    if summaries.iter().any(|s| s.supply.modelled) {
        line("peak pump power, commanded (kW)", &|s| {
            format!("{:.1}", s.supply.peak_power_kw)
        });
        line("peak pump power, delivered (kW)", &|s| {
            format!("{:.1}", s.supply.peak_delivered_power_kw)
        });
        line("peak pump pressure (bar)", &|s| {
            format!("{:.1}", s.supply.peak_pressure_bar)
        });
        line(
            "engine",
            &|s| match (s.supply.engine_stalled_at_s, s.supply.min_engine_rpm) {
                (Some(t), _) => format!("STALLED {t:.3} s"),
                (None, Some(rpm)) => format!("min {rpm:.0} rpm"),
                (None, None) => "-".into(),
            },
        );
    }
    let n = summaries
        .iter()
        .map(|s| s.segments.len())
        .max()
        .unwrap_or(0);
    for k in 0..n {
        line(&format!("mean s_dot, segment {}", k + 1), &|s| {
            s.segments
                .get(k)
                .map(|g| format!("{:.3}", g.mean_s_dot))
                .unwrap_or_default()
        });
    }
    out
}

/// Writes `dir/latency.png` from the run folder's `.hlog` files (the
/// launcher's latency histograms, one per file, named by its stem): see
/// [`crate::plots::plot_latency`]. `None` when the folder has no `.hlog`
/// (a `simulate` run).
pub fn write_latency(
    dir: &Path,
    title: &str,
    period_s: f64,
    misses: Option<crate::plots::Misses>,
) -> Result<Option<PathBuf>, ReportError> {
    let mut files: Vec<PathBuf> = fs::read_dir(dir)
        .map_err(io_err(dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "hlog"))
        .collect();
    if files.is_empty() {
        return Ok(None);
    }
    files.sort();
    let mut hists = Vec::with_capacity(files.len());
    for f in &files {
        let name = f
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        hists.push((name, flowbound_runtime::hist::read_hlog(f)?));
    }
    // A run whose path never started recorded no latency: no figure.
    if hists.iter().all(|(_, h)| h.is_empty()) {
        return Ok(None);
    }
    let path = dir.join("latency.png");
    crate::plots::plot_latency(&path, title, &hists, period_s, misses)?;
    Ok(Some(path))
}
