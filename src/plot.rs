//! Figures as PNG: training curves from a run's `metrics.csv` (one panel per stage and
//! metric) and success rates with their 95% intervals from `results.json` files (the
//! RESULTS.md tables as a figure). Drawn on qphil's own pixel canvas; the text is the
//! public-domain 8x8 bitmap font of the `font8x8` crate, so no font file or font library is
//! needed (plotters would need font-kit and fontconfig, or a TTF bundled with the crate).

use std::path::Path;

use anyhow::{bail, Result};

use crate::eval::Report;

const WHITE: [u8; 3] = [255, 255, 255];
const INK: [u8; 3] = [30, 30, 36];
const AXIS: [u8; 3] = [90, 90, 100];
const GRID: [u8; 3] = [226, 226, 232];
/// Line colours (matplotlib's tab10 order).
pub const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [23, 190, 207],
];
/// Width of one character at text scale 1, pixels.
pub const CHAR_W: usize = 8;

/// An RGB pixel canvas, origin at the top left.
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    rgb: Vec<u8>,
}

impl Canvas {
    pub fn new(width: usize, height: usize) -> Canvas {
        Canvas { width, height, rgb: WHITE.repeat(width * height) }
    }

    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let k = (y * self.width + x) * 3;
        [self.rgb[k], self.rgb[k + 1], self.rgb[k + 2]]
    }

    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let k = (y as usize * self.width + x as usize) * 3;
            self.rgb[k..k + 3].copy_from_slice(&c);
        }
    }

    pub fn fill(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, c: [u8; 3]) {
        let (xa, xb) = (x0.min(x1).round() as i64, x0.max(x1).round() as i64);
        let (ya, yb) = (y0.min(y1).round() as i64, y0.max(y1).round() as i64);
        for y in ya..=yb {
            for x in xa..=xb {
                self.put(x, y, c);
            }
        }
    }

    /// A line `width` pixels wide.
    pub fn line(&mut self, a: (f64, f64), b: (f64, f64), width: f64, c: [u8; 3]) {
        let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
        let r = (width - 1.0) / 2.0;
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
            self.fill(x - r, y - r, x + r, y + r, c);
        }
    }

    pub fn dot(&mut self, (x, y): (f64, f64), radius: f64, c: [u8; 3]) {
        let r = radius.ceil() as i64;
        for dy in -r..=r {
            for dx in -r..=r {
                if ((dx * dx + dy * dy) as f64) <= radius * radius {
                    self.put(x.round() as i64 + dx, y.round() as i64 + dy, c);
                }
            }
        }
    }

    /// `text` with its top-left corner at (x, y), each glyph pixel `scale` pixels square;
    /// characters outside ASCII are drawn as `?`.
    pub fn text(&mut self, x: f64, y: f64, text: &str, scale: usize, c: [u8; 3]) {
        for (k, ch) in text.chars().enumerate() {
            let glyph = font8x8::legacy::BASIC_LEGACY[if ch.is_ascii() { ch as usize } else { '?' as usize }];
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        let px = x.round() as i64 + ((k * 8 + col) * scale) as i64;
                        let py = y.round() as i64 + (row * scale) as i64;
                        for sy in 0..scale as i64 {
                            for sx in 0..scale as i64 {
                                self.put(px + sx, py + sy, c);
                            }
                        }
                    }
                }
            }
        }
    }

    /// `text` drawn upward (rotated a quarter turn), its baseline's start at (x, y).
    pub fn text_up(&mut self, x: f64, y: f64, text: &str, c: [u8; 3]) {
        for (k, ch) in text.chars().enumerate() {
            let glyph = font8x8::legacy::BASIC_LEGACY[if ch.is_ascii() { ch as usize } else { '?' as usize }];
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        self.put(x.round() as i64 + row as i64, y.round() as i64 - (k * 8 + col) as i64, c);
                    }
                }
            }
        }
    }

    /// Writes the canvas as PNG, whole (temporary name, rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::render::save_png(path, self.width, self.height, &self.rgb)
    }
}

/// Text width in pixels at scale 1.
pub fn text_width(text: &str) -> f64 {
    (text.chars().count() * CHAR_W) as f64
}

/// Axis ticks: round numbers (1, 2 or 5 times a power of ten) covering [lo, hi], about
/// `target` of them.
pub fn ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

