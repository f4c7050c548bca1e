//! The project's figures: line charts (learning curves with reference lines and interval bands), box
//! plots (returns per perturbation, with the training range shaded; one box per category, or grouped:
//! one box per series side by side at each category) and grids of small line charts (true vs predicted,
//! one panel per state dimension), each written as `<stem>.svg` and `<stem>.png`. This module owns the
//! layout (title, axes, ticks, a legend beside the plot), the colours, the bundled font and the
//! box-plot statistics; it reads no run files and computes nothing else: callers pass the numbers.
//!
//! One drawing routine per figure runs on plotters' SVG backend and on its RGB bitmap backend; the
//! bitmap is encoded in memory with `png`, and both files are written atomically
//! ([`crate::files::write_atomic`]) only after both renderings succeeded. Text in the bitmap is drawn
//! with the bundled DejaVu Sans (`assets/fonts/`, licence beside it) through ab_glyph, so neither
//! system fonts nor fontconfig are needed; the SVG names the family `sans-serif` and leaves the glyphs
//! to the viewer.
//!
//! Non-finite values are skipped (a line is broken where one was, as matplotlib does); a figure with
//! no finite data at all is an `Error::Input`, not an empty picture.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::coord::ranged1d::{KeyPointHint, NoDefaultFormatting, Ranged, ValueFormatter};
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{FontStyle, register_font};

use crate::{Error, Result};

/// One line with a marker at every finite point; a dense series (more than 60 points) is drawn as
/// the line alone, since markers that close would hide it and whatever it runs beside.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    /// Legend entry; series with equal labels share a colour and one entry.
    pub label: String,
    /// `(x, y)` in drawing order; points with a non-finite coordinate are skipped and break the line.
    pub points: Vec<(f64, f64)>,
}

/// A dashed horizontal reference line across the whole chart (e.g. the offline policy's score).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HLine {
    /// Legend entry.
    pub label: String,
    /// Height in the chart's y units; a non-finite one is not drawn.
    pub y: f64,
}

/// A shaded band around the series of the same label, in its colour (e.g. a 95 % interval of a
/// mean over seeds), drawn beneath the lines by [`banded_line_chart`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Band {
    /// The series it belongs to.
    pub label: String,
    /// `(x, low, high)` in drawing order; points with a non-finite coordinate are skipped and break
    /// the band.
    pub points: Vec<(f64, f64, f64)>,
}

/// A line chart: series and reference lines, with a legend to the right of the plot.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LineChart {
    /// Figure title (a panel's caption inside [`Panels`]).
    pub title: String,
    /// X axis label, units included, e.g. `environment steps`.
    pub x_label: String,
    /// Y axis label, units included.
    pub y_label: String,
    /// The lines.
    pub series: Vec<Series>,
    /// The reference lines.
    pub hlines: Vec<HLine>,
}

/// One box of a [`BoxPlot`]: one x category.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BoxGroup {
    /// The category's tick label, e.g. `0.75` for a mass ratio.
    pub label: String,
    /// The sample; non-finite values are skipped. An empty group leaves its slot empty.
    pub values: Vec<f64>,
}

/// A box plot with one box per category, in matplotlib's convention: the box spans Q1 to Q3, a line
/// marks the median, whiskers reach the most extreme values within 1.5·IQR of the box, and values
/// beyond them are drawn as outlier points (see [`box_stats`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BoxPlot {
    /// Figure title.
    pub title: String,
    /// X axis label, e.g. `mass ratio`.
    pub x_label: String,
    /// Y axis label, units included.
    pub y_label: String,
    /// The categories, left to right.
    pub groups: Vec<BoxGroup>,
    /// Legend entry for the boxes, e.g. `ReLCE (10 seeds)`.
    pub series_label: String,
    /// Groups inside the training (in-distribution) range, drawn on a shaded band with the legend entry
    /// "in-distribution range". Must be a non-empty range within `groups`.
    pub marked: Option<Range<usize>>,
}

/// One series of a [`GroupedBoxPlot`] (e.g. one policy or method): a sample per category.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BoxSeries {
    /// Legend entry; its boxes share one colour.
    pub label: String,
    /// `samples[i]`: the values at category `i`; non-finite values are skipped, and a missing or
    /// empty sample leaves no box there.
    pub samples: Vec<Vec<f64>>,
}

/// A grouped box plot: at each category, one box per series side by side (series order, left to
/// right), each in its series' colour, with the statistics and legend of [`BoxPlot`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GroupedBoxPlot {
    /// Figure title.
    pub title: String,
    /// X axis label, e.g. `mass ratio`.
    pub x_label: String,
    /// Y axis label, units included.
    pub y_label: String,
    /// The categories' tick labels, left to right, e.g. `0.75` for a mass ratio.
    pub categories: Vec<String>,
    /// The series, one box each per category.
    pub series: Vec<BoxSeries>,
    /// Categories inside the training (in-distribution) range, drawn on a shaded band with the
    /// legend entry "in-distribution range". Must be a non-empty range within `categories`.
    pub marked: Option<Range<usize>>,
}

/// A grid of small line charts under one title, `columns` wide, with one legend for all panels (a
/// label has the same colour in every panel).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Panels {
    /// Figure title.
    pub title: String,
    /// Panels per row (at least 1; more than there are panels means one row).
    pub columns: usize,
    /// The panels, row by row; each one's `title` is its caption.
    pub panels: Vec<LineChart>,
}

