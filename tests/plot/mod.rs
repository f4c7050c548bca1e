//! Figures (src/plot.rs): each kind writes both files; the SVG holds the title, axis, tick and legend
//! labels as text; the PNG has the signature, the SVG's size (read from IHDR), text pixels and the
//! colours drawn; box-plot statistics match hand-computed values; NaN points are skipped, and figures
//! with nothing to draw are `Error::Input` and write nothing.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use relce_gpu::Error;
use relce_gpu::plot::{
    BoxGroup, BoxPlot, BoxSeries, GroupedBoxPlot, HLine, LineChart, Panels, Series, box_plot, box_stats,
    grouped_box_plot, line_chart, panels, quantile,
};

use crate::runs::scratch;

/// tab10's first two colours: the first and second label's markers are drawn in exactly these.
const BLUE: [u8; 3] = [0x1f, 0x77, 0xb4];
const ORANGE: [u8; 3] = [0xff, 0x7f, 0x0e];
/// tab10's red: a grouped box plot's second series (orange and green are the median's and the band's).
const RED: [u8; 3] = [0xd6, 0x27, 0x28];

/// A decoded PNG: size from the IHDR bytes, then RGB pixels from the `png` decoder.
struct Png {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
}

impl Png {
    fn read(path: &Path) -> Png {
        let bytes = std::fs::read(path).expect("should read the PNG");
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}: not a PNG signature", path.display());
        // The first chunk is IHDR: 4-byte length, "IHDR", then width and height, big-endian.
        assert_eq!(&bytes[12..16], b"IHDR", "{}: first chunk is not IHDR", path.display());
        let width = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        let height = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
        let mut reader = png::Decoder::new(std::io::Cursor::new(bytes)).read_info().expect("should decode the PNG");
        let mut rgb = vec![0; reader.output_buffer_size().expect("should fit in memory")];
        let info = reader.next_frame(&mut rgb).expect("should decode the PNG's pixels");
        assert_eq!((info.width, info.height, info.color_type), (width, height, png::ColorType::Rgb));
        rgb.truncate(info.buffer_size());
        Png { width, height, rgb }
    }

    fn pixels(&self) -> impl Iterator<Item = [u8; 3]> + '_ {
        self.rgb.chunks_exact(3).map(|p| [p[0], p[1], p[2]])
    }

    fn colours(&self) -> HashSet<[u8; 3]> {
        self.pixels().collect()
    }

    /// Pixels in rows `rows` and columns `columns` darker than mid-grey: text, axes, outlines.
    fn dark_pixels(&self, rows: std::ops::Range<u32>, columns: std::ops::Range<u32>) -> usize {
        let at = |x: u32, y: u32| &self.rgb[(y * self.width + x) as usize * 3..][..3];
        rows.flat_map(|y| columns.clone().map(move |x| (x, y)))
            .filter(|&(x, y)| at(x, y).iter().all(|&c| c < 128))
            .count()
    }

    /// Dark pixels in the top strip, where only the title is drawn: the bundled font drew text.
    fn title_pixels(&self) -> usize {
        self.dark_pixels(0..50, 0..self.width)
    }

    /// Checks that nothing dark touches the right margin, so the legend's text fits its frame.
    fn assert_legend_fits(&self) {
        let clipped = self.dark_pixels(0..self.height, self.width - 8..self.width);
        assert_eq!(clipped, 0, "dark pixels in the right margin: the legend's text is cut off");
    }
}

/// The `width` and `height` attributes of the SVG's root element.
fn svg_size(svg: &str) -> (u32, u32) {
    let root = &svg[svg.find("<svg").expect("should have an <svg> element")..];
    let root = &root[..root.find('>').unwrap()];
    let attr = |name: &str| -> u32 {
        let at = root.find(&format!(" {name}=\"")).unwrap_or_else(|| panic!("<svg> has no {name}")) + name.len() + 3;
        root[at..at + root[at..].find('"').unwrap()].parse().unwrap()
    };
    (attr("width"), attr("height"))
}

