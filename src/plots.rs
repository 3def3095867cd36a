//! PNG figures of a run, drawn from its per-cycle trace ([`TraceRow`]).
//!
//! [`plot_run`] draws one run like the paper's Figs. 6–7: total flow against
//! the pump limit, TCP speed, the scaling factor, the TCP path in the y–z plane
//! and the tracking error. [`plot_comparison`] draws a scaled and an unscaled
//! run side by side, like Figs. 9–10.
//!
//! Text is rendered with the DejaVu Sans font compiled into the binary
//! (`assets/DejaVuSans.ttf`, through plotters' `ab_glyph` feature), so drawing
//! needs no system fontconfig or freetype and looks the same on every machine.
//!
//! Traces are 1 ms per row, so a run is tens of thousands of rows. Curves are
//! decimated before drawing to at most a few thousand points: quantities whose
//! extremes matter (flows, tracking error, `s_dot`) keep the minimum and
//! maximum of every bucket, so a peak over the pump limit is never hidden;
//! the others (speeds, path progress, paths) keep the mean of every bucket.
//! Non-finite values break a curve instead of being drawn.

use std::error::Error as StdError;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{FontStyle, register_font};

use crate::trace::TraceRow;

/// The font every text of the figures is drawn with.
const FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
/// The family name the font is registered under (plotters' default family).
const FONT: &str = "sans-serif";

/// Figure size, px.
const WIDTH: u32 = 1000;
const HEIGHT: u32 = 500;
/// Supersampling: figures are drawn at `SS` times the size and box-filtered
/// down. This antialiases lines and hides plotters' `ab_glyph` glyph placement
/// (it drops each glyph's left bearing and truncates odd half sizes, so small
/// text looks unevenly spaced at 1×). All sizes below are final pixels.
const SS: u32 = 2;
/// Width of the legend column at the right of every figure, px.
const LEGEND_W: u32 = 240;
/// Curves are decimated to at most this many buckets.
const MAX_BUCKETS: usize = 2000;
/// Half-width of the central difference for speeds, rows (±10 ms at 1 ms):
/// suppresses encoder quantization noise.
const SPEED_HALF_WINDOW: usize = 10;

const TITLE_SIZE: u32 = 22;
const LABEL_SIZE: u32 = 15;
const DESC_SIZE: u32 = 17;
const LEGEND_SIZE: u32 = 16;
const NOTE_SIZE: u32 = 13;
/// Most tick labels on a time plot's axes.
const X_LABELS: usize = 12;
const Y_LABELS: usize = 8;

/// Final pixels to drawing pixels.
const fn px(v: u32) -> u32 {
    v * SS
}

/// Final pixels to drawing pixels, for coordinates.
const fn pxi(v: i32) -> i32 {
    v * SS as i32
}

const BLUE_C: RGBColor = RGBColor(31, 119, 180);
const LIGHT_BLUE_C: RGBColor = RGBColor(140, 190, 230);
const ORANGE_C: RGBColor = RGBColor(255, 127, 14);
const GREEN_C: RGBColor = RGBColor(44, 160, 44);
const RED_C: RGBColor = RGBColor(214, 39, 40);
const LIGHT_RED_C: RGBColor = RGBColor(245, 160, 150);
const DARK_C: RGBColor = RGBColor(30, 30, 30);
const GRAY_C: RGBColor = RGBColor(110, 110, 110);

/// Why a figure could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// A trace to plot has no rows.
    #[error("cannot plot {what}: the trace has no rows")]
    Empty {
        /// Which trace was empty ("run", "scaled run", "unscaled run").
        what: &'static str,
    },
    /// The path end given for normalizing `s` is not a positive finite number.
    #[error("cannot plot the run: path end end_s = {end_s} s is not a positive finite number")]
    InvalidEnd {
        /// The value given.
        end_s: f64,
    },
    /// The output directory could not be created.
    #[error("cannot create plot directory {}: {source}", path.display())]
    Io {
        /// The directory.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The embedded font could not be registered with plotters.
    #[error("cannot register the plot font: {0}")]
    Font(String),
    /// A figure's curves hold no finite point (a trace of a few rows, or
    /// of non-finite values only): it is not drawn.
    #[error("not drawn {}: {what}", path.display())]
    NothingToDraw {
        /// The PNG file not drawn.
        path: PathBuf,
        /// What had no finite point.
        what: &'static str,
    },
    /// Drawing or writing one figure failed (plotting backend error).
    #[error("cannot draw {}: {message}", path.display())]
    Draw {
        /// The PNG file being drawn.
        path: PathBuf,
        /// The backend's message.
        message: String,
    },
}

/// The figures [`plot_run`] wrote, and those it left out.
#[derive(Debug, Default)]
pub struct Figures {
    /// The files written, in [`plot_run`]'s order.
    pub written: Vec<PathBuf>,
    /// The figures not drawn because nothing in them was finite (a run of
    /// one row has no speed), each with why. A file of
    /// that name left from an earlier run is removed, so no figure of
    /// another run stands beside this one's.
    pub not_drawn: Vec<PlotError>,
}

/// Writes the figures of one run into `dir` (created if missing), in this
/// order:
///
/// 1. `flow.png`: total flow required at full speed (`s_dot = 1`), commanded
///    after scaling, delivered by the pump, and the pump limit, l/min.
/// 2. `tcp_speed.png`: measured TCP speed and reference speed, m/s, each from
///    a central difference over ±10 rows of the positions.
/// 3. `scaling.png`: `s_dot` and normalized path parameter `s / end_s`.
/// 4. `path_yz.png`: measured TCP path against the reference path in the y–z
///    plane, with equal axis scaling (`path_rz.png`, radius against height,
///    when the path leaves the plane x = 0: a slewing machine).
/// 5. `error.png`: tracking error, mm.
///
/// Every figure is titled with `label`. `end_s` is the path parameter at the
/// end of the path, s. A figure with no finite point is left out
/// ([`Figures::not_drawn`]): a run that ended after a few rows still gets
/// the others. Errors if `rows` is empty, `end_s` is not positive, or a
/// file cannot be written.
pub fn plot_run(
    dir: &Path,
    label: &str,
    rows: &[TraceRow],
    end_s: f64,
) -> Result<Figures, PlotError> {
    if rows.is_empty() {
        return Err(PlotError::Empty { what: "run" });
    }
    if !(end_s.is_finite() && end_s > 0.0) {
        return Err(PlotError::InvalidEnd { end_s });
    }
    prepare(dir)?;
    let mut figures = Figures::default();
    for drawn in [
        run_flow(dir, label, rows),
        run_tcp_speed(dir, label, rows),
        run_scaling(dir, label, rows, end_s),
        run_path_yz(dir, label, rows),
        run_error(dir, label, rows),
    ] {
        match drawn {
            Ok(path) => figures.written.push(path),
            Err(e @ PlotError::NothingToDraw { .. }) => {
                if let PlotError::NothingToDraw { path, .. } = &e {
                    // No figure of an earlier run beside this one's.
                    let _ = std::fs::remove_file(path);
                }
                figures.not_drawn.push(e);
            }
            Err(e) => return Err(e),
        }
    }
    Ok(figures)
}

/// The total-flow figure: required, delivered, commanded and the limit.
fn run_flow(dir: &Path, label: &str, rows: &[TraceRow]) -> Result<PathBuf, PlotError> {
    let path = dir.join("flow.png");
    let curves = vec![
        flow_curve(rows, "required (s_dot = 1)", RED_C, 2, |r| {
            r.flow_req_total_lpm
        }),
        // Delivered before commanded, so the commanded curve is on top.
        flow_curve(rows, "delivered by pump", GREEN_C, 2, |r| r.pump_flow_lpm),
        flow_curve(rows, "commanded", BLUE_C, 2, |r| r.flow_cmd_total_lpm),
        limit_curve(rows),
    ];
    time_plot(
        &path,
        &format!("{label}: total flow"),
        "total flow (l/min)",
        &curves,
        YScale::FromZero,
    )?;
    Ok(path)
}