/// A number as a tick label: at most 4 significant digits, plain or with an exponent.
pub fn label(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if (1e-3..1e5).contains(&a) {
        let digits = (3 - a.log10().floor() as i64).clamp(0, 6) as usize;
        let s = format!("{v:.digits$}");
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        }
    } else {
        format!("{v:.1e}")
    }
}

/// The plot area of a panel and its data ranges.
struct Axes {
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
    xr: (f64, f64),
    yr: (f64, f64),
}

impl Axes {
    fn at(&self, x: f64, y: f64) -> (f64, f64) {
        let fx = (x - self.xr.0) / (self.xr.1 - self.xr.0).max(1e-300);
        let fy = (y - self.yr.0) / (self.yr.1 - self.yr.0).max(1e-300);
        (self.x0 + fx * (self.x1 - self.x0), self.y1 - fy * (self.y1 - self.y0))
    }

    /// Grid, ticks, tick labels and axis titles.
    fn draw(&self, c: &mut Canvas, x_title: &str, y_title: &str) {
        for t in ticks(self.yr.0, self.yr.1, 5) {
            let (_, y) = self.at(self.xr.0, t);
            c.line((self.x0, y), (self.x1, y), 1.0, GRID);
            let s = label(t);
            c.text(self.x0 - 4.0 - text_width(&s), y - 4.0, &s, 1, INK);
        }
        for t in ticks(self.xr.0, self.xr.1, 5) {
            let (x, _) = self.at(t, self.yr.0);
            c.line((x, self.y0), (x, self.y1), 1.0, GRID);
            let s = label(t);
            c.text(x - text_width(&s) / 2.0, self.y1 + 5.0, &s, 1, INK);
        }
        c.line((self.x0, self.y1), (self.x1, self.y1), 1.0, AXIS);
        c.line((self.x0, self.y0), (self.x0, self.y1), 1.0, AXIS);
        c.text((self.x0 + self.x1 - text_width(x_title)) / 2.0, self.y1 + 18.0, x_title, 1, INK);
        if !y_title.is_empty() {
            c.text_up(self.x0 - 58.0, (self.y0 + self.y1 + text_width(y_title)) / 2.0, y_title, INK);
        }
    }
}

/// One curve of a metrics figure: a stage's metric over its steps.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    pub stage: String,
    pub metric: String,
    pub points: Vec<(f64, f64)>,
}

/// The curves of a `metrics.csv` text, in first-seen order. A stage trained again (its
/// steps starting over, as after `--stage`) keeps only its last run. A row that does not
/// parse is an error naming its line.
pub fn read_metrics(text: &str, path: &str) -> Result<Vec<Series>> {
    if !qphil_data::metrics::has_header(text) {
        bail!("{path}: not a qphil metrics.csv (expected the header `stage,step,metric,value`)");
    }
    let mut series: Vec<Series> = Vec::new();
    for row in qphil_data::metrics::rows(text) {
        let r = match row {
            Ok(r) => r,
            Err((n, line)) => bail!("{path}: line {n}: expected `stage,step,metric,value`, found `{line}`"),
        };
        let s = match series.iter_mut().position(|s| s.stage == r.stage && s.metric == r.metric) {
            Some(k) => &mut series[k],
            None => {
                series.push(Series { stage: r.stage.into(), metric: r.metric.into(), points: Vec::new() });
                series.last_mut().unwrap()
            }
        };
        let step = r.step as f64;
        if s.points.last().is_some_and(|p| step <= p.0) {
            s.points.clear();
        }
        s.points.push((step, r.value));
    }
    Ok(series)
}

