//! The figures of `cargo xtask report`: coverage curves, trajectories over
//! the final maps and option histograms, as PNG and SVG with the bundled
//! font.

use std::path::Path;

use agent::episode::class;
use agent::protocol::mean_ci;
use agent::EpisodeRecord;
use anyhow::{Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::report_data::{Group, Series};

static FONT: &[u8] = include_bytes!("../../data/fonts/DejaVuSans.ttf");

pub(crate) fn register_font() {
    // Registering twice is harmless; a bad font only loses the labels.
    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
}

pub(crate) fn curve(
    groups: &Group,
    xs: &[usize],
    f: impl Fn(&EpisodeRecord, usize) -> f64,
) -> Vec<(f64, f64, f64)> {
    xs.iter()
        .map(|&x| {
            let v: Vec<f64> = groups.episodes.iter().map(|e| f(e, x)).collect();
            let (m, ci) = mean_ci(&v);
            (x as f64, m, ci)
        })
        .collect()
}

/// Coverage of an episode once it has taken `k` forward actions.
pub(crate) fn coverage_at_length(e: &EpisodeRecord, k: usize) -> f64 {
    // forward_actions is non-decreasing: the last step with at most k forwards.
    let i = e.forward_actions.partition_point(|&f| (f as usize) <= k);
    if i == 0 {
        0.0
    } else {
        f64::from(e.coverage[i - 1])
    }
}

/// Series colour: the ten of the tab10 palette, repeating after ten series.
fn colour(i: usize) -> RGBColor {
    const P: [RGBColor; 10] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    P[i % P.len()]
}

/// An axis label for a count: whole numbers without a decimal point.
pub(crate) fn count_label(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{}", v as i64)
    } else {
        format!("{v}")
    }
}

/// A caption line under a figure: what it shows, in one sentence.
fn caption_line<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    text: &str,
) -> Result<DrawingArea<DB, Shift>>
where
    DB::ErrorType: 'static,
{
    let h = root.dim_in_pixel().1;
    let (main, foot) = root.split_vertically(h.saturating_sub(CAPTION_PX));
    foot.draw(&Text::new(
        text.to_string(),
        (10, 4),
        ("sans-serif", 13).into_font().color(&RGBColor(60, 60, 60)),
    ))
    .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok(main)
}

/// Height of a figure's caption line, pixels.
pub(crate) const CAPTION_PX: u32 = 24;

/// Coverage curves (mean with a 95 % band, clipped to [0, 1]) with a
/// legend, and `caption` under the chart.
/// The y axis' name, written level in the area's top-left corner (the
/// bitmap backend spaces rotated glyphs unevenly: "cov erage").
fn y_name<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, name: &str) -> Result<()>
where
    DB::ErrorType: 'static,
{
    area.draw(&Text::new(
        name.to_string(),
        (6, 4),
        ("sans-serif", 13).into_font(),
    ))
    .map_err(|e| anyhow::anyhow!("{e:?}"))
}

pub(crate) fn line_chart<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    xlabel: &str,
    series: &[Series],
    caption: &str,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let root = &caption_line(root, caption)?;
    let xmax = series
        .iter()
        .flat_map(|(_, s)| s.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..xmax, 0.0..1.0)
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    chart
        .configure_mesh()
        .x_desc(xlabel)
        // Every x axis here counts (steps, actions, episodes).
        .x_label_formatter(&|v| count_label(*v))
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    y_name(root, "coverage")?;
    for (i, (name, pts)) in series.iter().enumerate() {
        let c = colour(i);
        let band: Vec<(f64, f64)> = pts
            .iter()
            .map(|p| (p.0, (p.1 + p.2).min(1.0)))
            .chain(pts.iter().rev().map(|p| (p.0, (p.1 - p.2).max(0.0))))
            .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(band, c.mix(0.2))))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|p| (p.0, p.1)),
                c.stroke_width(2),
            ))
            .map_err(|e| anyhow::anyhow!("{e:?}"))?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    root.present().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok(())
}

const CLASS_RGB: [RGBColor; 6] = [
    RGBColor(255, 255, 255), // unexplored, not explorable
    RGBColor(180, 215, 240), // free, explored
    RGBColor(60, 60, 60),    // obstacle
    RGBColor(250, 160, 40),  // frontier
    RGBColor(120, 190, 120), // visited
    RGBColor(236, 226, 240), // explorable, not explored
];