/// Box-plot statistics of one sample, matplotlib's `boxplot_stats` with `whis = 1.5`.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxStats {
    /// Number of finite values the statistics are of.
    pub n: usize,
    /// First quartile ([`quantile`] 0.25).
    pub q1: f64,
    /// Median.
    pub median: f64,
    /// Third quartile.
    pub q3: f64,
    /// Lower whisker: the smallest value ≥ Q1 − 1.5·IQR, or Q1 if that lies inside the box.
    pub whisker_low: f64,
    /// Upper whisker: the largest value ≤ Q3 + 1.5·IQR, or Q3 if that lies inside the box.
    pub whisker_high: f64,
    /// Values beyond the whiskers, ascending.
    pub outliers: Vec<f64>,
}

/// The `q`-quantile (0 ≤ q ≤ 1) of ascending `sorted` values by linear interpolation between the two
/// nearest ranks, numpy's default (`method="linear"`): with h = (n − 1)·q, the value
/// `x[⌊h⌋] + (h − ⌊h⌋)·(x[⌊h⌋ + 1] − x[⌊h⌋])`. `None` for no values or `q` outside [0, 1].
pub fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() || !(0.0..=1.0).contains(&q) {
        return None;
    }
    let h = (sorted.len() - 1) as f64 * q;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    Some(sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo]))
}

/// Box-plot statistics of the finite values among `values`; `None` when there are none.
pub fn box_stats(values: &[f64]) -> Option<BoxStats> {
    let mut x: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    x.sort_by(f64::total_cmp);
    let (q1, median, q3) = (quantile(&x, 0.25)?, quantile(&x, 0.5)?, quantile(&x, 0.75)?);
    let iqr = q3 - q1;
    let (low_fence, high_fence) = (q1 - 1.5 * iqr, q3 + 1.5 * iqr);
    // As matplotlib: a whisker never ends inside the box, even when no value lies between the box
    // and the fence.
    let whisker_low = x.iter().copied().find(|&v| v >= low_fence).filter(|&v| v <= q1).unwrap_or(q1);
    let whisker_high = x.iter().rev().copied().find(|&v| v <= high_fence).filter(|&v| v >= q3).unwrap_or(q3);
    let outliers = x.iter().copied().filter(|&v| v < whisker_low || v > whisker_high).collect();
    Some(BoxStats { n: x.len(), q1, median, q3, whisker_low, whisker_high, outliers })
}

/// Draws `chart` into `<stem>.svg` and `<stem>.png` (the directory is created if missing); returns the
/// two paths. An `Error::Input` when no series has a finite point.
pub fn line_chart(stem: &Path, chart: &LineChart) -> Result<[PathBuf; 2]> {
    banded_line_chart(stem, chart, &[])
}

/// [`line_chart`] with shaded `bands` beneath the series (the y axis spans them too).
pub fn banded_line_chart(stem: &Path, chart: &LineChart, bands: &[Band]) -> Result<[PathBuf; 2]> {
    let colours = Colours::of(std::slice::from_ref(chart));
    if colours.series.is_empty() {
        return Err(no_data(stem, &format!("line chart \"{}\": no series has a finite point", chart.title)));
    }
    let ranges = chart_ranges(stem, chart, bands)?;
    let legend = Legend::new(stem, colours.entries())?;
    let size = (SINGLE_PLOT.0 + legend.width, SINGLE_PLOT.1);
    write_figure(stem, size, &LineFigure { chart, bands, ranges, colours, legend })
}

/// Draws `plot` into `<stem>.svg` and `<stem>.png` (the directory is created if missing); returns the
/// two paths: the [`GroupedBoxPlot`] of one series. An `Error::Input` when no group has a finite value
/// or `marked` is not a non-empty range within the groups.
pub fn box_plot(stem: &Path, plot: &BoxPlot) -> Result<[PathBuf; 2]> {
    let grouped = GroupedBoxPlot {
        title: plot.title.clone(),
        x_label: plot.x_label.clone(),
        y_label: plot.y_label.clone(),
        categories: plot.groups.iter().map(|g| g.label.clone()).collect(),
        series: vec![BoxSeries {
            label: plot.series_label.clone(),
            samples: plot.groups.iter().map(|g| g.values.clone()).collect(),
        }],
        marked: plot.marked.clone(),
    };
    grouped_box_plot(stem, &grouped)
}

