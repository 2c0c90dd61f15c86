//! Plots as SVG text and PNG bytes: metric-vs-drift lines with error bars
//! (one line per model, like the paper's figures), grouped bars per split
//! (the report's summary) and the probe's scatter.
//! plotters draws with the shipped DejaVu Sans (ab_glyph, no system fonts);
//! PNGs are rendered into an RGB buffer and encoded with `image`.

use anyhow::{anyhow, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::sync::Once;

static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

fn register_font() {
    REGISTER.call_once(|| {
        if plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_err() {
            log::warn!("the shipped DejaVu Sans did not load: plot text will be missing");
        }
    });
}

/// One figure in both formats.
pub struct Plot {
    pub svg: String,
    pub png: Vec<u8>,
}

/// One model's line: `(x, mean, std)` points.
#[derive(Clone, Debug)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64, f64)>,
}

/// One group of scatter points sharing a colour and legend entry.
#[derive(Clone, Debug)]
pub struct ScatterGroup {
    pub label: String,
    pub colour: (u8, u8, u8),
    pub points: Vec<(f64, f64)>,
}

const SIZE: (u32, u32) = (640, 420);

fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("plotting: {e:?}")
}

/// Something drawable on any backend.
trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()>;
}

/// Renders `fig` into an SVG string and a PNG.
fn both(fig: &impl Figure) -> Result<Plot> {
    register_font();
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        fig.draw(root)?;
    }
    let mut buf = vec![0u8; (SIZE.0 * SIZE.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, SIZE).into_drawing_area();
        fig.draw(root)?;
    }
    let img = image::RgbImage::from_raw(SIZE.0, SIZE.1, buf).ok_or_else(|| anyhow!("buffer"))?;
    Ok(Plot {
        svg,
        png: encode_png(&img)?,
    })
}

/// PNG bytes of an RGB image.
pub fn encode_png(img: &image::RgbImage) -> Result<Vec<u8>> {
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    Ok(png)
}

fn colour(i: usize) -> RGBColor {
    const C: [(u8, u8, u8); 8] = [
        (31, 119, 180),
        (214, 39, 40),
        (44, 160, 44),
        (255, 127, 14),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
    ];
    let (r, g, b) = C[i % C.len()];
    RGBColor(r, g, b)
}

fn range(values: impl Iterator<Item = f64>, pad: f64) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        // One value: centre it in a window of ±10% (at least ±1e-3 wide).
        let half = (lo.abs() * 0.1).max(1e-3);
        return (lo - half, hi + half);
    }
    let span = hi - lo;
    (lo - span * pad, hi + span * pad)
}

fn draw_lines<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    y_range: Option<(f64, f64)>,
) -> Result<()> {
    root.fill(&WHITE).map_err(err)?;
    let xs = range(
        series.iter().flat_map(|s| s.points.iter().map(|p| p.0)),
        0.05,
    );
    let ys = y_range.unwrap_or_else(|| {
        range(
            series
                .iter()
                .flat_map(|s| s.points.iter().flat_map(|p| [p.1 - p.2, p.1 + p.2])),
            0.1,
        )
    });
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(52)
        .build_cartesian_2d(xs.0..xs.1, ys.0..ys.1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .x_label_formatter(&|v| short_number_with(*v, tick_decimals(xs.1 - xs.0).max(2)))
        .y_label_formatter(&|v| short_number_with(*v, tick_decimals(ys.1 - ys.0)))
        .light_line_style(RGBColor(238, 238, 238))
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(err)?;
    for (i, s) in series.iter().enumerate() {
        let c = colour(i);
        let mut pts = s.points.clone();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|p| (p.0, p.1)),
                c.stroke_width(2),
            ))
            .map_err(err)?
            .label(s.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        chart
            .draw_series(pts.iter().map(|p| Circle::new((p.0, p.1), 3, c.filled())))
            .map_err(err)?;
        chart
            .draw_series(pts.iter().filter(|p| p.2 > 0.0).map(|p| {
                ErrorBar::new_vertical(p.0, p.1 - p.2, p.1, p.1 + p.2, c.stroke_width(1), 8)
            }))
            .map_err(err)?;
    }
    chart
        .configure_series_labels()
        .position(emptiest_ninth(series, xs, ys))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// One model's bars: a `(mean, std)` per category, `None` where it was not
/// evaluated.
#[derive(Clone, Debug)]
pub struct BarSeries {
    pub label: String,
    pub values: Vec<Option<(f64, f64)>>,
}