/// The TCP-speed figure: measured against the reference.
fn run_tcp_speed(dir: &Path, label: &str, rows: &[TraceRow]) -> Result<PathBuf, PlotError> {
    let path = dir.join("tcp_speed.png");
    let tcp_v = speeds(rows, |r| r.tcp);
    let ref_v = speeds(rows, |r| r.reference);
    let curves = vec![
        Curve::new("TCP (measured)", BLUE_C, 2, Line::Solid, mean(&tcp_v))
            .note(peak_note(&tcp_v, "m/s", 3)),
        Curve::new("reference", DARK_C, 2, Line::Dashed, mean(&ref_v))
            .note(peak_note(&ref_v, "m/s", 3)),
    ];
    time_plot(
        &path,
        &format!("{label}: TCP speed"),
        "TCP speed (m/s)",
        &curves,
        YScale::FromZero,
    )?;
    Ok(path)
}

/// The scaling figure: `s_dot` and the normalized path parameter.
fn run_scaling(
    dir: &Path,
    label: &str,
    rows: &[TraceRow],
    end_s: f64,
) -> Result<PathBuf, PlotError> {
    let path = dir.join("scaling.png");
    let s_dot: Vec<(f64, f64)> = rows.iter().map(|r| (r.t_s, r.s_dot)).collect();
    let s_norm: Vec<(f64, f64)> = rows.iter().map(|r| (r.t_s, r.s / end_s)).collect();
    let min_s_dot = s_dot
        .iter()
        .map(|p| p.1)
        .filter(|v| v.is_finite())
        .reduce(f64::min);
    let curves = vec![
        Curve::new(
            "scaling factor s_dot",
            BLUE_C,
            2,
            Line::Solid,
            minmax(&s_dot),
        )
        .note(min_s_dot.map(|v| format!("min {v:.3}"))),
        Curve::new(
            "path progress s / end_s",
            ORANGE_C,
            2,
            Line::Solid,
            mean(&s_norm),
        )
        .note(Some(format!("end_s = {end_s:.2} s"))),
    ];
    time_plot(
        &path,
        &format!("{label}: trajectory scaling"),
        "s_dot, s / end_s (–)",
        &curves,
        YScale::ZeroToOne,
    )?;
    Ok(path)
}

/// The plane a path is drawn in: the y–z plane when it stays in a
/// vertical plane x = const (the X88's square), else radius from the base's
/// vertical axis against height — the boom's own plane at any slew (an
/// excavator's swing to the truck, a crane's slew).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SideView {
    /// (y, z).
    Yz,
    /// (√(x² + y²), z).
    RadiusHeight,
}

impl SideView {
    /// The view for a run whose reference is `rows`' (x within a millimetre
    /// throughout: the y–z plane).
    fn of(rows: &[TraceRow]) -> Self {
        let (lo, hi) = rows
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), r| {
                (lo.min(r.reference[0]), hi.max(r.reference[0]))
            });
        if hi - lo <= 1e-3 || rows.is_empty() {
            SideView::Yz
        } else {
            SideView::RadiusHeight
        }
    }

    /// The figure's file name for `stem` (`path`, `comparison_path`).
    fn file(self, stem: &str) -> String {
        match self {
            SideView::Yz => format!("{stem}_yz.png"),
            SideView::RadiusHeight => format!("{stem}_rz.png"),
        }
    }

    /// The plane, for a title.
    fn plane(self) -> &'static str {
        match self {
            SideView::Yz => "in the y–z plane",
            SideView::RadiusHeight => "radius against height (the boom's plane at any slew)",
        }
    }

    /// The horizontal axis' label.
    fn x_label(self) -> &'static str {
        match self {
            SideView::Yz => "y (m)",
            SideView::RadiusHeight => "radius from the base's z axis (m)",
        }
    }

    /// The (horizontal, vertical) coordinates of `p`.
    fn project(self, p: [f64; 3]) -> (f64, f64) {
        match self {
            SideView::Yz => (p[1], p[2]),
            SideView::RadiusHeight => (p[0].hypot(p[1]), p[2]),
        }
    }
}

/// The TCP path against the reference, in the run's [`SideView`].
fn run_path_yz(dir: &Path, label: &str, rows: &[TraceRow]) -> Result<PathBuf, PlotError> {
    let view = SideView::of(rows);
    let path = dir.join(view.file("path"));
    let curves = vec![
        Curve::new(
            "reference",
            DARK_C,
            2,
            Line::Dashed,
            side_path(view, rows, |r| r.reference),
        ),
        Curve::new(
            "TCP (measured)",
            BLUE_C,
            2,
            Line::Solid,
            side_path(view, rows, |r| r.tcp),
        ),
    ];
    side_plot(
        &path,
        &format!("{label}: TCP path {}", view.plane()),
        view,
        &curves,
    )?;
    Ok(path)
}

/// The tracking error against time, mm; a gap where the joint state was
/// invalid (its row holds the last valid values, not this cycle's), so
/// neither the curve nor its peak takes it. A run with no valid state at
/// all shows the rows' values (the last known), rather than no figure.
fn error_points(rows: &[TraceRow]) -> Vec<(f64, f64)> {
    let any_valid = rows.iter().any(|r| r.state_valid);
    rows.iter()
        .map(|r| {
            let shown = r.state_valid || !any_valid;
            (r.t_s, if shown { r.err_mm } else { f64::NAN })
        })
        .collect()
}

/// The tracking-error figure.
fn run_error(dir: &Path, label: &str, rows: &[TraceRow]) -> Result<PathBuf, PlotError> {
    let path = dir.join("error.png");
    let err = error_points(rows);
    let curves = vec![
        Curve::new(
            "tracking error |tcp − ref|",
            RED_C,
            2,
            Line::Solid,
            minmax(&err),
        )
        .note(peak_note(&err, "mm", 1)),
    ];
    time_plot(
        &path,
        &format!("{label}: tracking error"),
        "tracking error (mm)",
        &curves,
        YScale::FromZero,
    )?;
    Ok(path)
}

/// Writes the figures comparing a scaled and an unscaled run of the same path
/// into `dir` (created if missing) and returns their paths, in this order:
///
/// 1. `comparison_path_yz.png`: reference, scaled and unscaled TCP paths in the
///    y–z plane (like the paper's Fig. 9; `comparison_path_rz.png` for a
///    slewing path, as `path_rz.png`).
/// 2. `comparison_error.png`: both tracking errors over time (like Fig. 10).
/// 3. `comparison_flow.png`: required and commanded total flow of both runs
///    against the pump limit (the scaled run's `pump_limit_lpm`).
///
/// Errors if either trace is empty or a file cannot be written.
pub fn plot_comparison(
    dir: &Path,
    scaled: &[TraceRow],
    unscaled: &[TraceRow],
) -> Result<Vec<PathBuf>, PlotError> {
    if scaled.is_empty() {
        return Err(PlotError::Empty { what: "scaled run" });
    }
    if unscaled.is_empty() {
        return Err(PlotError::Empty {
            what: "unscaled run",
        });
    }
    prepare(dir)?;
    let mut out = Vec::with_capacity(3);

    let view = SideView::of(scaled);
    let path = dir.join(view.file("comparison_path"));
    let curves = vec![
        Curve::new(
            "reference",
            DARK_C,
            2,
            Line::Dashed,
            side_path(view, scaled, |r| r.reference),
        ),
        Curve::new(
            "unscaled TCP",
            RED_C,
            2,
            Line::Solid,
            side_path(view, unscaled, |r| r.tcp),
        ),
        Curve::new(
            "scaled TCP",
            BLUE_C,
            2,
            Line::Solid,
            side_path(view, scaled, |r| r.tcp),
        ),
    ];
    side_plot(
        &path,
        &format!("Scaled vs unscaled: TCP path {}", view.plane()),
        view,
        &curves,
    )?;
    out.push(path);

    let path = dir.join("comparison_error.png");
    let err_s = error_points(scaled);
    let err_u = error_points(unscaled);
    let curves = vec![
        Curve::new("unscaled", RED_C, 2, Line::Solid, minmax(&err_u))
            .note(peak_note(&err_u, "mm", 1)),
        Curve::new("scaled", BLUE_C, 2, Line::Solid, minmax(&err_s))
            .note(peak_note(&err_s, "mm", 1)),
    ];
    time_plot(
        &path,
        "Scaled vs unscaled: tracking error",
        "tracking error (mm)",
        &curves,
        YScale::FromZero,
    )?;
    out.push(path);

    let path = dir.join("comparison_flow.png");
    let curves = vec![
        flow_curve(unscaled, "unscaled: required", LIGHT_RED_C, 3, |r| {
            r.flow_req_total_lpm
        }),
        flow_curve(unscaled, "unscaled: commanded", RED_C, 2, |r| {
            r.flow_cmd_total_lpm
        }),
        flow_curve(
            scaled,
            "scaled: required (s_dot = 1)",
            LIGHT_BLUE_C,
            3,
            |r| r.flow_req_total_lpm,
        ),
        flow_curve(scaled, "scaled: commanded", BLUE_C, 2, |r| {
            r.flow_cmd_total_lpm
        }),
        limit_curve(scaled),
    ];
    time_plot(
        &path,
        "Scaled vs unscaled: total flow",
        "total flow (l/min)",
        &curves,
        YScale::FromZero,
    )?;
    out.push(path);

    Ok(out)
}