/// Draws `plot` into `<stem>.svg` and `<stem>.png` (the directory is created if missing); returns the
/// two paths. An `Error::Input` when no series has a finite value, a series has more samples than
/// there are categories, or `marked` is not a non-empty range within the categories.
pub fn grouped_box_plot(stem: &Path, plot: &GroupedBoxPlot) -> Result<[PathBuf; 2]> {
    let n = plot.categories.len();
    let bad = |what: String| Error::Input(format!("plot `{}`: box plot \"{}\": {what}", stem.display(), plot.title));
    if let Some(s) = plot.series.iter().find(|s| s.samples.len() > n) {
        return Err(bad(format!("series \"{}\" has {} samples for {n} categories", s.label, s.samples.len())));
    }
    // stats[j][i]: series j at category i.
    let stats: Vec<Vec<Option<BoxStats>>> =
        plot.series.iter().map(|s| (0..n).map(|i| s.samples.get(i).and_then(|v| box_stats(v))).collect()).collect();
    let all = stats
        .iter()
        .flatten()
        .flatten()
        .flat_map(|s| [s.whisker_low, s.whisker_high].into_iter().chain(s.outliers.clone()));
    let Some(y_extent) = extent(all) else {
        return Err(no_data(stem, &format!("box plot \"{}\": no group has a finite value", plot.title)));
    };
    if let Some(m) = &plot.marked
        && (m.start >= m.end || m.end > n)
    {
        return Err(bad(format!(
            "marked range {}..{} must be non-empty and within the {n} groups (0..{n})",
            m.start, m.end
        )));
    }
    let mut entries: Vec<(String, Swatch)> =
        plot.series.iter().enumerate().map(|(j, s)| (s.label.clone(), Swatch::Box(box_colour(j)))).collect();
    entries.push(("median".into(), Swatch::Median));
    if plot.marked.is_some() {
        entries.push(("in-distribution range".into(), Swatch::Band));
    }
    if stats.iter().flatten().flatten().any(|s| !s.outliers.is_empty()) {
        // In the series' colour when there is one series, neutral when several share the entry.
        let c = if plot.series.len() == 1 { box_colour(0) } else { MUTED };
        entries.push(("outlier (beyond 1.5·IQR)".into(), Swatch::Outlier(c)));
    }
    let legend = Legend::new(stem, entries)?;
    // A category's slot widens with its boxes: one box keeps BOX_SLOT, each further one adds 60 %.
    let k = plot.series.len().max(1) as u64;
    let slot = u64::from(BOX_SLOT) * (5 + 3 * (k - 1)) / 5;
    let plot_w = (slot * n as u64 + 200).max(u64::from(SINGLE_PLOT.0) * 3 / 4);
    let size = figure_size(stem, plot_w + u64::from(legend.width), u64::from(SINGLE_PLOT.1), || {
        format!("{n} groups; split them over several box plots")
    })?;
    let y = padded(stem, y_extent)?;
    write_figure(stem, size, &BoxFigure { plot, stats, y, legend })
}

/// Draws the panel grid into `<stem>.svg` and `<stem>.png` (the directory is created if missing);
/// returns the two paths. An `Error::Input` for no panels, zero columns, a grid too large to draw, or
/// when no panel has a finite point. A panel without one shows "no finite data".
pub fn panels(stem: &Path, p: &Panels) -> Result<[PathBuf; 2]> {
    let bad = |what: String| Error::Input(format!("plot `{}`: panels \"{}\": {what}", stem.display(), p.title));
    if p.panels.is_empty() {
        return Err(bad("no panels to draw".into()));
    }
    if p.columns == 0 {
        return Err(bad("`columns` is 0; give at least 1".into()));
    }
    let colours = Colours::of(&p.panels);
    if colours.series.is_empty() {
        return Err(no_data(stem, &format!("panels \"{}\": no panel has a finite point", p.title)));
    }
    let columns = p.columns.min(p.panels.len());
    let rows = p.panels.len().div_ceil(columns);
    let ranges = p.panels.iter().map(|c| chart_ranges(stem, c, &[])).collect::<Result<Vec<_>>>()?;
    let legend = Legend::new(stem, colours.entries())?;
    let w = columns as u64 * u64::from(PANEL_CELL.0) + u64::from(legend.width);
    let h = u64::from(TITLE_HEIGHT) + rows as u64 * u64::from(PANEL_CELL.1);
    let size = figure_size(stem, w, h, || {
        format!("{} panels in {columns} columns; use more columns or split them over several figures", p.panels.len())
    })?;
    write_figure(stem, size, &PanelsFigure { panels: p, rows, columns, ranges, colours, legend })
}

// ---------------------------------------------------------------------------
// Look: sizes in pixels (the PNG is drawn at 1:1), fonts, colours.
// ---------------------------------------------------------------------------