/// Training curves: one panel per series, three panels a row, each titled `stage: metric`,
/// the stage's colour, x the training step. Non-finite values are left out of a curve.
pub fn metrics_figure(series: &[Series], title: &str) -> Result<Canvas> {
    if series.is_empty() {
        bail!("no metrics to plot");
    }
    let (pw, ph, cols) = (420usize, 250usize, 3usize.min(series.len()));
    let rows = series.len().div_ceil(cols);
    let top = 30usize;
    let mut c = Canvas::new(pw * cols, top + ph * rows);
    c.text(10.0, 8.0, title, 2, INK);
    let mut stages: Vec<&str> = Vec::new();
    for (k, s) in series.iter().enumerate() {
        if !stages.contains(&s.stage.as_str()) {
            stages.push(&s.stage);
        }
        let colour = PALETTE[stages.iter().position(|t| *t == s.stage).unwrap() % PALETTE.len()];
        let (px, py) = ((k % cols * pw) as f64, (top + k / cols * ph) as f64);
        let pts: Vec<(f64, f64)> = s.points.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
        let head = format!("{}: {}", s.stage, s.metric);
        c.text(px + 70.0, py + 8.0, &head, 1, colour);
        let (mut ylo, mut yhi) =
            pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
        if pts.is_empty() {
            c.text(px + 70.0, py + 100.0, "no finite values", 1, AXIS);
            continue;
        }
        if yhi - ylo < 1e-12 * yhi.abs().max(1.0) {
            (ylo, yhi) = (ylo - 0.5 * ylo.abs().max(1.0), yhi + 0.5 * yhi.abs().max(1.0));
        }
        let pad = 0.05 * (yhi - ylo);
        let xmax = pts.iter().map(|p| p.0).fold(0.0f64, f64::max).max(1.0);
        let axes = Axes {
            x0: px + 70.0,
            y0: py + 24.0,
            x1: px + pw as f64 - 16.0,
            y1: py + ph as f64 - 40.0,
            xr: (0.0, xmax),
            yr: (ylo - pad, yhi + pad),
        };
        axes.draw(&mut c, "step", "");
        for w in pts.windows(2) {
            c.line(axes.at(w[0].0, w[0].1), axes.at(w[1].0, w[1].1), 2.0, colour);
        }
        if pts.len() == 1 {
            c.dot(axes.at(pts[0].0, pts[0].1), 3.0, colour);
        }
    }
    Ok(c)
}

/// One row of a success figure.
#[derive(Clone, Debug, PartialEq)]
pub struct SuccessRow {
    pub label: String,
    pub detail: String,
    pub rate: f64,
    pub ci95: [f64; 2],
}

impl SuccessRow {
    /// The row of a `results.json` (its label: `label`, or the file's name without `.json`).
    pub fn of_results(path: &Path, label: Option<&str>) -> Result<SuccessRow> {
        let report = Report::load(path)?;
        let stem = path.file_stem().map_or_else(|| path.display().to_string(), |s| s.to_string_lossy().into_owned());
        Ok(SuccessRow {
            label: label.map_or(stem, str::to_string),
            detail: format!("{}, {} episodes, {}", report.env, report.episodes.len(), report.tasks),
            rate: report.success_rate,
            ci95: report.success_ci95,
        })
    }
}

/// Success rates (%) with their 95% intervals, one row per run: a dot at the rate, a bar
/// over the interval, the figures written beside it.
pub fn success_figure(rows: &[SuccessRow], title: &str) -> Result<Canvas> {
    if rows.is_empty() {
        bail!("no results to plot");
    }
    let label_w = rows.iter().map(|r| text_width(&r.label).max(text_width(&r.detail))).fold(0.0, f64::max) + 20.0;
    let (plot_w, row_h) = (520.0, 34.0);
    let width = (label_w + plot_w + 230.0) as usize;
    let height = (70.0 + row_h * rows.len() as f64 + 50.0) as usize;
    let mut c = Canvas::new(width, height);
    c.text(10.0, 8.0, title, 2, INK);
    let axes = Axes {
        x0: label_w,
        y0: 40.0,
        x1: label_w + plot_w,
        y1: 40.0 + row_h * rows.len() as f64 + 20.0,
        xr: (0.0, 100.0),
        yr: (0.0, 1.0),
    };
    for t in ticks(0.0, 100.0, 10) {
        let (x, _) = axes.at(t, 0.0);
        c.line((x, axes.y0), (x, axes.y1), 1.0, GRID);
        let s = label(t);
        c.text(x - text_width(&s) / 2.0, axes.y1 + 5.0, &s, 1, INK);
    }
    c.line((axes.x0, axes.y1), (axes.x1, axes.y1), 1.0, AXIS);
    c.line((axes.x0, axes.y0), (axes.x0, axes.y1), 1.0, AXIS);
    let x_title = "success rate (%), 95% interval";
    c.text((axes.x0 + axes.x1 - text_width(x_title)) / 2.0, axes.y1 + 18.0, x_title, 1, INK);
    for (k, r) in rows.iter().enumerate() {
        let colour = PALETTE[k % PALETTE.len()];
        let y = axes.y0 + 20.0 + row_h * k as f64;
        c.text(10.0, y - 9.0, &r.label, 1, INK);
        c.text(10.0, y + 2.0, &r.detail, 1, AXIS);
        let (lo, hi) = (axes.at(100.0 * r.ci95[0], 0.0).0, axes.at(100.0 * r.ci95[1], 0.0).0);
        c.line((lo, y), (hi, y), 3.0, colour);
        c.line((lo, y - 5.0), (lo, y + 5.0), 2.0, colour);
        c.line((hi, y - 5.0), (hi, y + 5.0), 2.0, colour);
        c.dot((axes.at(100.0 * r.rate, 0.0).0, y), 5.0, colour);
        let figures = format!("{:.1}% [{:.1}, {:.1}]", 100.0 * r.rate, 100.0 * r.ci95[0], 100.0 * r.ci95[1]);
        c.text(axes.x1 + 12.0, y - 4.0, &figures, 1, INK);
    }
    Ok(c)
}