// ---------------------------------------------------------------------------
// Data preparation.

/// A curve's points, split where a non-finite value interrupts it.
type Segments = Vec<Vec<(f64, f64)>>;

/// How a curve is stroked.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Line {
    Solid,
    Dashed,
}

/// One curve of a figure, with its legend entry.
struct Curve {
    label: String,
    note: Option<String>,
    color: RGBColor,
    width: u32,
    line: Line,
    segments: Segments,
}

impl Curve {
    fn new(label: &str, color: RGBColor, width: u32, line: Line, segments: Segments) -> Self {
        Curve {
            label: label.to_string(),
            note: None,
            color,
            width,
            line,
            segments,
        }
    }

    /// A second, smaller legend line under the label.
    fn note(mut self, note: Option<String>) -> Self {
        self.note = note;
        self
    }
}

/// A total-flow curve over time, min/max decimated, its peak in the legend.
fn flow_curve(
    rows: &[TraceRow],
    label: &str,
    color: RGBColor,
    width: u32,
    value: impl Fn(&TraceRow) -> f64,
) -> Curve {
    let pts: Vec<(f64, f64)> = rows.iter().map(|r| (r.t_s, value(r))).collect();
    Curve::new(label, color, width, Line::Solid, minmax(&pts)).note(peak_note(&pts, "l/min", 1))
}

/// The pump limit over time, dashed.
fn limit_curve(rows: &[TraceRow]) -> Curve {
    let pts: Vec<(f64, f64)> = rows.iter().map(|r| (r.t_s, r.pump_limit_lpm)).collect();
    let lim = pts
        .iter()
        .map(|p| p.1)
        .filter(|v| v.is_finite())
        .reduce(f64::max);
    Curve::new("pump limit", DARK_C, 2, Line::Dashed, minmax(&pts))
        .note(lim.map(|v| format!("{v:.1} l/min")))
}

/// "peak X unit" of the finite values, if any.
fn peak_note(pts: &[(f64, f64)], unit: &str, decimals: usize) -> Option<String> {
    pts.iter()
        .map(|p| p.1)
        .filter(|v| v.is_finite())
        .reduce(f64::max)
        .map(|v| format!("peak {v:.decimals$} {unit}"))
}

/// Rows per decimation bucket for `n` points.
fn bucket_len(n: usize) -> usize {
    n.div_ceil(MAX_BUCKETS).max(1)
}

/// Decimates keeping, per bucket, the minimum and maximum sample in their
/// original order: extremes survive exactly. Non-finite points split segments.
fn minmax(pts: &[(f64, f64)]) -> Segments {
    let k = bucket_len(pts.len());
    let mut segs: Segments = Vec::new();
    let mut cur: Vec<(f64, f64)> = Vec::new();
    let mut bucket: Option<(usize, usize)> = None; // indices of min and max
    let mut count = 0;
    let flush = |cur: &mut Vec<(f64, f64)>, bucket: &mut Option<(usize, usize)>| {
        if let Some((lo, hi)) = bucket.take() {
            let (a, b) = if lo <= hi { (lo, hi) } else { (hi, lo) };
            cur.push(pts[a]);
            if b != a {
                cur.push(pts[b]);
            }
        }
    };
    for (i, &(x, y)) in pts.iter().enumerate() {
        if !(x.is_finite() && y.is_finite()) {
            flush(&mut cur, &mut bucket);
            count = 0;
            if !cur.is_empty() {
                segs.push(std::mem::take(&mut cur));
            }
            continue;
        }
        bucket = Some(match bucket {
            None => (i, i),
            Some((lo, hi)) => (
                if y < pts[lo].1 { i } else { lo },
                if y > pts[hi].1 { i } else { hi },
            ),
        });
        count += 1;
        if count == k {
            flush(&mut cur, &mut bucket);
            count = 0;
        }
    }
    flush(&mut cur, &mut bucket);
    if !cur.is_empty() {
        segs.push(cur);
    }
    segs
}

/// Decimates to the mean of every bucket, plus each segment's exact first and
/// last point. Averaging (rather than picking one sample per bucket) cannot
/// alias with the regular pattern that encoder quantization leaves in
/// differentiated positions. Non-finite points split segments.
fn mean(pts: &[(f64, f64)]) -> Segments {
    let k = bucket_len(pts.len());
    let mut segs: Segments = Vec::new();
    let mut cur: Vec<(f64, f64)> = Vec::new();
    let (mut sx, mut sy, mut count) = (0.0, 0.0, 0usize);
    let mut last: Option<(f64, f64)> = None;
    let close = |cur: &mut Vec<(f64, f64)>,
                 segs: &mut Segments,
                 sx: f64,
                 sy: f64,
                 count: usize,
                 last: Option<(f64, f64)>| {
        if count > 0 {
            cur.push((sx / count as f64, sy / count as f64));
        }
        if let Some(p) = last {
            cur.push(p);
        }
        if !cur.is_empty() {
            segs.push(std::mem::take(cur));
        }
    };
    for &(x, y) in pts {
        if !(x.is_finite() && y.is_finite()) {
            close(&mut cur, &mut segs, sx, sy, count, last.take());
            (sx, sy, count) = (0.0, 0.0, 0);
            continue;
        }
        if last.is_none() {
            cur.push((x, y));
        }
        last = Some((x, y));
        sx += x;
        sy += y;
        count += 1;
        if count == k {
            cur.push((sx / k as f64, sy / k as f64));
            (sx, sy, count) = (0.0, 0.0, 0);
        }
    }
    close(&mut cur, &mut segs, sx, sy, count, last);
    segs
}

/// A position over the rows in `view`'s plane, decimated.
fn side_path(view: SideView, rows: &[TraceRow], pos: impl Fn(&TraceRow) -> [f64; 3]) -> Segments {
    let pts: Vec<(f64, f64)> = rows.iter().map(|r| view.project(pos(r))).collect();
    mean(&pts)
}

/// Speed of a position over the rows, (t, |dp/dt|), from a central difference
/// over ±[`SPEED_HALF_WINDOW`] rows. Near the ends the window keeps its width
/// and shifts inwards, so the quantization noise does not grow there. NaN where
/// the time span is zero or a value is not finite.
fn speeds(rows: &[TraceRow], pos: impl Fn(&TraceRow) -> [f64; 3]) -> Vec<(f64, f64)> {
    let n = rows.len();
    let width = (2 * SPEED_HALF_WINDOW).min(n.saturating_sub(1));
    (0..n)
        .map(|i| {
            let lo = i.saturating_sub(SPEED_HALF_WINDOW).min(n - 1 - width);
            let hi = lo + width;
            let dt = rows[hi].t_s - rows[lo].t_s;
            let (a, b) = (pos(&rows[lo]), pos(&rows[hi]));
            let d = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2)).sqrt();
            let v = if dt > 0.0 && dt.is_finite() {
                d / dt
            } else {
                f64::NAN
            };
            (rows[i].t_s, v)
        })
        .collect()
}