/// The family the bundled font is registered under; the SVG's text elements name it too.
const FONT: &str = "sans-serif";
const FONT_BYTES: &[u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");
const TITLE_SIZE: f64 = 30.0;
/// Height of the strip at the top that the figure title is centred in.
const TITLE_HEIGHT: u32 = 50;
/// Plot size (without the legend) of a line chart or box plot.
const SINGLE_PLOT: (u32, u32) = (1000, 640);
/// Width of one box plot category.
const BOX_SLOT: u32 = 90;
/// Half a box's width, in categories (1 apart).
const BOX_HALF_WIDTH: f64 = 0.3;
/// Size of one cell of a panel grid.
const PANEL_CELL: (u32, u32) = (480, 340);
/// Largest figure drawn (a bitmap of this many pixels takes 3 bytes each).
const MAX_PIXELS: u64 = 40_000_000;

/// Text sizes and margins of one chart: a full-size one or a panel.
struct ChartStyle {
    caption: f64,
    desc: f64,
    tick: f64,
    margin: u32,
    x_area: u32,
    y_area: u32,
    labels: usize,
    marker: u32,
}

const SINGLE: ChartStyle =
    ChartStyle { caption: 0.0, desc: 22.0, tick: 18.0, margin: 16, x_area: 70, y_area: 110, labels: 10, marker: 4 };
const PANEL: ChartStyle =
    ChartStyle { caption: 20.0, desc: 17.0, tick: 14.0, margin: 10, x_area: 52, y_area: 84, labels: 6, marker: 3 };

/// Series with more points than this are drawn without markers.
const DENSE_SERIES: usize = 60;

/// matplotlib's `tab10`: distinct, familiar, and told apart by most colour-blind readers.
const PALETTE: [RGBColor; 10] = [
    RGBColor(0x1f, 0x77, 0xb4),
    RGBColor(0xff, 0x7f, 0x0e),
    RGBColor(0x2c, 0xa0, 0x2c),
    RGBColor(0xd6, 0x27, 0x28),
    RGBColor(0x94, 0x67, 0xbd),
    RGBColor(0x8c, 0x56, 0x4b),
    RGBColor(0xe3, 0x77, 0xc2),
    RGBColor(0x7f, 0x7f, 0x7f),
    RGBColor(0xbc, 0xbd, 0x22),
    RGBColor(0x17, 0xbe, 0xcf),
];
const TEXT: RGBColor = RGBColor(0x20, 0x20, 0x20);
const MUTED: RGBColor = RGBColor(0x80, 0x80, 0x80);
const GRID: RGBColor = RGBColor(0xd0, 0xd0, 0xd0);
const FINE_GRID: RGBColor = RGBColor(0xee, 0xee, 0xee);
const MEDIAN: RGBColor = RGBColor(0xff, 0x7f, 0x0e);
/// The in-distribution band: light enough that boxes, whiskers and grid lines show through.
const BAND: RGBColor = RGBColor(0x2c, 0xa0, 0x2c);
const BAND_ALPHA: f64 = 0.15;
/// An interval band of a line chart, in its series' colour: the line stays the darkest thing.
const INTERVAL_ALPHA: f64 = 0.2;
const BOX_ALPHA: f64 = 0.3;

/// The drawn height of a box whose quartiles (nearly) coincide, as a fraction of the value axis.
const DEGENERATE_BOX: f64 = 0.015;

/// The colour of a box plot's series `j`: the palette without the median's orange and the band's
/// green, so that neither reads as a series.
fn box_colour(j: usize) -> RGBColor {
    const BOXES: [usize; 8] = [0, 3, 4, 5, 6, 7, 8, 9];
    PALETTE[BOXES[j % BOXES.len()]]
}

/// Registers the bundled font once per process; plotters looks fonts up by family name.
fn register_fonts() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    if *REGISTERED.get_or_init(|| register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok()) {
        Ok(())
    } else {
        Err(Error::Input(
            "the bundled font assets/fonts/DejaVuSans.ttf is not a TrueType font; restore it with `git checkout assets/fonts`"
                .into(),
        ))
    }
}

// ---------------------------------------------------------------------------
// Data: what is drawn, the axis ranges, one colour per label.
// ---------------------------------------------------------------------------

/// The runs of consecutive finite points of a series: each becomes one polyline.
fn finite_runs(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    points.split(|(x, y)| !(x.is_finite() && y.is_finite())).filter(|run| !run.is_empty()).map(<[_]>::to_vec).collect()
}

/// The band's points with every coordinate finite.
fn finite_band(points: &[(f64, f64, f64)]) -> impl Iterator<Item = (f64, f64, f64)> + '_ {
    points.iter().copied().filter(|(x, lo, hi)| x.is_finite() && lo.is_finite() && hi.is_finite())
}

fn finite_points(series: &Series) -> impl Iterator<Item = (f64, f64)> + '_ {
    series.points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite())
}

/// Smallest and largest finite value, if any.
fn extent(values: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    values.into_iter().filter(|v| v.is_finite()).fold(None, |acc, v| match acc {
        None => Some((v, v)),
        Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
    })
}

/// The axis range for data spanning `lo..=hi`: 6 % of the span on either side so markers at the
/// extremes stay inside the frame, or ±10 % of the value (±1 at zero) when every value is equal.
fn padded(stem: &Path, (lo, hi): (f64, f64)) -> Result<Range<f64>> {
    let span = hi - lo;
    let pad = if span > 0.0 {
        0.06 * span
    } else if lo == 0.0 {
        1.0
    } else {
        0.1 * lo.abs()
    };
    let range = (lo - pad)..(hi + pad);
    if range.start.is_finite() && range.end.is_finite() {
        Ok(range)
    } else {
        Err(Error::Input(format!(
            "plot `{}`: values from {lo:e} to {hi:e} are too large to place on an axis; rescale them",
            stem.display()
        )))
    }
}

/// Axis ranges of a line chart and its bands, `None` when it has no finite point (a panel drawn as
/// "no finite data").
fn chart_ranges(stem: &Path, chart: &LineChart, bands: &[Band]) -> Result<Option<(Range<f64>, Range<f64>)>> {
    let points: Vec<(f64, f64)> = chart.series.iter().flat_map(finite_points).collect();
    let band_y = bands.iter().flat_map(|b| finite_band(&b.points)).flat_map(|(_, lo, hi)| [lo, hi]);
    let (Some(x), Some(y)) = (
        extent(points.iter().map(|p| p.0)),
        extent(points.iter().map(|p| p.1).chain(chart.hlines.iter().map(|h| h.y)).chain(band_y)),
    ) else {
        return Ok(None);
    };
    Ok(Some((padded(stem, x)?, padded(stem, y)?)))
}