/// One point of a success curve: x (env steps, updates), the rate and its 95% interval.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SuccessPoint {
    pub x: f64,
    pub rate: f64,
    pub ci95: [f64; 2],
}

/// One run's success curve.
#[derive(Clone, Debug, PartialEq)]
pub struct SuccessSeries {
    pub label: String,
    pub points: Vec<SuccessPoint>,
}

impl SuccessSeries {
    /// The evaluations of a `qphil finetune` folder's `metrics.csv` (stage `finetune`:
    /// `eval/success`, `eval/ci_low`, `eval/ci_high` at each online env step count).
    pub fn of_finetune(dir: &Path, label: Option<&str>) -> Result<SuccessSeries> {
        let csv = dir.join("metrics.csv");
        let text = std::fs::read_to_string(&csv).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", csv.display()))?;
        let series = read_metrics(&text, &csv.display().to_string())?;
        let of = |metric: &str| series.iter().find(|s| s.stage == "finetune" && s.metric == metric);
        let (Some(rate), Some(lo), Some(hi)) = (of("eval/success"), of("eval/ci_low"), of("eval/ci_high")) else {
            bail!(
                "{}: no fine-tuning evaluations (stage `finetune`, `eval/success`): not a `qphil finetune` folder?",
                csv.display()
            );
        };
        let points = rate
            .points
            .iter()
            .map(|&(x, r)| {
                let at = |s: &Series| s.points.iter().find(|p| p.0 == x).map(|p| p.1);
                match (at(lo), at(hi)) {
                    (Some(l), Some(h)) => Ok(SuccessPoint { x, rate: r, ci95: [l, h] }),
                    _ => bail!("{}: the evaluation at step {x} has no interval", csv.display()),
                }
            })
            .collect::<Result<Vec<_>>>()?;
        let label = label.map_or_else(|| dir.display().to_string(), str::to_string);
        Ok(SuccessSeries { label, points })
    }
}