/// Smallest and largest x and y over all curves' points, if any.
fn bounds(curves: &[Curve]) -> Option<((f64, f64), (f64, f64))> {
    let mut it = curves.iter().flat_map(|c| c.segments.iter().flatten());
    let &(x0, y0) = it.next()?;
    Some(
        it.fold(((x0, x0), (y0, y0)), |((xl, xh), (yl, yh)), &(x, y)| {
            ((xl.min(x), xh.max(x)), (yl.min(y), yh.max(y)))
        }),
    )
}

/// Widens a degenerate range so plotters gets `lo < hi`.
fn nonempty(lo: f64, hi: f64, min_span: f64) -> (f64, f64) {
    if hi - lo >= min_span {
        (lo, hi)
    } else {
        let mid = 0.5 * (lo + hi);
        (mid - 0.5 * min_span, mid + 0.5 * min_span)
    }
}

/// How the y range of a time plot is chosen.
#[derive(Clone, Copy, Debug, PartialEq)]
enum YScale {
    /// From 0 (or the data minimum, if negative) to a little above the maximum.
    FromZero,
    /// At least [0, 1], widened if the data leave it.
    ZeroToOne,
}

/// The y range of a time plot for data in `[lo, hi]`.
fn y_range(scale: YScale, lo: f64, hi: f64) -> (f64, f64) {
    let (lo, hi) = match scale {
        YScale::FromZero => (lo.min(0.0), hi.max(0.0)),
        YScale::ZeroToOne => (lo.min(0.0), hi.max(1.0)),
    };
    let span = hi - lo;
    if span > 0.0 {
        (lo, hi + 0.06 * span)
    } else {
        // An all-zero curve: a unit span rather than a degenerate one.
        (lo, lo + 1.0)
    }
}

// ---------------------------------------------------------------------------
// Drawing.

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
type DrawResult<T> = Result<T, Box<dyn StdError>>;

/// Registers the embedded font once per process.
fn ensure_font() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            register_font(FONT, FontStyle::Normal, FONT_BYTES)
                .map_err(|_| "assets/DejaVuSans.ttf is not a valid TrueType font".to_string())
        })
        .clone()
        .map_err(PlotError::Font)
}

/// Registers the font and creates the output directory.
fn prepare(dir: &Path) -> Result<(), PlotError> {
    ensure_font()?;
    std::fs::create_dir_all(dir).map_err(|source| PlotError::Io {
        path: dir.to_path_buf(),
        source,
    })
}

/// Runs one figure's drawing at `SS`× into memory, box-filters it down to
/// `WIDTH`×`HEIGHT` and writes the PNG, naming the file in any error.
fn figure(path: &Path, draw: impl FnOnce(&Area) -> DrawResult<()>) -> Result<(), PlotError> {
    figure_of_height(path, HEIGHT, draw)
}

/// [`figure`] of another height (`WIDTH` wide, final px).
fn figure_of_height(
    path: &Path,
    height: u32,
    draw: impl FnOnce(&Area) -> DrawResult<()>,
) -> Result<(), PlotError> {
    let fail = |e: Box<dyn StdError>| PlotError::Draw {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let (w, h) = (px(WIDTH), px(height));
    let mut big = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut big, (w, h)).into_drawing_area();
        draw(&root).map_err(fail)?;
        root.present().map_err(|e| fail(e.into()))?;
    }
    let small = downsample(&big, w as usize, SS as usize);
    write_png(path, WIDTH, height, &small)
}