/// Grouped bars: one group per category (e.g. split), one bar per model,
/// ± std whiskers. Categories need no numeric x, and a model with one value
/// still shows (a line plot of one point is empty).
pub fn bar_chart(
    title: &str,
    y_label: &str,
    categories: &[String],
    series: &[BarSeries],
    y_range: (f64, f64),
) -> Result<Plot> {
    struct Bars<'a>(&'a str, &'a str, &'a [String], &'a [BarSeries], (f64, f64));
    impl Figure for Bars<'_> {
        fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()> {
            draw_bars(root, self.0, self.1, self.2, self.3, self.4)
        }
    }
    both(&Bars(title, y_label, categories, series, y_range))
}

fn draw_bars<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    y_label: &str,
    categories: &[String],
    series: &[BarSeries],
    ys: (f64, f64),
) -> Result<()> {
    root.fill(&WHITE).map_err(err)?;
    let n = categories.len().max(1);
    // Many categories: labels turned upright so they do not overlap.
    let upright = n > 6;
    // The legend goes below the bars, three entries a row: inside the plot
    // it would hide the 100% bars of the oracle.
    let rows = series.len().div_ceil(3) as u32;
    let (_, height) = root.dim_in_pixel();
    let (top, bottom) = root.split_vertically(height.saturating_sub(12 + 20 * rows));
    for (j, s) in series.iter().enumerate() {
        let (col, row) = ((j % 3) as i32, (j / 3) as i32);
        let (x, y) = (60 + col * 190, 4 + row * 20);
        let c = colour(j);
        bottom
            .draw(&Rectangle::new([(x, y + 3), (x + 12, y + 15)], c.filled()))
            .map_err(err)?;
        bottom
            .draw(&Text::new(
                s.label.clone(),
                (x + 18, y + 2),
                ("sans-serif", 13),
            ))
            .map_err(err)?;
    }
    let root = top;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(if upright { 110 } else { 40 })
        .y_label_area_size(52)
        .build_cartesian_2d(-0.5..n as f64 - 0.5, ys.0..ys.1)
        .map_err(err)?;
    let label_font = ("sans-serif", 12).into_font();
    let label_style = if upright {
        label_font.transform(FontTransform::Rotate90)
    } else {
        label_font
    };
    chart
        .configure_mesh()
        .disable_x_mesh()
        .y_desc(y_label)
        .x_labels(n + 1)
        .x_label_formatter(&|v| {
            let i = v.round();
            if (v - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < categories.len() {
                categories[i as usize].clone()
            } else {
                String::new()
            }
        })
        .y_label_formatter(&|v| short_number_with(*v, tick_decimals(ys.1 - ys.0)))
        .x_label_style(label_style)
        .y_label_style(("sans-serif", 13))
        .light_line_style(RGBColor(238, 238, 238))
        .draw()
        .map_err(err)?;
    let k = series.len().max(1) as f64;
    let w = 0.8 / k;
    for (j, s) in series.iter().enumerate() {
        let c = colour(j);
        let x0 = |i: usize| i as f64 - 0.4 + j as f64 * w;
        let bars: Vec<(usize, f64, f64)> = s
            .values
            .iter()
            .enumerate()
            .filter_map(|(i, v)| v.map(|(m, sd)| (i, m, sd)))
            .collect();
        chart
            .draw_series(
                bars.iter()
                    .map(|&(i, m, _)| Rectangle::new([(x0(i), ys.0), (x0(i) + w, m)], c.filled())),
            )
            .map_err(err)?;
        chart
            .draw_series(bars.iter().filter(|b| b.2 > 0.0).map(|&(i, m, sd)| {
                let x = x0(i) + w / 2.0;
                ErrorBar::new_vertical(x, m - sd, m, m + sd, BLACK.stroke_width(1), 6)
            }))
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Decimals a tick label on an axis spanning `span` needs so neighbouring
/// ticks read differently (plotters puts up to ~20 ticks on a 1-2-5 grid).
fn tick_decimals(span: f64) -> usize {
    if !(span.is_finite() && span > 0.0) {
        return 2;
    }
    (-(span / 20.0).log10()).ceil().clamp(0.0, 6.0) as usize
}

/// Tick labels that fit side by side: 200k, 1.5M, 0.25, -90; `decimals`
/// below 10,000 (trailing zeros trimmed).
fn short_number_with(v: f64, decimals: usize) -> String {
    let a = v.abs();
    // A tick a rounding error below zero (-0.1 + 2 · 0.05) would read "-0".
    // Zeros are trimmed after a decimal point only: "10" stays "10".
    let trim = |s: String| {
        let t = if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.')
        } else {
            &s
        };
        match t {
            "-0" => "0".to_string(),
            t => t.to_string(),
        }
    };
    if a >= 1e6 {
        format!("{}M", trim(format!("{:.2}", v / 1e6)))
    } else if a >= 1e4 {
        format!("{}k", trim(format!("{:.1}", v / 1e3)))
    } else {
        trim(format!("{v:.decimals$}"))
    }
}

/// The ninth of the plot that the lines cross least, for the legend, so that
/// it does not hide the drop of an SR-vs-drift curve or the rise of a
/// training curve. Each segment is sampled at 16 points.
fn emptiest_ninth(series: &[Series], xs: (f64, f64), ys: (f64, f64)) -> SeriesLabelPosition {
    use SeriesLabelPosition::*;
    let mut count = [[0usize; 3]; 3]; // [row from the top][column]
    let cell = |v: f64, (lo, hi): (f64, f64)| {
        (((v - lo) / (hi - lo) * 3.0).floor() as i64).clamp(0, 2) as usize
    };
    for s in series {
        let mut pts = s.points.clone();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let segments: Vec<_> = match pts.len() {
            1 => vec![(pts[0], pts[0])],
            _ => pts.windows(2).map(|w| (w[0], w[1])).collect(),
        };
        for (a, b) in segments {
            for k in 0..16 {
                let t = k as f64 / 15.0;
                let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
                count[2 - cell(y, ys)][cell(x, xs)] += 1;
            }
        }
    }
    // Ties go to the first: the usual corners before the middles.
    let order = [
        (UpperRight, 0, 2),
        (LowerRight, 2, 2),
        (UpperLeft, 0, 0),
        (LowerLeft, 2, 0),
        (LowerMiddle, 2, 1),
        (UpperMiddle, 0, 1),
        (MiddleRight, 1, 2),
        (MiddleLeft, 1, 0),
        (MiddleMiddle, 1, 1),
    ];
    let best = order.iter().min_by_key(|(_, r, c)| count[*r][*c]).unwrap();
    best.0.clone()
}

/// Lines of `series` (mean with ± std bars) against x.
pub fn line_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    y_range: Option<(f64, f64)>,
) -> Result<Plot> {
    struct Lines<'a>(&'a str, &'a str, &'a str, &'a [Series], Option<(f64, f64)>);
    impl Figure for Lines<'_> {
        fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()> {
            draw_lines(root, self.0, self.1, self.2, self.3, self.4)
        }
    }
    both(&Lines(title, x_label, y_label, series, y_range))
}