/// Success (%) against `x_title` from 0 to `x_max`, one curve per series in its colour: a
/// line through the rates, a bar over each point's 95% interval, and beside the plot the
/// series' label and its last point's figures. The y axis runs from a round figure below
/// the lowest interval to 100%.
pub fn success_curves(series: &[SuccessSeries], x_max: f64, x_title: &str, title: &str) -> Result<Canvas> {
    if series.iter().all(|s| s.points.is_empty()) {
        bail!("no evaluations to plot");
    }
    let legend_w =
        series.iter().map(|s| text_width(&s.label)).fold(text_width("100.0% [100.0, 100.0] at 1000000"), f64::max);
    let plot_w = 480.0;
    let width = (80.0 + plot_w + 24.0 + legend_w + 10.0).max(20.0 + 16.0 * title.chars().count() as f64);
    let mut c = Canvas::new(width as usize, 360);
    c.text(10.0, 8.0, title, 2, INK);
    let x_max = series.iter().flat_map(|s| &s.points).map(|p| p.x).fold(x_max, f64::max).max(1.0);
    // The y axis ends at 100% and starts at a multiple of 10 at least 10 below every interval.
    let lowest = series.iter().flat_map(|s| &s.points).map(|p| 100.0 * p.ci95[0]).fold(100.0, f64::min);
    let y_lo = (10.0 * (lowest / 10.0).floor() - 10.0).clamp(0.0, 80.0);
    let axes = Axes { x0: 80.0, y0: 40.0, x1: 80.0 + plot_w, y1: 310.0, xr: (0.0, x_max), yr: (y_lo, 100.0) };
    axes.draw(&mut c, x_title, "success (%)");
    for (k, s) in series.iter().enumerate() {
        let colour = PALETTE[k % PALETTE.len()];
        let at = |p: &SuccessPoint, v: f64| axes.at(p.x, 100.0 * v);
        for w in s.points.windows(2) {
            c.line(at(&w[0], w[0].rate), at(&w[1], w[1].rate), 2.0, colour);
        }
        for p in &s.points {
            let ((x, lo), (_, hi)) = (at(p, p.ci95[0]), at(p, p.ci95[1]));
            c.line((x, lo), (x, hi), 1.0, colour);
            c.line((x - 3.0, lo), (x + 3.0, lo), 1.0, colour);
            c.line((x - 3.0, hi), (x + 3.0, hi), 1.0, colour);
            c.dot(at(p, p.rate), 3.0, colour);
        }
        let y = axes.y0 + 4.0 + 30.0 * k as f64;
        c.text(axes.x1 + 24.0, y, &s.label, 1, colour);
        if let Some(last) = s.points.last() {
            let figures = format!(
                "{:.1}% [{:.1}, {:.1}] at {}",
                100.0 * last.rate,
                100.0 * last.ci95[0],
                100.0 * last.ci95[1],
                label(last.x)
            );
            c.text(axes.x1 + 24.0, y + 11.0, &figures, 1, INK);
        }
    }
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(ticks(0.0, 100.0, 10), (0..=10).map(|k| 10.0 * k as f64).collect::<Vec<_>>());
        assert_eq!(ticks(0.013, 0.087, 4), vec![0.02, 0.04, 0.06, 0.08]);
        assert_eq!(ticks(-3.0, 7.0, 5), vec![-2.0, 0.0, 2.0, 4.0, 6.0]);
    }

    #[test]
    fn a_success_curve_draws_its_points_and_refuses_none() {
        let p = |x: f64, rate: f64| SuccessPoint { x, rate, ci95: [rate - 0.05, rate + 0.05] };
        let runs = [
            SuccessSeries { label: "seed 0".into(), points: vec![p(0.0, 0.5), p(5e5, 0.9)] },
            SuccessSeries { label: "seed 1".into(), points: vec![p(0.0, 0.2)] },
        ];
        let c = success_curves(&runs, 1e6, "online env steps", "t").unwrap();
        let count = |colour: [u8; 3]| {
            (0..c.height)
                .flat_map(|y| (0..c.width).map(move |x| (x, y)))
                .filter(|&(x, y)| c.pixel(x, y) == colour)
                .count()
        };
        assert!(count(PALETTE[0]) > 100 && count(PALETTE[1]) > 20, "both curves are drawn");
        assert!(count(INK) > 100, "the axes are labelled");
        // The y axis starts at 0 (the lowest interval ends at 15%), so the first run's second
        // point (90% at x = 5e5) sits at the plot's middle, high up.
        let (x, y) = (80.0 + 480.0 * 0.5, 310.0 - 270.0 * 0.9);
        assert_eq!(c.pixel(x as usize, y as usize), PALETTE[0]);
        let empty = [SuccessSeries { label: "x".into(), points: vec![] }];
        assert!(success_curves(&empty, 1.0, "x", "t").is_err());
    }

    #[test]
    fn labels_are_short() {
        assert_eq!(label(0.25), "0.25");
        assert_eq!(label(6000.0), "6000");
        assert_eq!(label(1.5e7), "1.5e7");
        assert_eq!(label(0.0), "0");
    }

    #[test]
    fn metrics_keep_the_last_run_of_a_stage() {
        let csv = "stage,step,metric,value\na,1,x,1\na,2,x,2\nb,1,y,5\na,1,x,7\n";
        let s = read_metrics(csv, "m.csv").unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!(s[0].points, vec![(1.0, 7.0)]);
        let err = read_metrics("stage,step,metric,value\na,one,x,1\n", "m.csv").unwrap_err().to_string();
        assert!(err.contains("line 2"), "{err}");
    }

    #[test]
    fn text_draws_ink() {
        let mut c = Canvas::new(40, 10);
        c.text(0.0, 0.0, "Ab", 1, INK);
        let inked = (0..10).flat_map(|y| (0..40).map(move |x| (x, y))).filter(|&(x, y)| c.pixel(x, y) == INK).count();
        assert!(inked > 10, "{inked}");
    }
}