/// Writes an 8-bit RGB image as PNG. The `png` crate directly rather than
/// plotters' `image`-based encoder: the same file, without building `image`'s
/// other codecs.
fn write_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), PlotError> {
    // Encoded in memory, then written in one call, so a full disk is an error
    // here rather than lost in a buffered writer's drop.
    let mut bytes = Vec::new();
    let mut encoder = png::Encoder::new(&mut bytes, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder
        .write_header()
        .and_then(|mut w| w.write_image_data(rgb).and_then(|()| w.finish()))
        .map_err(|e| PlotError::Draw {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    std::fs::write(path, bytes).map_err(|source| PlotError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Averages `k`×`k` blocks of an RGB image `w` pixels wide.
fn downsample(src: &[u8], w: usize, k: usize) -> Vec<u8> {
    let (sw, sh) = (w / k, src.len() / 3 / w / k);
    let mut dst = vec![0u8; sw * sh * 3];
    let n = (k * k) as u32;
    for y in 0..sh {
        for x in 0..sw {
            let mut acc = [0u32; 3];
            for dy in 0..k {
                let row = ((y * k + dy) * w + x * k) * 3;
                for px in src[row..row + 3 * k].chunks_exact(3) {
                    for (a, &v) in acc.iter_mut().zip(px) {
                        *a += u32::from(v);
                    }
                }
            }
            let o = (y * sw + x) * 3;
            for (d, a) in dst[o..o + 3].iter_mut().zip(acc) {
                *d = ((a + n / 2) / n) as u8;
            }
        }
    }
    dst
}

/// Title at the top; returns the chart area (left) and legend area (right).
fn layout<'a>(root: &Area<'a>, title: &str) -> DrawResult<(Area<'a>, Area<'a>)> {
    let body = root
        .margin(px(6), 0, 0, 0)
        .titled(title, (FONT, px(TITLE_SIZE)).into_font().color(&BLACK))?;
    Ok(body.split_horizontally(px(WIDTH - LEGEND_W)))
}

/// Draws the legend entries top-down in the legend column.
fn legend(area: &Area, curves: &[Curve]) -> DrawResult<()> {
    let x0 = pxi(10);
    let mut y = pxi(40);
    let text = (FONT, px(LEGEND_SIZE))
        .into_font()
        .color(&BLACK)
        .pos(Pos::new(HPos::Left, VPos::Center));
    let note = (FONT, px(NOTE_SIZE))
        .into_font()
        .color(&GRAY_C)
        .pos(Pos::new(HPos::Left, VPos::Center));
    for c in curves {
        let sample = [
            (f64::from(x0), f64::from(y)),
            (f64::from(x0 + pxi(32)), f64::from(y)),
        ];
        stroke(area, &sample, c)?;
        area.draw(&Text::new(c.label.clone(), (x0 + pxi(40), y), text.clone()))?;
        y += pxi(20);
        if let Some(n) = &c.note {
            area.draw(&Text::new(n.clone(), (x0 + pxi(40), y), note.clone()))?;
            y += pxi(18);
        }
        y += pxi(10);
    }
    Ok(())
}

/// Draws every curve's segments into the chart's plotting area. `root` is the
/// whole figure (backend coordinates).
fn draw_curves(
    root: &Area,
    chart: &ChartContext<'_, BitMapBackend<'_>, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    curves: &[Curve],
) -> DrawResult<()> {
    for c in curves {
        for seg in &c.segments {
            let pixels: Vec<(f64, f64)> = seg
                .iter()
                .map(|p| {
                    let (x, y) = chart.backend_coord(p);
                    (f64::from(x), f64::from(y))
                })
                .collect();
            stroke(root, &pixels, c)?;
        }
    }
    Ok(())
}

/// Dash and gap length of dashed curves, final px.
const DASH: (f64, f64) = (9.0, 5.0);

/// Strokes a polyline given in `area` pixels with the curve's width, colour
/// and dash pattern.
///
/// plotters fills a wide polyline as one polygon with mitred joins, which
/// sprays spikes and holes where a noisy curve reverses sharply (min/max
/// decimated flow and error curves do that all the time). Instead this draws
/// the 1-px polyline repeatedly, offset over a round brush: no joins at all.
fn stroke(area: &Area, pts: &[(f64, f64)], curve: &Curve) -> DrawResult<()> {
    let pieces = match curve.line {
        Line::Solid => vec![pts.to_vec()],
        Line::Dashed => dashes(pts, f64::from(px(1)) * DASH.0, f64::from(px(1)) * DASH.1),
    };
    let w = px(curve.width).max(1) as i32;
    let half = f64::from(w) / 2.0;
    let offsets: Vec<(i32, i32)> = (0..w)
        .flat_map(|i| (0..w).map(move |j| (i, j)))
        .filter(|&(i, j)| {
            let (cx, cy) = (f64::from(i) + 0.5 - half, f64::from(j) + 0.5 - half);
            cx * cx + cy * cy <= half * half
        })
        .map(|(i, j)| (i - w / 2, j - w / 2))
        .collect();
    let style = curve.color.stroke_width(1);
    for piece in &pieces {
        let mut line: Vec<(i32, i32)> = Vec::with_capacity(piece.len());
        for &(x, y) in piece {
            let p = (x.round() as i32, y.round() as i32);
            if line.last() != Some(&p) {
                line.push(p);
            }
        }
        if line.len() == 1 {
            line.push(line[0]);
        }
        for &(dx, dy) in &offsets {
            area.draw(&PathElement::new(
                line.iter()
                    .map(|&(x, y)| (x + dx, y + dy))
                    .collect::<Vec<_>>(),
                style,
            ))?;
        }
    }
    Ok(())
}

/// The "on" pieces of a polyline cut into dashes of length `on` with gaps of
/// length `off` (pixels), the pattern running on across vertices.
fn dashes(pts: &[(f64, f64)], on: f64, off: f64) -> Vec<Vec<(f64, f64)>> {
    let period = on + off;
    let mut pieces = Vec::new();
    let mut cur: Vec<(f64, f64)> = Vec::new();
    let mut phase = 0.0; // distance into the current period
    for w in pts.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        let at = |d: f64| {
            let f = if len > 0.0 { d / len } else { 0.0 };
            (a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1))
        };
        let mut d = 0.0;
        while d < len {
            let (boundary, drawing) = if phase < on {
                (on, true)
            } else {
                (period, false)
            };
            let step = (boundary - phase).min(len - d);
            if drawing {
                if cur.is_empty() {
                    cur.push(at(d));
                }
                cur.push(at(d + step));
            }
            d += step;
            phase += step;
            if phase >= boundary - 1e-9 {
                if drawing && !cur.is_empty() {
                    pieces.push(std::mem::take(&mut cur));
                }
                if phase >= period - 1e-9 {
                    phase = 0.0;
                }
            }
        }
    }
    if !cur.is_empty() {
        pieces.push(cur);
    }
    pieces
}

/// Tick label formatter for an axis spanning `span` with at most `labels`
/// labels: as many decimals as the tick step needs, the same on every label.
/// plotters picks steps of 1, 2 or 5 × 10^k, the smallest giving no more than
/// `labels` ticks; this finds the same step.
fn ticks(span: f64, labels: usize) -> impl Fn(&f64) -> String {
    let raw = span / labels.saturating_sub(1).max(1) as f64;
    let decimals = if raw.is_finite() && raw > 0.0 {
        let mag = 10f64.powf(raw.log10().floor());
        let step = [1.0, 2.0, 5.0, 10.0]
            .iter()
            .map(|m| m * mag)
            .find(|&st| st >= raw * (1.0 - 1e-9))
            .unwrap_or(10.0 * mag);
        (-(step.log10() + 1e-9).floor()).clamp(0.0, 9.0) as usize
    } else {
        1
    };
    move |v: &f64| {
        let s = format!("{v:.decimals$}");
        // "-0.0" reads badly.
        match s.strip_prefix('-') {
            Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_string(),
            _ => s,
        }
    }
}

/// `plan.png`: the flow-limited velocity curve `s_dot_max(s)` (capped at the
/// speed factor) and the time-optimal profile, against time along the profile.
pub fn plot_plan(
    path: &Path,
    t_s: &[f64],
    limit: &[f64],
    s_dot: &[f64],
    factor: f64,
) -> Result<PathBuf, PlotError> {
    if t_s.is_empty() {
        return Err(PlotError::Empty { what: "plan" });
    }
    if let Some(dir) = path.parent() {
        prepare(dir)?;
    }
    let pts = |v: &[f64]| -> Vec<(f64, f64)> {
        t_s.iter()
            .zip(v)
            .map(|(t, y)| (*t, y.min(factor * 1.2)))
            .collect()
    };
    let curves = vec![
        Curve::new(
            "flow-limited s_dot_max",
            GRAY_C,
            2,
            Line::Dashed,
            vec![pts(limit)],
        ),
        Curve::new(
            "time-optimal s_dot",
            BLUE_C,
            2,
            Line::Solid,
            vec![pts(s_dot)],
        ),
    ];
    time_plot(
        path,
        "Plan: flow-limited curve and minimum-time profile",
        "s_dot",
        &curves,
        YScale::ZeroToOne,
    )?;
    Ok(path.to_path_buf())
}

/// `s_dot_compare.png`: `s_dot` against time for several runs (and the
/// plan's optimum), as in the README's comparison.
pub fn plot_s_dot_compare(
    path: &Path,
    runs: &[(&str, Vec<(f64, f64)>)],
) -> Result<PathBuf, PlotError> {
    if runs.is_empty() {
        return Err(PlotError::Empty { what: "comparison" });
    }
    if let Some(dir) = path.parent() {
        prepare(dir)?;
    }
    let colors = [RED_C, BLUE_C, GREEN_C, DARK_C, ORANGE_C];
    let curves: Vec<Curve> = runs
        .iter()
        .enumerate()
        .map(|(i, (label, pts))| {
            let line = if label.starts_with("plan") {
                Line::Dashed
            } else {
                Line::Solid
            };
            Curve::new(label, colors[i % colors.len()], 2, line, vec![pts.clone()])
        })
        .collect();
    time_plot(
        path,
        "s_dot against time: pointwise (paper) vs look-ahead vs optimum",
        "s_dot",
        &curves,
        YScale::ZeroToOne,
    )?;
    Ok(path.to_path_buf())
}

/// A figure of curves over time.
fn time_plot(
    path: &Path,
    title: &str,
    y_desc: &str,
    curves: &[Curve],
    scale: YScale,
) -> Result<(), PlotError> {
    let Some(((x_lo, x_hi), (y_lo, y_hi))) = bounds(curves) else {
        return Err(PlotError::NothingToDraw {
            path: path.to_path_buf(),
            what: "no finite values to plot",
        });
    };
    let (x_lo, x_hi) = nonempty(x_lo, x_hi, 1e-3);
    let (y_lo, y_hi) = y_range(scale, y_lo, y_hi);
    figure(path, |root| {
        let (chart_area, legend_area) = layout(root, title)?;
        let mut chart = ChartBuilder::on(&chart_area)
            .margin(px(12))
            .x_label_area_size(px(48))
            .y_label_area_size(px(72))
            .build_cartesian_2d(x_lo..x_hi, y_lo..y_hi)?;
        let (fx, fy) = (ticks(x_hi - x_lo, X_LABELS), ticks(y_hi - y_lo, Y_LABELS));
        chart
            .configure_mesh()
            .x_desc("time (s)")
            .y_desc(y_desc)
            .x_labels(X_LABELS)
            .y_labels(Y_LABELS)
            .x_label_formatter(&fx)
            .y_label_formatter(&fy)
            .label_style((FONT, px(LABEL_SIZE)))
            .axis_desc_style((FONT, px(DESC_SIZE)))
            .bold_line_style(RGBColor(215, 215, 215))
            .light_line_style(RGBColor(242, 242, 242))
            .draw()?;
        draw_curves(root, &chart, curves)?;
        legend(&legend_area, curves)
    })
}

/// A figure of paths in the y–z plane, with equal scaling on both axes.
fn side_plot(path: &Path, title: &str, view: SideView, curves: &[Curve]) -> Result<(), PlotError> {
    let Some(((y_lo, y_hi), (z_lo, z_hi))) = bounds(curves) else {
        return Err(PlotError::NothingToDraw {
            path: path.to_path_buf(),
            what: "no finite positions to plot",
        });
    };
    figure(path, |root| {
        let (chart_area, legend_area) = layout(root, title)?;
        let build = |y: std::ops::Range<f64>, z: std::ops::Range<f64>| {
            ChartBuilder::on(&chart_area)
                .margin(px(12))
                .x_label_area_size(px(48))
                .y_label_area_size(px(72))
                .build_cartesian_2d(y, z)
        };
        // Building a chart without a caption draws nothing: measure the
        // plotting area first, then widen the ranges to one metre per pixel
        // ratio on both axes.
        let (w, h) = build(0.0..1.0, 0.0..1.0)?.plotting_area().dim_in_pixel();
        let (w, h) = (f64::from(w.max(1)), f64::from(h.max(1)));
        let span = (y_hi - y_lo).max(z_hi - z_lo).max(1e-3);
        let pad = 0.06 * span;
        let m_per_px = ((y_hi - y_lo + 2.0 * pad) / w).max((z_hi - z_lo + 2.0 * pad) / h);
        let (yc, zc) = (0.5 * (y_lo + y_hi), 0.5 * (z_lo + z_hi));
        let (hy, hz) = (0.5 * m_per_px * w, 0.5 * m_per_px * h);
        let mut chart = build(yc - hy..yc + hy, zc - hz..zc + hz)?;
        // About one label per 70 px, and the same step on both axes.
        let (nx, ny) = (
            (w / f64::from(px(70))) as usize,
            (h / f64::from(px(70))) as usize,
        );
        let (nx, ny) = (nx.max(2), ny.max(2));
        let step_y = 2.0 * hy / nx.saturating_sub(1).max(1) as f64;
        let step_z = 2.0 * hz / ny.saturating_sub(1).max(1) as f64;
        let (nx, ny) = if step_y > step_z {
            (nx, ((2.0 * hz / step_y) as usize + 1).max(2))
        } else {
            (((2.0 * hy / step_z) as usize + 1).max(2), ny)
        };
        let f = ticks(2.0 * hy, nx);
        chart
            .configure_mesh()
            .x_desc(view.x_label())
            .y_desc("z (m)")
            .x_labels(nx)
            .y_labels(ny)
            .x_label_formatter(&f)
            .y_label_formatter(&f)
            .label_style((FONT, px(LABEL_SIZE)))
            .axis_desc_style((FONT, px(DESC_SIZE)))
            .bold_line_style(RGBColor(215, 215, 215))
            .light_line_style(RGBColor(242, 242, 242))
            .draw()?;
        draw_curves(root, &chart, curves)?;
        // Mark where each path starts.
        for c in curves {
            if let Some(&p) = c.segments.first().and_then(|s| s.first()) {
                chart.draw_series(std::iter::once(Circle::new(p, px(4), c.color.filled())))?;
            }
        }
        legend(&legend_area, curves)?;
        let note = (FONT, px(NOTE_SIZE))
            .into_font()
            .color(&GRAY_C)
            .pos(Pos::new(HPos::Left, VPos::Center));
        let (_, lh) = legend_area.dim_in_pixel();
        legend_area.draw(&Text::new(
            "dots mark the start",
            (pxi(50), lh as i32 - pxi(50)),
            note.clone(),
        ))?;
        legend_area.draw(&Text::new(
            "equal scale on both axes",
            (pxi(50), lh as i32 - pxi(30)),
            note,
        ))?;
        Ok(())
    })
}

/// Height of `latency.png`, final px: its legend lists every histogram.
const LATENCY_HEIGHT: u32 = 680;
/// Stage colours of `latency.png`, in the chain's order; a stage's compute
/// time is solid, its input latency dashed in the same colour.
const STAGE_COLORS: [(&str, RGBColor); 4] = [
    ("sensing", BLUE_C),
    ("ik", GREEN_C),
    ("flow", ORANGE_C),
    ("valve", RGBColor(148, 103, 189)),
];
/// Colours of histograms of other stages (user stages), in turn.
const OTHER_COLORS: [RGBColor; 3] = [
    RGBColor(23, 190, 207),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
];

/// Deadlines missed over a run, for `latency.png`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Misses {
    /// Commands that missed their deadline.
    pub missed: u64,
    /// Control cycles of the run.
    pub cycles: u64,
}

/// `-log10(1 - q)`: the percentile axis of a latency distribution, where
/// 0 is the median's left end (0 %), 1 is 90 %, 2 is 99 %, 3 is 99.9 % …
fn percentile_x(q: f64) -> f64 {
    -(1.0 - q).max(1e-12).log10()
}

/// A histogram's percentile distribution as (percentile axis, log10 µs)
/// points, up to its largest value (the last quantile is capped at
/// `1 - 1/count`, where the axis would otherwise run to infinity).
fn distribution(hist: &hdrhistogram::Histogram<u64>) -> Vec<(f64, f64)> {
    let n = hist.len().max(1) as f64;
    let x_max = percentile_x(1.0 - 1.0 / n);
    let log_us = |ns: u64| (ns.max(1) as f64 / 1e3).log10();
    let mut pts: Vec<(f64, f64)> = hist
        .iter_quantiles(8)
        .map(|v| {
            (
                percentile_x(v.quantile_iterated_to()).min(x_max),
                log_us(v.value_iterated_to()),
            )
        })
        .collect();
    pts.insert(0, (0.0, log_us(hist.min())));
    pts.push((x_max, log_us(hist.max())));
    pts
}

/// `Some(k)` when `v` is the whole number `k`.
fn integral(v: f64) -> Option<i32> {
    ((v - v.round()).abs() < 1e-6).then(|| v.round() as i32)
}

/// The latency figure's x labels: at x = k, the percentile 1 − 10⁻ᵏ.
fn percentile_label(v: &f64) -> String {
    match integral(*v) {
        Some(0) => "0%".to_string(),
        Some(k) if k > 0 => {
            let pct = 100.0 * (1.0 - 10f64.powi(-k));
            format!("{pct:.prec$}%", prec = (k - 2).max(0) as usize)
        }
        _ => String::new(),
    }
}

/// The latency figure's y labels: at y = k, 10ᵏ µs.
fn log_us_label(v: &f64) -> String {
    match integral(*v) {
        Some(k) if k < 0 => format!("{:.prec$}", 10f64.powi(k), prec = (-k) as usize),
        Some(k) => format!("{:.0}", 10f64.powi(k)),
        None => String::new(),
    }
}

/// The colour, width and dash of each latency histogram's curve: the loop's
/// own two stand out, a stage's compute (solid) and input latency (dashed)
/// share its colour, an extra stage gets the next free one.
#[derive(Default)]
struct LatencyStyle {
    extra_stages: Vec<(String, RGBColor)>,
}

impl LatencyStyle {
    fn of(&mut self, name: &str) -> (RGBColor, u32, Line) {
        let stage = name
            .strip_prefix("compute_")
            .or_else(|| name.strip_prefix("input_latency_"));
        match (name, stage) {
            ("end_to_end", _) => (DARK_C, 3, Line::Solid),
            ("loop_lateness", _) => (RED_C, 3, Line::Solid),
            (_, Some(stage)) => {
                let line = if name.starts_with("compute_") {
                    Line::Solid
                } else {
                    Line::Dashed
                };
                (self.stage_color(stage), 2, line)
            }
            _ => (GRAY_C, 2, Line::Solid),
        }
    }

    fn stage_color(&mut self, stage: &str) -> RGBColor {
        if let Some((_, c)) = STAGE_COLORS.iter().find(|(s, _)| *s == stage) {
            return *c;
        }
        if let Some((_, c)) = self.extra_stages.iter().find(|(s, _)| s == stage) {
            return *c;
        }
        let c = OTHER_COLORS[self.extra_stages.len() % OTHER_COLORS.len()];
        self.extra_stages.push((stage.to_string(), c));
        c
    }
}

/// `latency.png`: every histogram's percentile distribution on log axes, as
/// HdrHistogram's plotter draws it (x: percentile, 0 % … 99.999 %; y: µs),
/// with the control period and, on it, the percentile beyond which commands
/// missed their deadline.
///
/// `hists` are (name, histogram in ns); a name `compute_<stage>` or
/// `input_latency_<stage>` gets its stage's colour. Errors if `hists` is
/// empty or all of them are, or the file cannot be written.
pub fn plot_latency(
    path: &Path,
    title: &str,
    hists: &[(String, hdrhistogram::Histogram<u64>)],
    period_s: f64,
    misses: Option<Misses>,
) -> Result<PathBuf, PlotError> {
    let hists: Vec<_> = hists.iter().filter(|(_, h)| !h.is_empty()).collect();
    if hists.is_empty() {
        return Err(PlotError::Empty {
            what: "latency histograms",
        });
    }
    if let Some(dir) = path.parent() {
        prepare(dir)?;
    }
    let period_us = period_s * 1e6;
    let mut style = LatencyStyle::default();
    let mut curves: Vec<Curve> = hists
        .iter()
        .map(|(name, hist)| {
            let (color, width, line) = style.of(name);
            let us = |q: f64| hist.value_at_quantile(q) as f64 / 1e3;
            Curve::new(name, color, width, line, vec![distribution(hist)]).note(Some(format!(
                "p99 {:.1} µs, max {:.1} µs",
                us(0.99),
                hist.max() as f64 / 1e3
            )))
        })
        .collect();
    let Some(((_, x_hi), (y_lo, y_hi))) = bounds(&curves) else {
        return Err(PlotError::NothingToDraw {
            path: path.to_path_buf(),
            what: "no finite values to plot",
        });
    };
    let x_hi = x_hi.ceil().max(3.0);
    let period_y = period_us.max(1e-3).log10();
    let (y_lo, y_hi) = (
        y_lo.min(period_y).floor(),
        (y_hi.max(period_y) + 0.3).ceil(),
    );
    let period_curve = Curve::new(
        &format!("period {period_us:.0} µs"),
        GRAY_C,
        2,
        Line::Dashed,
        vec![vec![(0.0, period_y), (x_hi, period_y)]],
    )
    .note(misses.map(|m| match m.missed {
        0 => format!("no deadline missed in {} cycles", m.cycles),
        n => format!("{n} missed of {} cycles (●)", m.cycles),
    }));
    // The percentile beyond which commands came late: missed/cycles of the
    // run lie to its right.
    let miss_x = misses
        .filter(|m| m.missed > 0 && m.cycles > 0)
        .map(|m| percentile_x(1.0 - (m.missed as f64 / m.cycles as f64).min(1.0)));
    curves.push(period_curve);
    figure_of_height(path, LATENCY_HEIGHT, |root| {
        let (chart_area, legend_area) = layout(root, title)?;
        let mut chart = ChartBuilder::on(&chart_area)
            .margin(px(12))
            .x_label_area_size(px(48))
            .y_label_area_size(px(72))
            .build_cartesian_2d(0.0..x_hi, y_lo..y_hi)?;
        chart
            .configure_mesh()
            .x_desc("percentile")
            .y_desc("latency (µs, log)")
            .x_labels(x_hi as usize + 1)
            .y_labels((y_hi - y_lo) as usize + 1)
            .x_label_formatter(&percentile_label)
            .y_label_formatter(&log_us_label)
            .label_style((FONT, px(LABEL_SIZE)))
            .axis_desc_style((FONT, px(DESC_SIZE)))
            .bold_line_style(RGBColor(215, 215, 215))
            .light_line_style(RGBColor(242, 242, 242))
            .draw()?;
        draw_curves(root, &chart, &curves)?;
        if let Some(x) = miss_x {
            let at = chart.backend_coord(&(x.min(x_hi), period_y));
            root.draw(&Circle::new(at, px(6), RED_C.filled()))?;
        }
        legend(&legend_area, &curves)
    })?;
    Ok(path.to_path_buf())
}

#[cfg(test)]
mod tests {
    use super::*;

    const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];

    /// A fresh directory under the system temp dir, removed on drop unless
    /// `FLOWBOUND_KEEP_PLOTS` is set (to look at the figures).
    struct TempDir(PathBuf);

    impl TempDir {
        fn new(name: &str) -> Self {
            let nanos = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos())
                .unwrap_or(0);
            let dir = std::env::temp_dir().join(format!(
                "flowbound-plots-{name}-{}-{nanos}",
                std::process::id()
            ));
            std::fs::create_dir_all(&dir).unwrap();
            TempDir(dir)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            if std::env::var_os("FLOWBOUND_KEEP_PLOTS").is_some() {
                eprintln!("plots kept in {}", self.0.display());
            } else {
                let _ = std::fs::remove_dir_all(&self.0);
            }
        }
    }

    /// The reference point on a 1 m square in the y–z plane at fraction
    /// `u` in [0, 1] of the way round.
    fn square(u: f64) -> [f64; 3] {
        let (y0, z0) = (3.0, 1.0);
        let e = 4.0 * u.clamp(0.0, 1.0);
        let (k, f) = ((e.floor() as usize).min(3), e - e.floor().min(3.0));
        let (y, z) = match k {
            0 => (f, 0.0),
            1 => (1.0, f),
            2 => (1.0 - f, 1.0),
            _ => (0.0, 1.0 - f),
        };
        [0.5, y0 + y, z0 + z]
    }

    /// `n` rows at 1 ms of a point going round the square, the TCP lagging a
    /// little and quantized to 1 mm; the flow demand peaks over the limit.
    fn trace(n: usize, scaled: bool) -> Vec<TraceRow> {
        let end_s = n as f64 * 1e-3;
        (0..n)
            .map(|i| {
                let t = i as f64 * 1e-3;
                let u = t / end_s;
                let req = 250.0 * (std::f64::consts::PI * 4.0 * u).sin().powi(2);
                let s_dot = if scaled && req > 120.0 {
                    120.0 / req
                } else {
                    1.0
                };
                let reference = square(u);
                let lag = if scaled { 0.01 } else { 0.04 };
                // Averaging two lagged points cuts the corners.
                let (a, b) = (square(u - lag), square(u - 2.0 * lag));
                let tcp = [0, 1, 2].map(|k| (500.0 * (a[k] + b[k])).round() / 1000.0);
                let err: f64 = (0..3)
                    .map(|k| (tcp[k] - reference[k]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                TraceRow {
                    tick: i as u64,
                    t_s: t,
                    s: t,
                    s_dot,
                    flow_req_total_lpm: req,
                    flow_cmd_total_lpm: req * s_dot,
                    pump_limit_lpm: 120.0,
                    pump_flow_lpm: (req * s_dot).min(118.0),
                    tcp,
                    reference,
                    err_mm: err * 1000.0,
                    state_valid: true,
                    ..Default::default()
                }
            })
            .collect()
    }

    fn assert_pngs(paths: &[PathBuf], dir: &Path, names: &[&str]) {
        assert_eq!(paths.len(), names.len());
        for (p, name) in paths.iter().zip(names) {
            assert_eq!(p, &dir.join(name));
            let bytes = std::fs::read(p).unwrap();
            assert!(bytes.len() > 1000, "{} is too small", p.display());
            assert_eq!(bytes[..8], PNG_SIGNATURE, "{} is not a PNG", p.display());
        }
    }

    #[test]
    fn plot_run_writes_five_pngs() {
        let dir = TempDir::new("run");
        let rows = trace(24_000, true);
        let t = std::time::Instant::now();
        let figures = plot_run(&dir.0, "synthetic run", &rows, 24.0).unwrap();
        eprintln!("plot_run: {:?}", t.elapsed());
        assert!(figures.not_drawn.is_empty(), "{:?}", figures.not_drawn);
        let paths = figures.written;
        assert_pngs(
            &paths,
            &dir.0,
            &[
                "flow.png",
                "tcp_speed.png",
                "scaling.png",
                "path_yz.png",
                "error.png",
            ],
        );
    }

    #[test]
    fn plot_comparison_writes_three_pngs() {
        let dir = TempDir::new("comparison");
        let paths = plot_comparison(&dir.0, &trace(5000, true), &trace(3500, false)).unwrap();
        assert_pngs(
            &paths,
            &dir.0,
            &[
                "comparison_path_yz.png",
                "comparison_error.png",
                "comparison_flow.png",
            ],
        );
    }

    #[test]
    fn a_slewing_path_is_drawn_radius_against_height() {
        // The synthetic square turned 40° about z: it leaves the plane x = 0.
        let (sin, cos) = 40f64.to_radians().sin_cos();
        let turn = |p: [f64; 3]| [-p[1] * sin, p[1] * cos, p[2]];
        let rows: Vec<TraceRow> = trace(5000, true)
            .into_iter()
            .map(|r| TraceRow {
                tcp: turn(r.tcp),
                reference: turn(r.reference),
                ..r
            })
            .collect();
        assert_eq!(SideView::of(&rows), SideView::RadiusHeight);
        assert_eq!(SideView::of(&trace(100, true)), SideView::Yz);
        // The boom's plane: the radius is the turned square's y.
        let (r, z) = SideView::RadiusHeight.project(turn([0.0, 4.5, -1.0]));
        assert!((r - 4.5).abs() < 1e-12 && z == -1.0);
        let dir = TempDir::new("slewing");
        let paths = plot_run(&dir.0, "slewing run", &rows, 5.0).unwrap().written;
        assert_eq!(paths[3], dir.0.join("path_rz.png"));
        let paths = plot_comparison(&dir.0, &rows, &rows).unwrap();
        assert_eq!(paths[0], dir.0.join("comparison_path_rz.png"));
    }

    #[test]
    fn empty_input_is_an_error() {
        let dir = TempDir::new("empty");
        let rows = trace(100, true);
        assert!(matches!(
            plot_run(&dir.0, "x", &[], 1.0),
            Err(PlotError::Empty { .. })
        ));
        assert!(matches!(
            plot_comparison(&dir.0, &[], &rows),
            Err(PlotError::Empty { .. })
        ));
        assert!(matches!(
            plot_comparison(&dir.0, &rows, &[]),
            Err(PlotError::Empty { .. })
        ));
        assert!(matches!(
            plot_run(&dir.0, "x", &rows, 0.0),
            Err(PlotError::InvalidEnd { .. })
        ));
        assert!(matches!(
            plot_run(&dir.0, "x", &rows, f64::NAN),
            Err(PlotError::InvalidEnd { .. })
        ));
    }

    #[test]
    fn degenerate_input_does_not_panic() {
        let dir = TempDir::new("degenerate");
        // One row, all zeros: nothing to differentiate, zero spans everywhere.
        let one = [TraceRow::default()];
        let _ = plot_run(&dir.0, "one row", &one, 1.0);
        // A run of one row (a launch stopped at its first frame): no speed,
        // the rest drawn, and no tcp_speed.png of an earlier run left.
        std::fs::write(dir.0.join("tcp_speed.png"), b"an earlier run's").unwrap();
        let first = trace(1, true);
        let figures = plot_run(&dir.0, "one row", &first, 1.0).unwrap();
        assert_eq!(figures.written.len(), 4, "{:?}", figures.written);
        match figures.not_drawn.as_slice() {
            [PlotError::NothingToDraw { path, .. }] => assert!(path.ends_with("tcp_speed.png")),
            other => panic!("expected tcp_speed.png alone not drawn, got {other:?}"),
        }
        assert!(!dir.0.join("tcp_speed.png").exists());
        let _ = plot_comparison(&dir.0, &one, &one);
        // Non-finite values in the middle of a trace break curves, not drawing.
        let mut rows = trace(500, false);
        rows[200].flow_req_total_lpm = f64::NAN;
        rows[250].tcp = [f64::INFINITY; 3];
        rows[300].err_mm = f64::NAN;
        // An invalid state's rows are a gap in the error, not its peak.
        for r in &mut rows[350..360] {
            r.state_valid = false;
            r.err_mm = 5000.0;
        }
        assert!(peak_note(&error_points(&rows), "mm", 1).is_some_and(|n| !n.contains("5000")));
        plot_run(&dir.0, "with gaps", &rows, 0.5).unwrap();
        let bad: Vec<TraceRow> = (0..10)
            .map(|_| TraceRow {
                t_s: f64::NAN,
                ..Default::default()
            })
            .collect();
        // No finite time: every figure over time left out, each named; the
        // path (positions at the origin) is still drawn.
        let figures = plot_run(&dir.0, "bad", &bad, 1.0).unwrap();
        assert_eq!(figures.written, [dir.0.join("path_yz.png")]);
        assert_eq!(figures.not_drawn.len(), 4);
        match &figures.not_drawn[0] {
            PlotError::NothingToDraw { path, .. } => assert!(path.ends_with("flow.png")),
            other => panic!("expected flow.png not drawn, got {other:?}"),
        }
    }

    #[test]
    fn decimation_keeps_extremes_and_splits_at_gaps() {
        let mut pts: Vec<(f64, f64)> = (0..20_000).map(|i| (i as f64, (i % 97) as f64)).collect();
        pts[12_345].1 = 1000.0;
        let segs = minmax(&pts);
        assert_eq!(segs.len(), 1);
        assert!(segs[0].len() <= 2 * MAX_BUCKETS);
        assert!(segs[0].contains(&(12_345.0, 1000.0)));
        assert!(segs[0].windows(2).all(|w| w[0].0 < w[1].0));
        pts[500].1 = f64::NAN;
        assert_eq!(minmax(&pts).len(), 2);
        let s = mean(&pts);
        assert_eq!(s.len(), 2);
        assert_eq!(s[1].first(), Some(&(501.0, (501 % 97) as f64)));
        assert_eq!(s[1].last(), Some(&(19_999.0, (19_999 % 97) as f64)));
        // A pattern with the bucket's period: sampling would alias it to a
        // constant at one phase; the mean is its average.
        let saw: Vec<(f64, f64)> = (0..20_000).map(|i| (i as f64, (i % 10) as f64)).collect();
        assert_eq!(bucket_len(saw.len()), 10);
        let m = mean(&saw);
        assert!(
            m[0][1..m[0].len() - 1]
                .iter()
                .all(|p| (p.1 - 4.5).abs() < 1e-12)
        );
    }

    #[test]
    fn dashes_follow_the_pattern_across_vertices() {
        // 100 px along x then 40 px down: 140 px, 10 periods of 9 + 5.
        let pieces = dashes(&[(0.0, 0.0), (100.0, 0.0), (100.0, 40.0)], 9.0, 5.0);
        assert_eq!(pieces.len(), 10);
        for p in &pieces {
            let len: f64 = p
                .windows(2)
                .map(|w| ((w[1].0 - w[0].0).powi(2) + (w[1].1 - w[0].1).powi(2)).sqrt())
                .sum();
            assert!((len - 9.0).abs() < 1e-6, "dash of {len} px");
        }
        // The dash over the corner bends with the path.
        assert!(pieces.iter().any(|p| p.contains(&(100.0, 0.0))));
    }

    #[test]
    fn speed_is_central_difference() {
        // 0.3 m/s along y, positions quantized to 1 mm: at most 1 mm / 20 ms off.
        let rows: Vec<TraceRow> = (0..200)
            .map(|i| {
                let t = i as f64 * 1e-3;
                let y = (0.3 * t * 1000.0).round() / 1000.0;
                TraceRow {
                    t_s: t,
                    tcp: [0.0, y, 0.0],
                    ..Default::default()
                }
            })
            .collect();
        let v = speeds(&rows, |r| r.tcp);
        for &(_, s) in &v {
            assert!((s - 0.3).abs() <= 0.05 + 1e-9, "speed {s}");
        }
        assert!(speeds(&rows[..1], |r| r.tcp)[0].1.is_nan());
    }

    #[test]
    fn latency_distribution_runs_along_the_percentile_axis() {
        assert_eq!(percentile_x(0.0), 0.0);
        assert!((percentile_x(0.99) - 2.0).abs() < 1e-9);
        let mut h = hdrhistogram::Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).unwrap();
        for v in 1..=10_000u64 {
            h.record(v * 100).unwrap();
        }
        let pts = distribution(&h);
        assert!(pts.windows(2).all(|w| w[0].0 <= w[1].0 && w[0].1 <= w[1].1));
        // Ends at the largest value (1 ms), at the last sample's percentile.
        let &(x, y) = pts.last().unwrap();
        assert!((x - 4.0).abs() < 1e-6 && (y - 3.0).abs() < 1e-3, "{x} {y}");

        let dir = TempDir::new("latency");
        let path = dir.0.join("latency.png");
        let misses = Some(Misses {
            missed: 3,
            cycles: 10_000,
        });
        let hists = vec![
            ("compute_ik".to_string(), h.clone()),
            ("input_latency_guard".to_string(), h),
        ];
        plot_latency(&path, "t", &hists, 1e-3, misses).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(bytes[..8], PNG_SIGNATURE);
        let empty = vec![(
            "end_to_end".to_string(),
            hdrhistogram::Histogram::<u64>::new(3).unwrap(),
        )];
        assert!(matches!(
            plot_latency(&path, "t", &empty, 1e-3, None),
            Err(PlotError::Empty { .. })
        ));
    }
}