/// `(w, h)` as pixel counts, or an `Error::Input` naming `what` made the figure too large to draw.
fn figure_size(stem: &Path, w: u64, h: u64, what: impl FnOnce() -> String) -> Result<(u32, u32)> {
    if w.saturating_mul(h) > MAX_PIXELS {
        return Err(Error::Input(format!(
            "plot `{}`: the figure would be {w}x{h} px, more than {MAX_PIXELS} px: {}",
            stem.display(),
            what()
        )));
    }
    // Both fit: each is at most MAX_PIXELS.
    Ok((w as u32, h as u32))
}

fn no_data(stem: &Path, what: &str) -> Error {
    Error::Input(format!(
        "plot `{}`: {what}; nothing to draw (are the values all NaN, or was no data collected?)",
        stem.display()
    ))
}

/// One colour per label across all charts of a figure, for labels that draw something: series labels
/// first, then reference-line labels, in order of first appearance.
struct Colours {
    series: Vec<String>,
    hlines: Vec<String>,
    /// Series labels whose every series is dense (drawn without markers, so listed without one).
    dense: Vec<String>,
}

impl Colours {
    fn of(charts: &[LineChart]) -> Self {
        let mut series: Vec<String> = Vec::new();
        let mut hlines: Vec<String> = Vec::new();
        for s in charts.iter().flat_map(|c| &c.series).filter(|s| finite_points(s).next().is_some()) {
            if !series.contains(&s.label) {
                series.push(s.label.clone());
            }
        }
        for h in charts.iter().flat_map(|c| &c.hlines).filter(|h| h.y.is_finite()) {
            if !series.contains(&h.label) && !hlines.contains(&h.label) {
                hlines.push(h.label.clone());
            }
        }
        let all = || charts.iter().flat_map(|c| &c.series);
        let dense = series
            .iter()
            .filter(|l| all().filter(|s| &s.label == *l).all(|s| s.points.len() > DENSE_SERIES))
            .cloned()
            .collect();
        Colours { series, hlines, dense }
    }

    fn colour(&self, label: &str) -> RGBColor {
        let i = self.series.iter().chain(&self.hlines).position(|l| l == label).unwrap_or(0);
        PALETTE[i % PALETTE.len()]
    }

    /// Legend entries: a marked line per series label, a dashed line per reference line.
    fn entries(&self) -> Vec<(String, Swatch)> {
        let series = self.series.iter().map(|l| (l.clone(), Swatch::Line(self.colour(l), !self.dense.contains(l))));
        let hlines = self.hlines.iter().map(|l| (l.clone(), Swatch::Dashed(self.colour(l))));
        series.chain(hlines).collect()
    }
}

// ---------------------------------------------------------------------------
// Legend: a framed list beside the plot, so it never covers data.
// ---------------------------------------------------------------------------

const LEGEND_TEXT: f64 = 18.0;
const LEGEND_ROW: i32 = 30;
const LEGEND_PAD: i32 = 10;
const SWATCH_W: i32 = 40;
/// Widest legend; longer labels are cut off at its edge rather than squeezing the plot.
const LEGEND_MAX_W: u32 = 520;

#[derive(Clone, Copy)]
enum Swatch {
    /// A line, with a marker unless its series are dense.
    Line(RGBColor, bool),
    Dashed(RGBColor),
    Box(RGBColor),
    Median,
    Band,
    Outlier(RGBColor),
}

struct Legend {
    entries: Vec<(String, Swatch)>,
    /// Width of the strip it takes at the figure's right, 0 without entries.
    width: u32,
}

impl Legend {
    /// The legend of `entries`; unlabelled ones are drawn in the plot but not listed.
    fn new(stem: &Path, mut entries: Vec<(String, Swatch)>) -> Result<Self> {
        entries.retain(|(label, _)| !label.is_empty());
        register_fonts()?;
        let font = (FONT, LEGEND_TEXT).into_font();
        let mut text_w = None;
        for (label, _) in &entries {
            let (w, _) = font.box_size(label).map_err(|e| {
                Error::Input(format!("plot `{}`: measuring legend label \"{label}\": {e}", stem.display()))
            })?;
            text_w = text_w.max(Some(w));
        }
        let width = text_w.map_or(0, |w| (w + (SWATCH_W + 6 * LEGEND_PAD) as u32).min(LEGEND_MAX_W));
        Ok(Legend { entries, width })
    }