fn draw_scatter<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    groups: &[ScatterGroup],
) -> Result<()> {
    root.fill(&WHITE).map_err(err)?;
    let xs = range(
        groups.iter().flat_map(|g| g.points.iter().map(|p| p.0)),
        0.08,
    );
    let ys = range(
        groups.iter().flat_map(|g| g.points.iter().map(|p| p.1)),
        0.08,
    );
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(52)
        .right_y_label_area_size(0)
        .build_cartesian_2d(xs.0..xs.1, ys.0..ys.1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("PC 1")
        .y_desc("PC 2")
        .x_label_formatter(&|v| short_number_with(*v, tick_decimals(xs.1 - xs.0)))
        .y_label_formatter(&|v| short_number_with(*v, tick_decimals(ys.1 - ys.0)))
        .light_line_style(RGBColor(238, 238, 238))
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(err)?;
    for g in groups {
        let c = RGBColor(g.colour.0, g.colour.1, g.colour.2);
        chart
            .draw_series(
                g.points
                    .iter()
                    .map(|&p| Circle::new(p, 3, c.mix(0.8).filled())),
            )
            .map_err(err)?
            .label(g.label.clone())
            .legend(move |(x, y)| Circle::new((x + 8, y), 4, c.filled()));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 11))
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// A scatter of coloured groups (PCA coordinates).
pub fn scatter(title: &str, groups: &[ScatterGroup]) -> Result<Plot> {
    struct Points<'a>(&'a str, &'a [ScatterGroup]);
    impl Figure for Points<'_> {
        fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()> {
            draw_scatter(root, self.0, self.1)
        }
    }
    both(&Points(title, groups))
}

/// A colour for `t` in [0, 1]: cyclic hue wheel or blue → red.
pub fn ramp(t: f64, cyclic: bool) -> (u8, u8, u8) {
    let h = if cyclic {
        t.rem_euclid(1.0)
    } else {
        0.66 * (1.0 - t.clamp(0.0, 1.0))
    };
    let c = HSLColor(h, 0.75, 0.45).to_rgba();
    (c.0, c.1, c.2)
}

#[cfg(test)]
mod tests {
    #[test]
    fn tick_labels_are_short() {
        let l: Vec<String> = [
            0.0,
            -1e-17,
            0.05,
            -90.0,
            150.0,
            2048.0,
            200_000.0,
            1_000_000.0,
            1_500_000.0,
        ]
        .map(|v| super::short_number_with(v, 2))
        .to_vec();
        assert_eq!(
            l,
            ["0", "0", "0.05", "-90", "150", "2048", "200k", "1M", "1.5M"]
        );
    }