/// Final maps with the trajectory, one panel per episode, cropped to the
/// explored region; cells drawn as row runs.
pub(crate) fn trajectories<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    eps: &[&EpisodeRecord],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("{e:?}");
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(err)?;
    let h = root.dim_in_pixel().1;
    let (root, key) = root.split_vertically(h.saturating_sub(KEY_PX));
    draw_key(&key)?;
    let panels = root.split_evenly((1, eps.len().max(1)));
    for (panel, e) in panels.iter().zip(eps) {
        let m = &e.final_map;
        let cells = m.decode();
        let (mut r0, mut r1, mut c0, mut c1) = (m.rows, 0, m.cols, 0);
        for (i, &k) in cells.iter().enumerate() {
            if k != class::UNEXPLORED {
                let (r, c) = (i / m.cols, i % m.cols);
                r0 = r0.min(r);
                r1 = r1.max(r);
                c0 = c0.min(c);
                c1 = c1.max(c);
            }
        }
        if r0 > r1 {
            continue;
        }
        let side = (r1 - r0).max(c1 - c0) + 10;
        let (rc, cc) = ((r0 + r1) / 2, (c0 + c1) / 2);
        let (rs, cs) = (rc.saturating_sub(side / 2), cc.saturating_sub(side / 2));
        let cov = e.coverage.last().copied().unwrap_or(0.0);
        let mut chart = ChartBuilder::on(panel)
            .caption(
                format!("{} #{}: {:.2}", e.scene, e.index, cov),
                ("sans-serif", 14),
            )
            .margin(6)
            .build_cartesian_2d(0.0..side as f64, side as f64..0.0)
            .map_err(err)?;
        let mut rects = Vec::new();
        for r in rs..(rs + side).min(m.rows) {
            let row = &cells[r * m.cols..(r + 1) * m.cols];
            let mut c = cs;
            let end = (cs + side).min(m.cols);
            while c < end {
                let k = row[c];
                let mut c2 = c + 1;
                while c2 < end && row[c2] == k {
                    c2 += 1;
                }
                if k != class::UNEXPLORED {
                    let (x0, y0) = ((c - cs) as f64, (r - rs) as f64);
                    rects.push(Rectangle::new(
                        [(x0, y0), ((c2 - cs) as f64, y0 + 1.0)],
                        // A class this build does not know is drawn as unexplored.
                        CLASS_RGB.get(k as usize).copied().unwrap_or(WHITE).filled(),
                    ));
                }
                c = c2;
            }
        }
        chart.draw_series(rects).map_err(err)?;
        let to_cell = |p: &[f32; 2]| {
            (
                f64::from((p[0] - m.origin_x) / m.cell_m) - cs as f64,
                f64::from((p[1] - m.origin_z) / m.cell_m) - rs as f64,
            )
        };
        let path: Vec<(f64, f64)> = std::iter::once(to_cell(&[e.start.x, e.start.z]))
            .chain(e.trajectory.iter().map(to_cell))
            .collect();
        chart
            .draw_series(LineSeries::new(path, PATH_RGB.stroke_width(2)))
            .map_err(err)?;
        let s = to_cell(&[e.start.x, e.start.z]);
        chart
            .draw_series(std::iter::once(Circle::new(s, 4, START_RGB.filled())))
            .map_err(err)?;
        if let Some(end) = e.trajectory.last().map(to_cell) {
            chart
                .draw_series(std::iter::once(TriangleMarker::new(
                    end,
                    6,
                    END_RGB.filled(),
                )))
                .map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

const PATH_RGB: RGBColor = RGBColor(200, 30, 30);
const START_RGB: RGBColor = RGBColor(20, 20, 160);
const END_RGB: RGBColor = RGBColor(20, 150, 60);

/// Height of the trajectory figure's key, pixels.
const KEY_PX: u32 = 28;

/// The trajectory figure's key: the map classes, the path, start and end.
fn draw_key<DB: DrawingBackend>(key: &DrawingArea<DB, Shift>) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("{e:?}");
    let font = ("sans-serif", 13).into_font();
    let mut x = 10i32;
    let items: [(&str, RGBColor); 5] = [
        ("explored free", CLASS_RGB[class::FREE as usize]),
        ("obstacle", CLASS_RGB[class::OBSTACLE as usize]),
        ("frontier", CLASS_RGB[class::FRONTIER as usize]),
        ("explorable, missed", CLASS_RGB[class::UNSEEN as usize]),
        ("path", PATH_RGB),
    ];
    for (name, c) in items {
        key.draw(&Rectangle::new([(x, 8), (x + 14, 20)], c.filled()))
            .map_err(err)?;
        key.draw(&Rectangle::new(
            [(x, 8), (x + 14, 20)],
            BLACK.stroke_width(1),
        ))
        .map_err(err)?;
        key.draw(&Text::new(name.to_string(), (x + 18, 8), font.clone()))
            .map_err(err)?;
        x += 26 + 8 * name.len() as i32;
    }
    key.draw(&Circle::new((x + 6, 14), 4, START_RGB.filled()))
        .map_err(err)?;
    key.draw(&Text::new("start".to_string(), (x + 14, 8), font.clone()))
        .map_err(err)?;
    x += 60;
    key.draw(&TriangleMarker::new((x + 6, 14), 6, END_RGB.filled()))
        .map_err(err)?;
    key.draw(&Text::new("end".to_string(), (x + 14, 8), font))
        .map_err(err)?;
    Ok(())
}

/// Up to `k` episodes for the trajectory figure, each from another scene
/// while scenes last (the first episode of each, in order), then the rest.
pub(crate) fn trajectory_panels(eps: &[EpisodeRecord], k: usize) -> Vec<&EpisodeRecord> {
    let mut out: Vec<&EpisodeRecord> = Vec::new();
    for e in eps {
        if out.len() < k && !out.iter().any(|o| o.scene == e.scene) {
            out.push(e);
        }
    }
    for e in eps {
        if out.len() < k && !out.iter().any(|o| std::ptr::eq(*o, e)) {
            out.push(e);
        }
    }
    out
}

/// Options chosen per macro-step (first episodes) and their histogram.
pub(crate) fn options<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    g: &Group,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("{e:?}");
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(err)?;
    let (left, right) = root.split_horizontally((60).percent_width());
    let seqs: Vec<Vec<u8>> = g
        .episodes
        .iter()
        .take(5)
        .map(|e| e.macros.iter().filter_map(|m| m.option).collect())
        .collect();
    let n = seqs.iter().map(Vec::len).max().unwrap_or(1).max(1);
    let mut chart = ChartBuilder::on(&left)
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(0..n, -0.5..(seqs.len() as f64 - 0.5))
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_y_mesh()
        .x_desc("macro-step")
        .y_labels(seqs.len().max(2))
        // Episodes are whole numbers: blank the axis' in-between ticks.
        .y_label_formatter(&|v| {
            if (v - v.round()).abs() < 1e-6 && *v >= 0.0 {
                format!("{}", v.round() as i64)
            } else {
                String::new()
            }
        })
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(err)?;
    y_name(&left, &format!("episode (first {})", seqs.len()))?;
    for (i, s) in seqs.iter().enumerate() {
        chart
            .draw_series(s.iter().enumerate().map(|(k, &o)| {
                Rectangle::new(
                    [(k, i as f64 - 0.4), (k + 1, i as f64 + 0.4)],
                    colour(o as usize).filled(),
                )
            }))
            .map_err(err)?;
    }
    let counts = option_counts(g);
    let total = counts.iter().sum::<usize>().max(1);
    let max = counts.iter().copied().max().unwrap_or(1).max(1);
    let mut hist = ChartBuilder::on(&right)
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d((0..1usize).into_segmented(), 0..max + max / 8 + 1)
        .map_err(err)?;
    hist.configure_mesh()
        .disable_x_mesh()
        .x_desc(format!("option, all {} episodes", g.episodes.len()))
        .x_label_formatter(&|v| match v {
            SegmentValue::CenterOf(0) => "navigate".into(),
            SegmentValue::CenterOf(1) => "look around".into(),
            _ => String::new(),
        })
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(err)?;
    y_name(&right, "macro-steps")?;
    hist.draw_series(counts.iter().enumerate().map(|(o, &c)| {
        let mut bar = Rectangle::new(
            [(SegmentValue::Exact(o), 0), (SegmentValue::Exact(o + 1), c)],
            colour(o).filled(),
        );
        bar.set_margin(0, 0, 12, 12);
        bar
    }))
    .map_err(err)?;
    hist.draw_series(counts.iter().enumerate().map(|(o, &c)| {
        Text::new(
            format!("{c} ({:.1} %)", 100.0 * c as f64 / total as f64),
            (SegmentValue::CenterOf(o), c + max / 60),
            ("sans-serif", 12)
                .into_font()
                .color(&BLACK)
                .pos(Pos::new(HPos::Center, VPos::Bottom)),
        )
    }))
    .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// Macro-steps per option (0 navigate, 1 look around) over all of a
/// group's episodes.
pub(crate) fn option_counts(g: &Group) -> [usize; 2] {
    let mut counts = [0usize; 2];
    for m in g.episodes.iter().flat_map(|e| &e.macros) {
        if let Some(o) = m.option {
            counts[(o as usize).min(1)] += 1;
        }
    }
    counts
}

pub(crate) fn save_png(path: &Path, w: u32, h: u32, buf: Vec<u8>) -> Result<()> {
    let img = image::RgbImage::from_raw(w, h, buf).context("PNG buffer size")?;
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )?;
    crate::write_atomic(path, &bytes)
}