    /// Draws the legend at the top of `area` (the strip of width `self.width`), `top` pixels down.
    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>, top: i32) -> DrawResult<(), DB> {
        if self.entries.is_empty() {
            return Ok(());
        }
        let (w, _) = area.dim_in_pixel();
        let (x0, x1) = (LEGEND_PAD, w as i32 - LEGEND_PAD);
        let bottom = top + 2 * LEGEND_PAD + LEGEND_ROW * self.entries.len() as i32;
        area.draw(&Rectangle::new([(x0, top), (x1, bottom)], WHITE.filled()))?;
        area.draw(&Rectangle::new([(x0, top), (x1, bottom)], GRID.stroke_width(1)))?;
        let text =
            TextStyle::from((FONT, LEGEND_TEXT).into_font()).color(&TEXT).pos(Pos::new(HPos::Left, VPos::Center));
        for (i, (label, swatch)) in self.entries.iter().enumerate() {
            let y = top + LEGEND_PAD + LEGEND_ROW * i as i32 + LEGEND_ROW / 2;
            let (s0, s1) = (x0 + LEGEND_PAD, x0 + LEGEND_PAD + SWATCH_W);
            let mid = (s0 + s1) / 2;
            match *swatch {
                Swatch::Line(c, marker) => {
                    area.draw(&PathElement::new(vec![(s0, y), (s1, y)], c.stroke_width(2)))?;
                    if marker {
                        area.draw(&Circle::new((mid, y), SINGLE.marker, c.filled()))?;
                    }
                }
                Swatch::Dashed(c) => {
                    area.draw(&DashedPathElement::new(vec![(s0, y), (s1, y)], 8, 5, c.stroke_width(2)))?
                }
                Swatch::Box(c) => {
                    area.draw(&Rectangle::new([(s0 + 8, y - 9), (s1 - 8, y + 9)], c.mix(BOX_ALPHA).filled()))?;
                    area.draw(&Rectangle::new([(s0 + 8, y - 9), (s1 - 8, y + 9)], c.stroke_width(2)))?;
                }
                Swatch::Median => {
                    area.draw(&PathElement::new(vec![(s0 + 4, y), (s1 - 4, y)], MEDIAN.stroke_width(3)))?
                }
                Swatch::Band => {
                    area.draw(&Rectangle::new([(s0, y - 11), (s1, y + 11)], BAND.mix(BAND_ALPHA).filled()))?
                }
                Swatch::Outlier(c) => area.draw(&Circle::new((mid, y), 5, c.stroke_width(2)))?,
            }
            area.draw(&Text::new(label.as_str(), (s1 + LEGEND_PAD, y), text.clone()))?;
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------
// Figures: each drawn once per backend.
// ---------------------------------------------------------------------------

/// A figure that can draw itself on any plotters backend; the area it gets is already white.
trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<(), DB>;
}

struct LineFigure<'a> {
    chart: &'a LineChart,
    bands: &'a [Band],
    ranges: Option<(Range<f64>, Range<f64>)>,
    colours: Colours,
    legend: Legend,
}

impl Figure for LineFigure<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<(), DB> {
        let body = titled(root, &self.chart.title)?;
        let (plot, legend) = body.split_horizontally(body.dim_in_pixel().0 - self.legend.width);
        draw_chart(&plot, self.chart, self.bands, None, self.ranges.clone(), &self.colours, &SINGLE)?;
        self.legend.draw(&legend, SINGLE.margin as i32)
    }
}

struct PanelsFigure<'a> {
    panels: &'a Panels,
    rows: usize,
    columns: usize,
    ranges: Vec<Option<(Range<f64>, Range<f64>)>>,
    colours: Colours,
    legend: Legend,
}

impl Figure for PanelsFigure<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<(), DB> {
        let body = titled(root, &self.panels.title)?;
        let (grid, legend) = body.split_horizontally(body.dim_in_pixel().0 - self.legend.width);
        for ((cell, chart), ranges) in
            grid.split_evenly((self.rows, self.columns)).iter().zip(&self.panels.panels).zip(&self.ranges)
        {
            draw_chart(cell, chart, &[], Some(&chart.title), ranges.clone(), &self.colours, &PANEL)?;
        }
        self.legend.draw(&legend, PANEL.margin as i32)
    }
}

struct BoxFigure<'a> {
    plot: &'a GroupedBoxPlot,
    /// Per series, per category.
    stats: Vec<Vec<Option<BoxStats>>>,
    y: Range<f64>,
    legend: Legend,
}

impl Figure for BoxFigure<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult<(), DB> {
        let body = titled(root, &self.plot.title)?;
        let (area, legend) = body.split_horizontally(body.dim_in_pixel().0 - self.legend.width);
        let x = Axis::categories(self.plot.categories.iter().cloned());
        let mut chart = ChartBuilder::on(&area)
            .margin(SINGLE.margin)
            .x_label_area_size(SINGLE.x_area)
            .y_label_area_size(SINGLE.y_area)
            .build_cartesian_2d(x, Axis::numeric(self.y.clone(), SINGLE.labels))?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_desc(&self.plot.x_label)
            .y_desc(&self.plot.y_label)
            .label_style((FONT, SINGLE.tick).into_font().color(&TEXT))
            .axis_desc_style((FONT, SINGLE.desc).into_font().color(&TEXT))
            .bold_line_style(GRID)
            .light_line_style(FINE_GRID)
            .draw()?;
        let (y0, y1) = (self.y.start, self.y.end);
        if let Some(m) = &self.plot.marked {
            let band =
                Rectangle::new([(m.start as f64 - 0.5, y0), (m.end as f64 - 0.5, y1)], BAND.mix(BAND_ALPHA).filled());
            chart.draw_series(std::iter::once(band))?;
        }
        // The series' boxes share a category's slot (0.8 of its width when there are several).
        let k = self.stats.len();
        let width = if k > 1 { 0.8 / k as f64 } else { 2.0 * BOX_HALF_WIDTH };
        let half = (width / 2.0).min(BOX_HALF_WIDTH) * if k > 1 { 0.85 } else { 1.0 };
        for i in 0..self.plot.categories.len() {
            if self.stats.iter().all(|series| series[i].is_none()) {
                let note = TextStyle::from((FONT, SINGLE.tick).into_font())
                    .color(&MUTED)
                    .pos(Pos::new(HPos::Center, VPos::Center));
                chart.draw_series(std::iter::once(Text::new("no data", (i as f64, (y0 + y1) / 2.0), note)))?;
            }
            for (j, series) in self.stats.iter().enumerate() {
                let Some(s) = &series[i] else { continue };
                let c = box_colour(j);
                let x = i as f64 + (j as f64 - (k as f64 - 1.0) / 2.0) * width;
                // A box of equal values (every episode scored 100) keeps a sliver of its colour
                // around the median, so that it still says whose box it is.
                let sliver = DEGENERATE_BOX * (y1 - y0);
                let (low, high) = if s.q3 - s.q1 < sliver {
                    (s.median - sliver / 2.0, s.median + sliver / 2.0)
                } else {
                    (s.q1, s.q3)
                };
                let box_corners = [(x - half, low), (x + half, high)];
                chart.draw_series([
                    Rectangle::new(box_corners, c.mix(BOX_ALPHA).filled()),
                    Rectangle::new(box_corners, c.stroke_width(2)),
                ])?;
                let whisker = c.stroke_width(2);
                chart.draw_series([
                    PathElement::new(vec![(x, s.q3), (x, s.whisker_high)], whisker),
                    PathElement::new(vec![(x, s.q1), (x, s.whisker_low)], whisker),
                    PathElement::new(vec![(x - half / 2.0, s.whisker_high), (x + half / 2.0, s.whisker_high)], whisker),
                    PathElement::new(vec![(x - half / 2.0, s.whisker_low), (x + half / 2.0, s.whisker_low)], whisker),
                    PathElement::new(vec![(x - half, s.median), (x + half, s.median)], MEDIAN.stroke_width(3)),
                ])?;
                chart.draw_series(s.outliers.iter().map(|&v| Circle::new((x, v), 5, c.stroke_width(2))))?;
            }
        }
        self.legend.draw(&legend, SINGLE.margin as i32)
    }
}