    #[test]
    fn neighbouring_ticks_of_a_narrow_axis_read_differently() {
        use super::{short_number_with, tick_decimals};
        // The report once labelled an axis from 0.195 to 0.215 "0.2 0.2 0.21".
        let d = tick_decimals(0.215 - 0.195);
        let labels: Vec<String> = [0.196, 0.198, 0.2, 0.202, 0.204]
            .map(|v| short_number_with(v, d))
            .to_vec();
        assert_eq!(labels, ["0.196", "0.198", "0.2", "0.202", "0.204"]);
        // Wide axes keep short labels.
        assert_eq!(tick_decimals(100.0), 0);
        assert_eq!(short_number_with(25.0, tick_decimals(100.0)), "25");
        // An SR axis 0-100 once read "1 2 ... 9 1": whole numbers keep their zeros.
        let sr: Vec<String> = [0.0, 10.0, 20.0, 100.0, -0.2]
            .map(|v| short_number_with(v, tick_decimals(100.0)))
            .to_vec();
        assert_eq!(sr, ["0", "10", "20", "100", "0"]);
        assert_eq!(short_number_with(0.05, tick_decimals(1.0)), "0.05");
    }

    #[test]
    fn legend_goes_where_no_line_is() {
        use super::{emptiest_ninth, Series, SeriesLabelPosition as P};
        let line = |points: &[(f64, f64)]| Series {
            label: "m".into(),
            points: points.iter().map(|&(x, y)| (x, y, 0.0)).collect(),
        };
        // SR against drift: high in the middle, falling at both sides.
        let sr = line(&[
            (-180.0, 0.0),
            (-90.0, 0.9),
            (0.0, 1.0),
            (90.0, 0.9),
            (180.0, 0.0),
        ]);
        let pos = emptiest_ninth(&[sr], (-180.0, 180.0), (0.0, 1.0));
        assert!(matches!(pos, P::LowerMiddle), "{pos:?}");
        // A training curve rising from the lower left.
        let curve = line(&[(0.0, 0.0), (0.5, 0.8), (1.0, 1.0)]);
        let pos = emptiest_ninth(&[curve], (0.0, 1.0), (0.0, 1.0));
        assert!(matches!(pos, P::LowerRight), "{pos:?}");
    }

    use super::*;

    #[test]
    fn charts_come_out_as_svg_and_png() {
        let s = vec![
            Series {
                label: "aap".into(),
                points: vec![(-0.1, 0.9, 0.05), (0.1, 0.8, 0.1), (0.4, 0.5, 0.0)],
            },
            Series {
                label: "embclip".into(),
                points: vec![(-0.1, 0.5, 0.0), (0.4, 0.1, 0.02)],
            },
        ];
        let p = line_chart("SR vs d_m", "d_m (m)", "SR", &s, Some((0.0, 1.0))).unwrap();
        assert!(
            p.svg.starts_with("<svg") && p.svg.contains("embclip"),
            "{}",
            &p.svg[..80]
        );
        assert_eq!(&p.png[1..4], b"PNG");
        let img = image::load_from_memory(&p.png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), SIZE);
        // Not blank: the lines and text put non-white pixels down.
        assert!(img.pixels().filter(|px| px.0 != [255, 255, 255]).count() > 2000);
        let g = vec![ScatterGroup {
            label: "30°".into(),
            colour: ramp(0.1, true),
            points: vec![(0.0, 1.0), (1.0, 0.5)],
        }];
        let p = scatter("probe", &g).unwrap();
        assert!(p.svg.contains("<circle"));
        // Bars: a model evaluated on one category only still gets its bar.
        let cats: Vec<String> = ["dm_+0.2", "dr_+90"].map(String::from).to_vec();
        let bars = vec![
            BarSeries {
                label: "aap".into(),
                values: vec![Some((66.0, 4.0)), Some((44.0, 0.0))],
            },
            BarSeries {
                label: "demo".into(),
                values: vec![None, Some((10.0, 0.0))],
            },
        ];
        let p = bar_chart("SR per split", "SR %", &cats, &bars, (0.0, 100.0)).unwrap();
        assert!(
            p.svg.contains("dr_+90") && p.svg.contains("demo"),
            "{}",
            p.svg
        );
        // Three bars (and two legend swatches) in the series' colours.
        let blue = p.svg.matches("#1F77B4").count();
        let red = p.svg.matches("#D62728").count();
        assert!(blue >= 2 && red >= 1, "{blue} {red}");
    }
}