/// Reads the SVG and checks it is one closed `<svg>` element with balanced `<text>` elements.
fn read_svg(path: &Path) -> String {
    let svg = std::fs::read_to_string(path).expect("should read the SVG");
    assert!(svg.trim_end().ends_with("</svg>"), "{}: does not end with </svg>", path.display());
    assert_eq!(svg.matches("<text").count(), svg.matches("</text>").count(), "{}: unbalanced <text>", path.display());
    svg
}

/// The text of every `<text>` element (plotters writes one per label).
fn svg_texts(svg: &str) -> Vec<String> {
    svg.split("<text")
        .skip(1)
        .map(|t| t[t.find('>').unwrap() + 1..t.find("</text>").unwrap()].trim().to_string())
        .collect()
}

fn assert_has_texts(svg: &str, wanted: &[&str]) {
    let texts = svg_texts(svg);
    for w in wanted {
        assert!(texts.iter().any(|t| t == w), "the SVG has no text \"{w}\"; it has {texts:?}");
    }
}

/// Checks that `plot` returned `<stem>.svg` and `<stem>.png`, that they are the only files in the
/// directory (no temporary left behind), and that the PNG has the SVG's size; returns both read.
fn read_both(stem: &Path, paths: &[PathBuf; 2]) -> (String, Png) {
    let with = |ext: &str| PathBuf::from(format!("{}.{ext}", stem.display()));
    assert_eq!(paths, &[with("svg"), with("png")]);
    let mut files: Vec<String> = std::fs::read_dir(stem.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    let name = stem.file_name().unwrap().to_string_lossy();
    assert_eq!(files, [format!("{name}.png"), format!("{name}.svg")]);
    let (svg, png) = (read_svg(&paths[0]), Png::read(&paths[1]));
    assert_eq!(svg_size(&svg), (png.width, png.height), "the PNG should have the SVG's size");
    (svg, png)
}

/// A learning curve rising towards `top` over 300k steps, one point per 25k.
fn curve(top: f64, rate: f64) -> Vec<(f64, f64)> {
    (0..=12).map(|i| (i as f64 * 25_000.0, top * (1.0 - (-rate * i as f64).exp()))).collect()
}

fn learning_curves() -> LineChart {
    LineChart {
        title: "Hopper, online fine-tuning under changed dynamics".into(),
        x_label: "environment steps".into(),
        y_label: "normalized return (%)".into(),
        series: vec![
            Series { label: "ReLCE".into(), points: curve(92.0, 0.35) },
            Series { label: "SAC from scratch".into(), points: curve(61.0, 0.15) },
        ],
        hlines: vec![HLine { label: "offline COMBO policy".into(), y: 48.5 }],
    }
}

#[test]
fn line_chart_writes_both_files_with_title_axes_ticks_and_legend() {
    let stem = scratch("plot-line").join("returns");
    let paths = line_chart(&stem, &learning_curves()).unwrap();
    let (svg, png) = read_both(&stem, &paths);
    assert_has_texts(
        &svg,
        &[
            "Hopper, online fine-tuning under changed dynamics",
            "environment steps",
            "normalized return (%)",
            "ReLCE",
            "SAC from scratch",
            "offline COMBO policy",
            "0",
        ],
    );
    assert!(svg_texts(&svg).len() >= 7 + 8, "too few tick labels: {:?}", svg_texts(&svg));
    assert_eq!(png.height, 640);
    assert!(png.width > 1000, "the legend should widen the figure beyond the 1000 px plot");
    let colours = png.colours();
    assert!(colours.len() > 20, "the PNG has only {} colours", colours.len());
    assert!(colours.contains(&BLUE) && colours.contains(&ORANGE), "the series colours are missing from the PNG");
    // Only the title is drawn in the top strip: dark pixels there mean the bundled font drew text.
    assert!(png.title_pixels() > 200, "no title text in the PNG ({} dark pixels)", png.title_pixels());
    png.assert_legend_fits();
}

#[test]
fn nan_points_are_skipped_and_break_the_line() {
    let dir = scratch("plot-nan");
    let stem = dir.join("nan");
    let chart = LineChart {
        title: "with a gap".into(),
        x_label: "x".into(),
        y_label: "y".into(),
        series: vec![
            Series {
                label: "s".into(),
                points: vec![(0.0, 1.0), (1.0, f64::NAN), (2.0, 3.0), (3.0, 2.0), (f64::NAN, 5.0)],
            },
            Series { label: "empty".into(), points: vec![] },
        ],
        hlines: vec![HLine { label: "undrawable".into(), y: f64::INFINITY }],
    };
    let (svg, _) = read_both(&stem, &line_chart(&stem, &chart).unwrap());
    assert!(!svg.contains("NaN") && !svg.contains("inf"), "a non-finite value reached the SVG");
    // Three finite points, plus the one marker of the legend's swatch; two runs of points, plus the
    // swatch's line, in the series' colour. The empty series and the infinite reference line draw
    // nothing and are not listed.
    assert_eq!(svg.matches("<circle").count(), 3 + 1);
    assert_eq!(svg.matches(r##"<polyline fill="none" opacity="1" stroke="#1F77B4""##).count(), 2 + 1);
    let texts = svg_texts(&svg);
    assert!(texts.contains(&"s".to_string()) && !texts.iter().any(|t| t == "empty" || t == "undrawable"));
}

#[test]
fn a_single_point_or_constant_data_gets_a_padded_axis() {
    let stem = scratch("plot-single").join("one");
    let chart =
        LineChart { series: vec![Series { label: "one".into(), points: vec![(5.0, 0.0)] }], ..LineChart::default() };
    let (svg, _) = read_both(&stem, &line_chart(&stem, &chart).unwrap());
    // Zero is padded to ±1 and 5 to ±0.5: both axes get ticks around the point.
    let texts = svg_texts(&svg);
    assert!(["-1.0", "0.0", "1.0", "5.0"].iter().all(|t| texts.iter().any(|x| x == t)), "ticks: {texts:?}");

    let stem = scratch("plot-constant").join("flat");
    let flat = BoxPlot {
        groups: vec![BoxGroup { label: "x".into(), values: vec![3.0; 4] }],
        series_label: "flat".into(),
        ..BoxPlot::default()
    };
    read_both(&stem, &box_plot(&stem, &flat).unwrap());
}

/// Returns of 10 seeds per mass ratio: high inside the training range (ratios 0.75 to 1.25), lower
/// and wider outside, with one failed seed at 1.5.
fn returns_by_mass() -> BoxPlot {
    let ratios = ["0.5", "0.75", "1.0", "1.25", "1.5", "2.0"];
    let centre = [55.0, 88.0, 95.0, 86.0, 62.0, 40.0];
    let groups = ratios
        .iter()
        .zip(centre)
        .enumerate()
        .map(|(g, (label, c))| {
            let spread = if (1..4).contains(&g) { 4.0 } else { 12.0 };
            let mut values: Vec<f64> =
                (0..10).map(|i| c + spread * ((i * 7 + g * 3) % 10) as f64 / 9.0 - spread / 2.0).collect();
            if g == 4 {
                values[0] = 5.0;
            }
            BoxGroup { label: label.to_string(), values }
        })
        .collect();
    BoxPlot {
        title: "Hopper, return under changed mass".into(),
        x_label: "mass ratio (× nominal)".into(),
        y_label: "normalized return (%)".into(),
        groups,
        series_label: "ReLCE (10 seeds)".into(),
        marked: Some(1..4),
    }
}

/// Light pixels where green clearly dominates: only the in-distribution band has such a colour.
fn band_pixels(png: &Png) -> usize {
    png.pixels().filter(|&[r, g, b]| r > 180 && g > r.saturating_add(10) && g > b.saturating_add(10)).count()
}

#[test]
fn box_plot_writes_both_files_with_labels_legend_and_shaded_band() {
    let stem = scratch("plot-box").join("mass");
    let plot = returns_by_mass();
    let (svg, png) = read_both(&stem, &box_plot(&stem, &plot).unwrap());
    assert_has_texts(
        &svg,
        &[
            "Hopper, return under changed mass",
            "mass ratio (× nominal)",
            "normalized return (%)",
            "ReLCE (10 seeds)",
            "median",
            "in-distribution range",
            "outlier (beyond 1.5·IQR)",
            "0.5",
            "1.0",
            "2.0",
        ],
    );
    assert_eq!(png.height, 640);
    assert!(png.colours().contains(&BLUE), "the boxes' colour is missing from the PNG");
    png.assert_legend_fits();
    let shaded = band_pixels(&png);
    assert!(shaded > 10_000, "the in-distribution band is not visible ({shaded} pixels)");

    let stem = scratch("plot-box-unmarked").join("unmarked");
    let (_, png) = read_both(&stem, &box_plot(&stem, &BoxPlot { marked: None, ..plot }).unwrap());
    assert_eq!(band_pixels(&png), 0, "without `marked` nothing should be shaded");
}

#[test]
fn grouped_box_plot_puts_each_series_box_side_by_side_in_its_colour() {
    let one = returns_by_mass();
    let samples = |shift: f64| -> Vec<Vec<f64>> {
        one.groups.iter().map(|g| g.values.iter().map(|v| v - shift).collect()).collect()
    };
    let plot = GroupedBoxPlot {
        title: "Hopper, return under changed mass".into(),
        x_label: one.x_label.clone(),
        y_label: one.y_label.clone(),
        categories: one.groups.iter().map(|g| g.label.clone()).collect(),
        series: vec![
            BoxSeries { label: "ReLCE".into(), samples: samples(0.0) },
            BoxSeries { label: "Adaptive BC".into(), samples: samples(20.0) },
        ],
        marked: Some(1..4),
    };
    let stem = scratch("plot-grouped").join("mass");
    let (svg, png) = read_both(&stem, &grouped_box_plot(&stem, &plot).unwrap());
    assert_has_texts(&svg, &["ReLCE", "Adaptive BC", "median", "in-distribution range", "0.5", "2.0"]);
    let colours = png.colours();
    assert!(colours.contains(&BLUE) && colours.contains(&RED), "both series' colours should be drawn");
    png.assert_legend_fits();
    assert!(band_pixels(&png) > 10_000, "the in-distribution band is not visible");
    // Two series' boxes need wider category slots than one series' boxes.
    let single = scratch("plot-grouped-one").join("mass");
    let (_, png_one) = read_both(&single, &box_plot(&single, &one).unwrap());
    assert!(png.width >= png_one.width, "{} < {}", png.width, png_one.width);
    // A series with more samples than categories is refused, naming it.
    let mut bad = plot.clone();
    bad.series[1].samples.push(vec![1.0]);
    let err = grouped_box_plot(&scratch("plot-grouped-bad").join("x"), &bad).unwrap_err().to_string();
    assert!(err.contains("series \"Adaptive BC\" has 7 samples for 6 categories"), "{err}");
}

#[test]
fn box_plot_leaves_empty_and_nan_groups_empty() {
    let stem = scratch("plot-box-empty").join("sparse");
    let plot = BoxPlot {
        title: "sparse".into(),
        x_label: "damping ratio".into(),
        y_label: "return".into(),
        groups: vec![
            BoxGroup { label: "a".into(), values: vec![] },
            BoxGroup { label: "b".into(), values: vec![1.0, f64::NAN, 3.0, 2.0] },
            BoxGroup { label: "c".into(), values: vec![f64::NAN] },
        ],
        series_label: "runs".into(),
        marked: None,
    };
    let (svg, png) = read_both(&stem, &box_plot(&stem, &plot).unwrap());
    assert_eq!(svg_texts(&svg).iter().filter(|t| *t == "no data").count(), 2);
    png.assert_legend_fits();
    assert!(!svg.contains("NaN"));
}

/// One panel per state dimension: the true next state and the model's prediction over 50 steps.
fn prediction_panels() -> Panels {
    let panels = (0..5)
        .map(|d| {
            let truth: Vec<(f64, f64)> = (0..50).map(|t| (t as f64, ((t as f64) * 0.2 + d as f64).sin())).collect();
            let predicted = truth.iter().map(|&(t, y)| (t, y + 0.1 * (t * 0.7).cos() + 0.002 * t)).collect();
            LineChart {
                title: format!("state dim {d}"),
                x_label: "rollout step".into(),
                y_label: "value".into(),
                series: vec![
                    Series { label: "true".into(), points: truth },
                    Series { label: "predicted".into(), points: predicted },
                ],
                hlines: vec![],
            }
        })
        .chain(std::iter::once(LineChart {
            title: "state dim 5".into(),
            x_label: "rollout step".into(),
            y_label: "value".into(),
            series: vec![Series { label: "true".into(), points: vec![(0.0, f64::NAN)] }],
            hlines: vec![],
        }))
        .collect();
    Panels { title: "Dynamics model, hopper: true vs predicted next state".into(), columns: 3, panels }
}

#[test]
fn panels_write_both_files_with_every_caption_and_one_legend() {
    let stem = scratch("plot-panels").join("dims");
    let (svg, png) = read_both(&stem, &panels(&stem, &prediction_panels()).unwrap());
    assert_has_texts(
        &svg,
        &[
            "Dynamics model, hopper: true vs predicted next state",
            "state dim 0",
            "state dim 4",
            "state dim 5",
            "rollout step",
            "value",
            "true",
            "predicted",
            "no finite data",
        ],
    );
    let texts = svg_texts(&svg);
    assert_eq!(texts.iter().filter(|t| *t == "predicted").count(), 1, "one legend for all panels");
    assert_eq!(texts.iter().filter(|t| *t == "rollout step").count(), 6, "an x label per panel");
    assert_eq!(png.height, 50 + 2 * 340, "two rows of three panels under the title");
    let colours = png.colours();
    assert!(colours.contains(&BLUE) && colours.contains(&ORANGE));
    assert!(png.title_pixels() > 200, "no title text in the PNG");
    png.assert_legend_fits();
}

#[test]
fn quantiles_match_numpy_linear_interpolation() {
    // numpy.quantile([1, 2, 3, 4], [0, 0.25, 0.5, 0.75, 1]) = [1, 1.75, 2.5, 3.25, 4]:
    // h = 3q, so q = 0.25 is 1 + 0.75·(2 − 1).
    let x = [1.0, 2.0, 3.0, 4.0];
    for (q, want) in [(0.0, 1.0), (0.25, 1.75), (0.5, 2.5), (0.75, 3.25), (1.0, 4.0)] {
        assert_eq!(quantile(&x, q), Some(want), "q = {q}");
    }
    // Odd length: the quartiles fall on ranks 1, 2 and 3 exactly.
    let x = [10.0, 20.0, 30.0, 40.0, 50.0];
    assert_eq!([0.25, 0.5, 0.75].map(|q| quantile(&x, q)), [Some(20.0), Some(30.0), Some(40.0)]);
    // h = 2·0.1 = 0.2: 10 + 0.2·(20 − 10).
    assert_eq!(quantile(&[10.0, 20.0, 40.0], 0.1), Some(12.0));
    assert_eq!(quantile(&[7.0], 0.3), Some(7.0));
    assert_eq!(quantile(&[], 0.5), None);
    assert_eq!(quantile(&x, 1.5), None);
    assert_eq!(quantile(&x, f64::NAN), None);
}

#[test]
fn box_stats_follow_matplotlib() {
    // 1..9 and 100 (NaN dropped): Q1 = 3 + 0.25·1 (h = 2.25), median 5.5 (h = 4.5), Q3 = 7 + 0.75·1
    // (h = 6.75); IQR 4.5, fences −3.5 and 14.5: whiskers at 1 and 9, 100 is an outlier.
    let mut x: Vec<f64> = (1..=9).map(f64::from).collect();
    x.extend([100.0, f64::NAN]);
    let s = box_stats(&x).unwrap();
    assert_eq!((s.n, s.q1, s.median, s.q3), (10, 3.25, 5.5, 7.75));
    assert_eq!((s.whisker_low, s.whisker_high, s.outliers), (1.0, 9.0, vec![100.0]));

    // [0, 0, 0, 10]: Q1 = median = 0, Q3 = 0 + 0.25·10 = 2.5, upper fence 6.25. The largest value
    // within it (0) lies inside the box, so the whisker stops at Q3 and 10 is an outlier.
    let s = box_stats(&[0.0, 10.0, 0.0, 0.0]).unwrap();
    assert_eq!((s.q1, s.median, s.q3), (0.0, 0.0, 2.5));
    assert_eq!((s.whisker_low, s.whisker_high, s.outliers), (0.0, 2.5, vec![10.0]));

    // Outliers on both sides, ascending: [-50, 1, 2, 3, 4, 5, 60] has Q1 1.5, Q3 4.5, fences −3 and 9.
    let s = box_stats(&[60.0, 3.0, -50.0, 1.0, 4.0, 2.0, 5.0]).unwrap();
    assert_eq!((s.q1, s.median, s.q3, s.whisker_low, s.whisker_high), (1.5, 3.0, 4.5, 1.0, 5.0));
    assert_eq!(s.outliers, vec![-50.0, 60.0]);

    assert_eq!(box_stats(&[f64::NAN, f64::INFINITY]), None);
    assert_eq!(box_stats(&[]), None);
}

/// `result` is an `Error::Input` naming `stem` and saying `why`, and nothing was written.
fn assert_input_error(result: relce_gpu::Result<[PathBuf; 2]>, stem: &Path, why: &str) {
    match result {
        Err(Error::Input(msg)) => {
            assert!(msg.contains(&stem.display().to_string()) && msg.contains(why), "unexpected message: {msg}")
        }
        other => panic!("expected Error::Input ({why}), got {other:?}"),
    }
    assert_eq!(std::fs::read_dir(stem.parent().unwrap()).map(|d| d.count()).unwrap_or(0), 0, "a file was written");
}

#[test]
fn figures_with_nothing_to_draw_are_input_errors() {
    let dir = scratch("plot-errors");
    let stem = dir.join("none");
    let nan_only = LineChart {
        title: "all NaN".into(),
        series: vec![
            Series { label: "nan".into(), points: vec![(0.0, f64::NAN), (f64::NAN, 1.0)] },
            Series { label: "empty".into(), points: vec![] },
        ],
        hlines: vec![HLine { label: "ref".into(), y: 1.0 }],
        ..LineChart::default()
    };
    assert_input_error(line_chart(&stem, &nan_only), &stem, "no series has a finite point");
    assert_input_error(line_chart(&stem, &LineChart::default()), &stem, "no series has a finite point");

    let empty_groups = BoxPlot {
        groups: vec![
            BoxGroup { label: "a".into(), values: vec![] },
            BoxGroup { label: "b".into(), values: vec![f64::NAN] },
        ],
        ..BoxPlot::default()
    };
    assert_input_error(box_plot(&stem, &empty_groups), &stem, "no group has a finite value");
    assert_input_error(box_plot(&stem, &BoxPlot::default()), &stem, "no group has a finite value");
    let outside = BoxPlot { marked: Some(4..9), ..returns_by_mass() };
    assert_input_error(box_plot(&stem, &outside), &stem, "marked range 4..9 must be non-empty and within the 6 groups");
    let empty_range = BoxPlot { marked: Some(2..2), ..returns_by_mass() };
    assert_input_error(box_plot(&stem, &empty_range), &stem, "marked range 2..2");

    let huge_values = LineChart {
        series: vec![Series { label: "s".into(), points: vec![(0.0, -1e308), (1.0, 1e308)] }],
        ..LineChart::default()
    };
    assert_input_error(line_chart(&stem, &huge_values), &stem, "too large to place on an axis");

    assert_input_error(panels(&stem, &Panels::default()), &stem, "no panels");
    let zero_columns = Panels { columns: 0, ..prediction_panels() };
    assert_input_error(panels(&stem, &zero_columns), &stem, "`columns` is 0");
    let nan_panels = Panels { title: "t".into(), columns: 2, panels: vec![nan_only.clone(), nan_only] };
    assert_input_error(panels(&stem, &nan_panels), &stem, "no panel has a finite point");
    let huge = Panels { columns: 1, panels: vec![learning_curves(); 500], ..Panels::default() };
    assert_input_error(panels(&stem, &huge), &stem, "500 panels in 1 columns; use more columns");
    let many =
        BoxPlot { groups: vec![BoxGroup { label: "g".into(), values: vec![1.0] }; 1_000_000], ..BoxPlot::default() };
    assert_input_error(box_plot(&stem, &many), &stem, "1000000 groups");
}