/// An axis whose ticks this module chooses (plotters' own f64 labels read `50000.0`): "nice" steps
/// with one number format for all labels of a numeric axis, or one tick per category of a box plot.
struct Axis {
    range: Range<f64>,
    /// Labelled ticks (bold grid lines).
    ticks: Vec<(f64, String)>,
    /// Unlabelled fine grid lines.
    minor: Vec<f64>,
}

impl Axis {
    /// At most `max_ticks + 1` ticks at multiples of a step of 1, 2 or 5 times a power of ten,
    /// labelled with as many decimals as the step has (scientific notation for very large or small
    /// steps); a fine grid line halfway between ticks.
    fn numeric(range: Range<f64>, max_ticks: usize) -> Self {
        let span = range.end - range.start;
        let magnitude = 10f64.powf((span / max_ticks.max(1) as f64).log10().floor());
        let step = [1.0, 2.0, 5.0, 10.0]
            .iter()
            .map(|m| m * magnitude)
            .find(|s| span / s <= max_ticks as f64)
            .unwrap_or(10.0 * magnitude);
        let scientific = !(1e-4..1e6).contains(&step);
        let decimals = (-step.log10().floor()).max(0.0) as usize;
        let label = |v: f64| {
            // Rounded away from the tick so -0.0 and 0.30000000000000004 print as 0 and 0.3.
            let v = if (v / step).abs() < 1e-9 { 0.0 } else { v };
            if scientific { format!("{v:e}") } else { format!("{v:.decimals$}") }
        };
        let (first, last) = ((range.start / step).ceil() as i64, (range.end / step).floor() as i64);
        // Ticks at the very ends count as inside, despite rounding in `k * step`.
        let slack = 1e-9 * step;
        let inside = |v: &f64| range.start - slack <= *v && *v <= range.end + slack;
        let ticks = (first..=last).map(|k| k as f64 * step).filter(inside).map(|v| (v, label(v))).collect();
        let minor =
            (first.saturating_sub(1)..=last).map(|k| (k as f64 + 0.5) * step).filter(|v| range.contains(v)).collect();
        Axis { range, ticks, minor }
    }

    /// Category `i` centred on x = i, one tick at each, labelled with its name; no fine grid.
    fn categories(labels: impl IntoIterator<Item = String>) -> Self {
        let ticks: Vec<(f64, String)> = labels.into_iter().enumerate().map(|(i, l)| (i as f64, l)).collect();
        Axis { range: -0.5..ticks.len() as f64 - 0.5, ticks, minor: Vec::new() }
    }
}

impl Ranged for Axis {
    type FormatOption = NoDefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, (lo, hi): (i32, i32)) -> i32 {
        let Range { start, end } = self.range;
        lo + ((value - start) / (end - start) * f64::from(hi - lo)).round() as i32
    }

    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if hint.weight().allow_light_points() { self.minor.clone() } else { self.ticks.iter().map(|t| t.0).collect() }
    }

    fn range(&self) -> Range<f64> {
        self.range.clone()
    }
}

impl ValueFormatter<f64> for Axis {
    fn format(value: &f64) -> String {
        value.to_string()
    }

    /// The label of the tick at `value` (plotters asks only for the key points given it).
    fn format_ext(&self, value: &f64) -> String {
        self.ticks.iter().find(|t| t.0 == *value).map(|t| t.1.clone()).unwrap_or_default()
    }
}

/// Draws the figure title across the top of `root`; returns the area below it.
fn titled<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
) -> std::result::Result<DrawingArea<DB, Shift>, DrawingAreaErrorKind<DB::ErrorType>> {
    let (w, h) = root.dim_in_pixel();
    let (top, body) = root.split_vertically(TITLE_HEIGHT.min(h));
    let style = TextStyle::from((FONT, TITLE_SIZE).into_font()).color(&TEXT).pos(Pos::new(HPos::Center, VPos::Center));
    top.draw(&Text::new(title, (w as i32 / 2, TITLE_HEIGHT as i32 / 2), style))?;
    Ok(body)
}

/// One line chart in `area`: optional caption, axes with ticks and labels, bands, reference lines,
/// series. Without `ranges` (no finite point) the axes span 0..1 and the plot says "no finite data".
fn draw_chart<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    chart: &LineChart,
    bands: &[Band],
    caption: Option<&str>,
    ranges: Option<(Range<f64>, Range<f64>)>,
    colours: &Colours,
    style: &ChartStyle,
) -> DrawResult<(), DB> {
    let has_data = ranges.is_some();
    let (x, y) = ranges.unwrap_or((0.0..1.0, 0.0..1.0));
    let mut builder = ChartBuilder::on(area);
    builder.margin(style.margin).x_label_area_size(style.x_area).y_label_area_size(style.y_area);
    if let Some(caption) = caption {
        builder.caption(caption, (FONT, style.caption).into_font().color(&TEXT));
    }
    let mut ctx = builder.build_cartesian_2d(Axis::numeric(x.clone(), style.labels), Axis::numeric(y, style.labels))?;
    ctx.configure_mesh()
        .x_desc(&chart.x_label)
        .y_desc(&chart.y_label)
        .label_style((FONT, style.tick).into_font().color(&TEXT))
        .axis_desc_style((FONT, style.desc).into_font().color(&TEXT))
        .bold_line_style(GRID)
        .light_line_style(FINE_GRID)
        .draw()?;
    if !has_data {
        let note =
            TextStyle::from((FONT, style.desc).into_font()).color(&MUTED).pos(Pos::new(HPos::Center, VPos::Center));
        ctx.draw_series(std::iter::once(Text::new("no finite data", (0.5, 0.5), note)))?;
        return Ok(());
    }
    for band in bands {
        let colour = colours.colour(&band.label).mix(INTERVAL_ALPHA);
        for run in band.points.split(|(x, lo, hi)| !(x.is_finite() && lo.is_finite() && hi.is_finite())) {
            // The upper edge left to right, then the lower edge back: one closed polygon per run.
            let outline: Vec<(f64, f64)> =
                run.iter().map(|p| (p.0, p.2)).chain(run.iter().rev().map(|p| (p.0, p.1))).collect();
            if run.len() >= 2 {
                ctx.draw_series(std::iter::once(Polygon::new(outline, colour.filled())))?;
            }
        }
    }
    for h in chart.hlines.iter().filter(|h| h.y.is_finite()) {
        let line =
            DashedPathElement::new(vec![(x.start, h.y), (x.end, h.y)], 10, 6, colours.colour(&h.label).stroke_width(2));
        ctx.draw_series(std::iter::once(line))?;
    }
    for s in &chart.series {
        let c = colours.colour(&s.label);
        let markers = s.points.len() <= DENSE_SERIES;
        for run in finite_runs(&s.points) {
            if markers {
                ctx.draw_series(run.iter().map(|&p| Circle::new(p, style.marker, c.filled())))?;
            }
            ctx.draw_series(std::iter::once(PathElement::new(run, c.stroke_width(2))))?;
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// Output: both renderings, then both files.
// ---------------------------------------------------------------------------

/// Renders `figure` at `size` as SVG and as PNG, then writes `<stem>.svg` and `<stem>.png`.
fn write_figure(stem: &Path, (w, h): (u32, u32), figure: &impl Figure) -> Result<[PathBuf; 2]> {
    register_fonts()?;
    let path_with = |ext: &str| {
        let mut p = stem.as_os_str().to_owned();
        p.push(ext);
        PathBuf::from(p)
    };
    let (svg_path, png_path) = (path_with(".svg"), path_with(".png"));
    let failed = |path: &Path, e: String| Error::io("drawing", path, std::io::Error::other(e));

    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area();
        root.fill(&WHITE).and_then(|()| figure.draw(&root)).map_err(|e| failed(&svg_path, e.to_string()))?;
        root.present().map_err(|e| failed(&svg_path, e.to_string()))?;
    }
    let mut rgb = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        root.fill(&WHITE).and_then(|()| figure.draw(&root)).map_err(|e| failed(&png_path, e.to_string()))?;
        root.present().map_err(|e| failed(&png_path, e.to_string()))?;
    }
    let png = encode_png(&rgb, w, h).map_err(|e| failed(&png_path, format!("encoding PNG: {e}")))?;

    if let Some(dir) = stem.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io("creating directory", dir, e))?;
    }
    crate::files::write_atomic(&svg_path, svg)?;
    crate::files::write_atomic(&png_path, png)?;
    Ok([svg_path, png_path])
}

/// An 8-bit RGB PNG of the `w`×`h` pixels in `rgb` (row-major, 3 bytes a pixel).
fn encode_png(rgb: &[u8], w: u32, h: u32) -> std::result::Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, w, h);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(rgb)?;
    writer.finish()?;
    Ok(out)
}
