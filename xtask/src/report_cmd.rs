//! `cargo xtask report DIR...`: the paper's table and figures from
//! evaluation results (`DIR/results.json` of `cargo xtask eval`).
//!
//! Writes `table.md` (coverage at 500 and 1000 steps per method and dataset,
//! mean with a 95 % confidence interval over episodes, and the episode
//! count), and as PNG and SVG: coverage vs time steps, coverage vs
//! trajectory length (forward actions), the trajectories drawn over the
//! final maps, and for methods with options the option chosen per
//! macro-step and a histogram of the choices; for learned option policies
//! `table.md` also gets the option values they chose on (how often
//! V(look) > V(navigate), the gap's distribution). With `--runs`, also the
//! training curves of `cargo xtask train` runs (`DIR/metrics.jsonl`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use agent::episode::class;
use agent::{EnvConfig, EpisodeRecord, MacroAction};
use anyhow::{bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use agent::protocol::{coverage_at as at, mean_ci, paired as paired_at, pairs, Results};

/// Arguments of `cargo xtask report`.
#[derive(clap::Args, Debug, Clone)]
pub struct ReportArgs {
    /// Evaluation folders (each with a results.json).
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    /// Output folder (default: the first input folder).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Episodes drawn in each trajectory figure (0: no trajectory figures).
    #[arg(long, default_value_t = 4)]
    pub trajectories: usize,
    /// Training runs (`cargo xtask train --out` folders) whose learning
    /// curves to draw (`training_curves.png`), comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub runs: Vec<PathBuf>,
    /// Also compare every other method with these (comma-separated), episode
    /// by episode (same scene, start pose and seed), per dataset: the mean
    /// paired difference with its 95 % half-width, and how many episodes
    /// each side won. Tighter than comparing the two means' intervals.
    #[arg(long, value_delimiter = ',')]
    pub baseline: Vec<String>,
}

/// Episodes averaged in each point of a training curve.
const TRAIN_WINDOW: usize = 40;

/// A run's learning curve: final coverage of its training episodes in the
/// order they finished, as a trailing mean over [`TRAIN_WINDOW`] episodes
/// with a 95 % band, against the number of finished episodes.
fn training_curve(run: &Path) -> Result<Series> {
    let path = run.join("metrics.jsonl");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let mut finished = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{} line {}: not JSON", path.display(), i + 1))?;
        let cov = v["finished_coverage"].as_array().with_context(|| {
            format!(
                "{} line {}: no finished_coverage array",
                path.display(),
                i + 1
            )
        })?;
        finished.extend(cov.iter().filter_map(serde_json::Value::as_f64));
    }
    if finished.is_empty() {
        bail!("{}: no finished training episode", path.display());
    }
    let step = (finished.len() / 150).max(1);
    let pts = (1..=finished.len())
        .filter(|k| k % step == 0 || *k == finished.len())
        .map(|k| {
            let (m, ci) = mean_ci(&finished[k.saturating_sub(TRAIN_WINDOW)..k]);
            (k as f64, m, ci)
        })
        .collect();
    let name = run
        .file_name()
        .map_or_else(|| run.display().to_string(), |n| n.to_string_lossy().into());
    Ok((name, pts))
}

static FONT: &[u8] = include_bytes!("../../data/fonts/DejaVuSansMono.ttf");

fn register_font() {
    // Registering twice is harmless; a bad font only loses the labels.
    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
}

/// A (method, dataset) group of episodes.
struct Group {
    method: String,
    dataset: String,
    /// The environment its results ran in (`load` refuses a group
    /// whose files differ).
    env: EnvConfig,
    episodes: Vec<EpisodeRecord>,
}

fn load(dirs: &[PathBuf]) -> Result<Vec<Group>> {
    let mut groups: BTreeMap<(String, String), (EnvConfig, Vec<EpisodeRecord>)> = BTreeMap::new();
    for d in dirs {
        let path = d.join("results.json");
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let r: Results = serde_json::from_slice(&bytes)
            .with_context(|| format!("{}: not an eval results file", path.display()))?;
        if r.episodes.is_empty() {
            bail!("{}: no episodes", path.display());
        }
        let g = groups
            .entry((r.method.clone(), r.dataset.clone()))
            .or_insert_with(|| (r.env, Vec::new()));
        if g.0 != r.env {
            bail!(
                "{}: {} on {} ran in another environment than the results of the same name before it ({} against {}); give one run its own --label",
                path.display(),
                r.method,
                r.dataset,
                describe_env(&r.env),
                describe_env(&g.0)
            );
        }
        g.1.extend(r.episodes);
    }
    Ok(groups
        .into_iter()
        .map(|((method, dataset), (env, episodes))| Group {
            method,
            dataset,
            env,
            episodes,
        })
        .collect())
}

/// The settings that set what a step can see, in words.
fn describe_env(e: &EnvConfig) -> String {
    format!(
        "{:.0} degree field of view, depth to {} m mapped to {} m, map {} x {} cells of {} m, steps of {} m and {:.1} degrees",
        e.sensor.hfov_deg,
        e.sensor.max_depth_m,
        e.map.max_range_m,
        e.map.size,
        e.map.size,
        e.map.cell_m,
        e.actions.forward_m,
        e.actions.turn_rad.to_degrees()
    )
}

/// A note listing each group's environment when they are not all the same.
fn env_note(groups: &[Group]) -> String {
    if groups.windows(2).all(|w| w[0].env == w[1].env) {
        return String::new();
    }
    let mut s = String::from("\nThese results ran in different environments:\n\n");
    for g in groups {
        s += &format!(
            "- {} on {}: {}\n",
            g.method,
            g.dataset,
            describe_env(&g.env)
        );
    }
    s
}

fn table(groups: &[Group]) -> String {
    let mut s = String::from(
        "| Method | Dataset | Episodes | Coverage @ 500 | Coverage @ 1000 | Covered m2 @ 500 | Covered m2 @ 1000 |\n|---|---|---|---|---|---|---|\n",
    );
    let cell = |xs: Vec<f64>, digits: usize| {
        if xs.is_empty() {
            return "-".to_string();
        }
        let (m, ci) = mean_ci(&xs);
        format!("{m:.digits$} ± {ci:.digits$}")
    };
    for g in groups {
        let cov = |k: usize| {
            g.episodes
                .iter()
                .filter_map(|e| at(e, k))
                .collect::<Vec<_>>()
        };
        let m2 = |k: usize| {
            g.episodes
                .iter()
                .filter(|e| e.coverage_m2.len() >= k)
                .map(|e| f64::from(e.coverage_m2[k - 1]))
                .collect::<Vec<_>>()
        };
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            g.method,
            g.dataset,
            g.episodes.len(),
            cell(cov(500), 3),
            cell(cov(1000), 3),
            cell(m2(500), 1),
            cell(m2(1000), 1)
        );
    }
    s += "\nCoverage = explored part of the explorable area (navigable floor reachable from the start); mean ± 95 % confidence half-width over episodes.\n";
    s
}

/// Coverage differences `method - baseline` at 500 and 1000 steps over
/// the episodes both ran (same dataset, scene, start index, seed and start
/// pose), for every other method on a dataset the baseline has. Empty when
/// `baseline` names no group.
fn paired(groups: &[Group], baseline: &str) -> String {
    let mut rows = String::new();
    for b in groups.iter().filter(|g| g.method == baseline) {
        for g in groups
            .iter()
            .filter(|g| g.dataset == b.dataset && g.method != baseline)
        {
            let pairs = pairs(&g.episodes, &b.episodes);
            let cell = |k: usize| match paired_at(&pairs, k) {
                None => "- | -".to_string(),
                Some(p) => format!(
                    "{:+.3} ± {:.3} | {} / {} / {}",
                    p.mean, p.ci, p.better, p.equal, p.worse
                ),
            };
            rows += &format!(
                "| {} | {} | {} | {} | {} |\n",
                g.method,
                g.dataset,
                pairs.len(),
                cell(500),
                cell(1000)
            );
        }
    }
    if rows.is_empty() {
        return String::new();
    }
    format!(
        "\nPaired with `{baseline}` (the same episodes): coverage difference, method - {baseline}, mean ± 95 % half-width; episodes better / equal / worse.\n\n| Method | Dataset | Paired episodes | Difference @ 500 | Better / equal / worse @ 500 | Difference @ 1000 | Better / equal / worse @ 1000 |\n|---|---|---|---|---|---|---|\n{rows}"
    )
}

/// Mean and band (95 % CI) of a per-episode curve sampled at `xs`.
/// The option values the learned option policies chose on, per method and
/// dataset: at how many decisions `V(s, look) > V(s, navigate)`, and the
/// distribution of that gap (at every decision, and at each episode's
/// first). Empty when no record carries values.
fn value_gaps(groups: &[Group]) -> String {
    let mut s = String::new();
    for g in groups {
        let mut gaps = Vec::new();
        let mut first = Vec::new();
        let mut looks = 0usize;
        for e in &g.episodes {
            for (k, m) in e.macros.iter().enumerate() {
                if let Some(v) = m.values {
                    let gap = f64::from(v[1]) - f64::from(v[0]);
                    gaps.push(gap);
                    if k == 0 {
                        first.push(gap);
                    }
                    looks += usize::from(m.option == Some(1));
                }
            }
        }
        if gaps.is_empty() {
            continue;
        }
        if s.is_empty() {
            s += "\n| Method | Dataset | Decisions | Look-around taken | V(look) > V(nav) | gap median | gap 5 % / 95 % | gap at the first decision |\n|---|---|---|---|---|---|---|---|\n";
        }
        let above = gaps.iter().filter(|&&x| x > 0.0).count();
        gaps.sort_by(f64::total_cmp);
        let q = |p: f64| gaps[((gaps.len() - 1) as f64 * p).round() as usize];
        let (fm, fci) = mean_ci(&first);
        s += &format!(
            "| {} | {} | {} | {} | {} ({:.1} %) | {:+.4} | {:+.4} / {:+.4} | {:+.4} ± {:.4} |\n",
            g.method,
            g.dataset,
            gaps.len(),
            looks,
            above,
            100.0 * above as f64 / gaps.len() as f64,
            q(0.5),
            q(0.05),
            q(0.95),
            fm,
            fci
        );
    }
    if !s.is_empty() {
        s += "\nGap = V(s, look around) - V(s, navigate) at each decision (every macro-step: keep or choose), in the values' unit (discounted coverage fraction); the greedy policy over options chooses look-around only where it is positive.\n";
    }
    s
}

/// How each method's macro-actions went: navigations, their mean length
/// in atomic steps and the share that ended without a step (a goal given
/// up or reached at once), look-arounds chosen by a policy, and the other
/// rotations (the frontier agent's sweeps, or a learned policy's full turn
/// when no frontier is left). Empty when no record has macro-actions.
fn navigation_stats(groups: &[Group]) -> String {
    let mut s = String::new();
    for g in groups {
        let (mut all, mut navs, mut steps, mut idle, mut looks, mut turns) = (0, 0, 0, 0, 0, 0);
        for m in g.episodes.iter().flat_map(|e| &e.macros) {
            all += 1;
            match m.action {
                MacroAction::Navigate { .. } => {
                    navs += 1;
                    steps += m.steps;
                    idle += usize::from(m.steps == 0);
                }
                MacroAction::Rotate { .. } if m.option == Some(1) => looks += 1,
                MacroAction::Rotate { .. } => turns += 1,
            }
        }
        if all == 0 {
            continue;
        }
        if s.is_empty() {
            s += "\n| Method | Dataset | Macro-actions | Navigations | Steps per navigation | Navigations without a step | Look-arounds chosen | Other rotations |\n|---|---|---|---|---|---|---|---|\n";
        }
        let per = |a: usize| {
            if navs == 0 {
                0.0
            } else {
                a as f64 / navs as f64
            }
        };
        s += &format!(
            "| {} | {} | {all} | {navs} | {:.1} | {:.1} % | {looks} | {turns} |\n",
            g.method,
            g.dataset,
            per(steps),
            100.0 * per(idle),
        );
    }
    if !s.is_empty() {
        s += "\nOther rotations: the frontier agent's sweeps, or a learned policy's full turn when no frontier is left.\n";
    }
    s
}

fn curve(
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
fn coverage_at_length(e: &EpisodeRecord, k: usize) -> f64 {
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

type Series = (String, Vec<(f64, f64, f64)>);

/// An axis label for a count: whole numbers without a decimal point.
fn count_label(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{}", v as i64)
    } else {
        format!("{v}")
    }
}

fn line_chart<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    xlabel: &str,
    series: &[Series],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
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
        .y_desc("coverage")
        // Every x axis here counts (steps, actions, episodes).
        .x_label_formatter(&|v| count_label(*v))
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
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

const CLASS_RGB: [RGBColor; 5] = [
    RGBColor(255, 255, 255), // unexplored
    RGBColor(180, 215, 240), // free, explored
    RGBColor(60, 60, 60),    // obstacle
    RGBColor(250, 160, 40),  // frontier
    RGBColor(120, 190, 120), // visited
];

/// Final maps with the trajectory, one panel per episode, cropped to the
/// explored region; cells drawn as row runs.
fn trajectories<DB: DrawingBackend>(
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
                        CLASS_RGB[k as usize].filled(),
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
            .draw_series(LineSeries::new(path, RGBColor(200, 30, 30).stroke_width(2)))
            .map_err(err)?;
        let s = to_cell(&[e.start.x, e.start.z]);
        chart
            .draw_series(std::iter::once(Circle::new(
                s,
                4,
                RGBColor(20, 20, 160).filled(),
            )))
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// Options chosen per macro-step (first episodes) and their histogram.
fn options<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, title: &str, g: &Group) -> Result<()>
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
        .y_desc(format!("episode (first {})", seqs.len()))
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
        .y_desc("macro-steps")
        .x_label_formatter(&|v| match v {
            SegmentValue::CenterOf(0) => "navigate".into(),
            SegmentValue::CenterOf(1) => "look around".into(),
            _ => String::new(),
        })
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(err)?;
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
fn option_counts(g: &Group) -> [usize; 2] {
    let mut counts = [0usize; 2];
    for m in g.episodes.iter().flat_map(|e| &e.macros) {
        if let Some(o) = m.option {
            counts[(o as usize).min(1)] += 1;
        }
    }
    counts
}

fn save_png(path: &Path, w: u32, h: u32, buf: Vec<u8>) -> Result<()> {
    let img = image::RgbImage::from_raw(w, h, buf).context("PNG buffer size")?;
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )?;
    crate::write_atomic(path, &bytes)
}

macro_rules! figure {
    ($out:expr, $name:expr, ($w:expr, $h:expr), |$root:ident| $body:expr) => {{
        let (w, h): (u32, u32) = ($w, $h);
        let mut buf = vec![0u8; (w * h * 3) as usize];
        {
            let $root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            $body?;
        }
        save_png(&$out.join(format!("{}.png", $name)), w, h, buf)?;
        let mut svg = String::new();
        {
            let $root = SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area();
            $body?;
        }
        crate::write_atomic(&$out.join(format!("{}.svg", $name)), svg.as_bytes())?;
    }};
}

/// Runs the command.
pub fn run(a: &ReportArgs) -> Result<()> {
    register_font();
    let groups = load(&a.dirs)?;
    let out = a.out.clone().unwrap_or_else(|| a.dirs[0].clone());
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut t =
        table(&groups) + &env_note(&groups) + &navigation_stats(&groups) + &value_gaps(&groups);
    for b in &a.baseline {
        if !groups.iter().any(|g| &g.method == b) {
            bail!(
                "--baseline {b}: no such method in the results (methods: {})",
                groups
                    .iter()
                    .map(|g| g.method.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        t += &paired(&groups, b);
    }
    crate::write_atomic(&out.join("table.md"), t.as_bytes())?;
    print!("{t}");
    let steps = groups
        .iter()
        .flat_map(|g| g.episodes.iter().map(|e| e.coverage.len()))
        .max()
        .unwrap_or(1);
    let xs: Vec<usize> = (1..=steps)
        .step_by((steps / 200).max(1))
        .chain(std::iter::once(steps))
        .collect();
    let by_steps: Vec<Series> = groups
        .iter()
        .map(|g| {
            (
                format!("{} ({})", g.method, g.dataset),
                curve(g, &xs, |e, k| at(e, k).unwrap_or(0.0)),
            )
        })
        .collect();
    figure!(out, "coverage_vs_steps", (800, 520), |root| line_chart(
        &root,
        "Coverage vs time steps",
        "time steps",
        &by_steps
    ));
    let max_len = groups
        .iter()
        .flat_map(|g| {
            g.episodes
                .iter()
                .map(|e| e.forward_actions.last().copied().unwrap_or(0) as usize)
        })
        .max()
        .unwrap_or(1)
        .max(1);
    let ls: Vec<usize> = (0..=max_len).step_by((max_len / 200).max(1)).collect();
    let by_len: Vec<Series> = groups
        .iter()
        .map(|g| {
            (
                format!("{} ({})", g.method, g.dataset),
                curve(g, &ls, coverage_at_length),
            )
        })
        .collect();
    figure!(out, "coverage_vs_length", (800, 520), |root| line_chart(
        &root,
        "Coverage vs trajectory length",
        "forward actions",
        &by_len
    ));
    for g in &groups {
        let eps: Vec<&EpisodeRecord> = g.episodes.iter().take(a.trajectories).collect();
        if !eps.is_empty() {
            let name = format!("trajectories_{}_{}", g.method, g.dataset);
            let title = format!("{} on {}: final maps and trajectories", g.method, g.dataset);
            figure!(out, name, (300 * eps.len() as u32, 340), |root| {
                trajectories(&root, &title, &eps)
            });
        }
        if g.episodes
            .iter()
            .any(|e| e.macros.iter().any(|m| m.option.is_some()))
        {
            let name = format!("options_{}_{}", g.method, g.dataset);
            let title = format!("{} on {}: options per macro-step", g.method, g.dataset);
            figure!(out, name, (900, 360), |root| options(&root, &title, g));
        }
    }
    if !a.runs.is_empty() {
        let series = a
            .runs
            .iter()
            .map(|r| training_curve(r))
            .collect::<Result<Vec<_>>>()?;
        let title = format!("Training: final coverage, mean of the last {TRAIN_WINDOW} episodes");
        figure!(out, "training_curves", (800, 520), |root| line_chart(
            &root,
            &title,
            "training episodes",
            &series
        ));
    }
    eprintln!("wrote table.md and figures (PNG, SVG) to {}", out.display());
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// An episode record whose macro-actions carry `values` (None = no
    /// values recorded), each taking option `options[k]`.
    fn episode_with(values: &[Option<[f32; 2]>], options: &[u8]) -> EpisodeRecord {
        let macros: Vec<String> = values
            .iter()
            .zip(options)
            .enumerate()
            .map(|(k, (v, o))| {
                let v = v.map_or(String::new(), |v| format!(",\"values\":[{},{}]", v[0], v[1]));
                format!("{{\"step\":{k},\"option\":{o},\"action\":{{\"Rotate\":{{\"angle_rad\":1.0}}}},\"status\":\"Done\",\"steps\":1,\"reward\":0.0{v}}}")
            })
            .collect();
        let json = format!(
            "{{\"method\":\"full\",\"dataset\":\"d\",\"scene\":\"s\",\"index\":0,\"seed\":0,\"start\":{{\"x\":0,\"z\":0,\"yaw\":0}},\"explorable_m2\":1,\"coverage\":[0.5],\"coverage_m2\":[0.5],\"forward_actions\":[0],\"path_m\":[0],\"trajectory\":[[0,0]],\"macros\":[{}],\"ended\":\"budget\",\"steps_taken\":1,\"final_map\":{{\"rows\":1,\"cols\":1,\"cell_m\":0.05,\"origin_x\":0,\"origin_z\":0,\"rle\":[]}}}}",
            macros.join(",")
        );
        serde_json::from_str(&json).unwrap()
    }

    #[test]
    fn navigation_stats_count_steps_idle_navigations_and_rotations() {
        // Five macro-actions: navigations of 0, 4 and 0 steps, a rotation
        // chosen as look-around (option 1), and one that was not (option 0:
        // no frontier left).
        let mut e = episode_with(&[None; 5], &[0, 0, 0, 1, 0]);
        for (m, steps) in e.macros.iter_mut().zip([0, 4, 0]) {
            m.action = MacroAction::Navigate { goal: (1, 2) };
            m.steps = steps;
        }
        let g = Group {
            env: EnvConfig::default(),
            method: "full".into(),
            dataset: "d".into(),
            episodes: vec![e],
        };
        let t = navigation_stats(std::slice::from_ref(&g));
        let row = t.lines().find(|l| l.starts_with("| full")).unwrap();
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        // 4 steps over 3 navigations; 2 of 3 without a step.
        assert_eq!(&cells[3..9], &["5", "3", "1.3", "66.7 %", "1", "1"]);
        let none = Group {
            env: EnvConfig::default(),
            episodes: vec![],
            ..g
        };
        assert_eq!(navigation_stats(&[none]), "");
    }

    #[test]
    fn option_counts_add_up_every_episode_and_skip_unrecorded_options() {
        let a = episode_with(&[None; 4], &[0, 1, 1, 0]);
        let mut b = episode_with(&[None; 3], &[1, 0, 0]);
        // A macro-step without an option (a scripted method's) counts for none.
        b.macros[2].option = None;
        let g = Group {
            env: EnvConfig::default(),
            method: "full".into(),
            dataset: "d".into(),
            episodes: vec![a, b],
        };
        assert_eq!(option_counts(&g), [3, 3]);
        assert_eq!(count_label(20.0), "20");
        assert_eq!(count_label(2.5), "2.5");
        // The histogram is drawn from them: render it and the episode strip.
        register_font();
        let mut svg = String::new();
        {
            let root = SVGBackend::with_string(&mut svg, (900, 360)).into_drawing_area();
            options(&root, "t", &g).unwrap();
        }
        assert!(svg.contains("look around") && svg.contains("3 (50.0 %)"));
    }

    #[test]
    fn value_gaps_count_and_order_the_recorded_option_values() {
        // Gaps (look - nav): +0.25, -0.5, -0.25 in one episode, -0.75 in
        // a second, whose other macro-step has no values.
        let e1 = episode_with(
            &[Some([0.0, 0.25]), Some([1.0, 0.5]), Some([0.5, 0.25])],
            &[1, 0, 0],
        );
        let e2 = episode_with(&[Some([1.0, 0.25]), None], &[0, 1]);
        let g = Group {
            env: EnvConfig::default(),
            method: "full".into(),
            dataset: "d".into(),
            episodes: vec![e1, e2],
        };
        let t = value_gaps(std::slice::from_ref(&g));
        let row = t.lines().find(|l| l.starts_with("| full")).unwrap();
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        // Decisions, look-arounds taken among them, gaps above zero.
        assert_eq!(cells[3], "4");
        assert_eq!(cells[4], "1");
        assert_eq!(cells[5], "1 (25.0 %)");
        // Sorted gaps -0.75, -0.5, -0.25, +0.25: the median index rounds
        // (3 * 0.5 = 1.5 -> 2), 5 % -> index 0, 95 % -> index 3.
        assert_eq!(cells[6], "-0.2500");
        assert_eq!(cells[7], "-0.7500 / +0.2500");
        // First decisions: +0.25 and -0.75, mean -0.25.
        assert!(cells[8].starts_with("-0.2500 ± "), "{}", cells[8]);
        // Records without values give no table.
        let plain = Group {
            env: EnvConfig::default(),
            method: "frontier".into(),
            dataset: "d".into(),
            episodes: vec![episode_with(&[None], &[0])],
        };
        assert_eq!(value_gaps(&[plain]), "");
    }

    #[test]
    fn paired_differences_match_episodes_by_start_and_count_wins() {
        // Coverage after 500 and 1000 steps per episode (the curve is
        // constant after step 500).
        let ep = |method: &str, index: usize, c500: f32, c1000: f32| {
            let mut e = episode_with(&[None], &[0]);
            e.method = method.into();
            e.index = index;
            e.coverage = vec![c500; 500];
            e.coverage.extend(vec![c1000; 500]);
            e
        };
        let group = |method: &str, eps: Vec<EpisodeRecord>| Group {
            env: EnvConfig::default(),
            method: method.into(),
            dataset: "d".into(),
            episodes: eps,
        };
        let base = group(
            "frontier",
            vec![
                ep("frontier", 0, 0.5, 0.75),
                ep("frontier", 1, 0.25, 0.5),
                ep("frontier", 2, 0.5, 1.0),
            ],
        );
        // Index 3 has no partner and is left out; index 2 differs by 0 at 500.
        let other = group(
            "full",
            vec![
                ep("full", 0, 0.75, 1.0),
                ep("full", 2, 0.5, 0.75),
                ep("full", 3, 1.0, 1.0),
            ],
        );
        let t = paired(&[base, other], "frontier");
        let row = t.lines().find(|l| l.starts_with("| full")).unwrap();
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        assert_eq!(cells[3], "2");
        // Differences at 500: +0.25, 0 -> mean 0.125, sd 0.1768,
        // half-width 1.96 * 0.1768 / sqrt 2 = 0.245.
        assert_eq!(cells[4], "+0.125 ± 0.245");
        assert_eq!(cells[5], "1 / 1 / 0");
        // At 1000: +0.25, -0.25 -> mean 0, half-width 1.96 * 0.3536 / sqrt 2.
        assert_eq!(cells[6], "+0.000 ± 0.490");
        assert_eq!(cells[7], "1 / 0 / 1");
        assert!(
            !t.contains("| frontier |"),
            "no row for the baseline itself"
        );
        assert_eq!(paired(&[], "frontier"), "");
    }

    #[test]
    fn a_training_curve_is_the_trailing_mean_of_finished_episodes() {
        let d = std::env::temp_dir().join(format!("report-curve-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        // 100 episodes finishing 0, 1, 2 or 3 per update, coverage k / 100.
        let mut lines = String::new();
        let mut k = 0;
        for u in 0.. {
            let n = (u % 4).min(100 - k);
            let cov: Vec<String> = (k..k + n)
                .map(|i| format!("{}", i as f64 / 100.0))
                .collect();
            lines += &format!("{{\"finished_coverage\":[{}]}}\n", cov.join(","));
            k += n;
            if k == 100 {
                break;
            }
        }
        std::fs::write(d.join("metrics.jsonl"), lines).unwrap();
        let (_, pts) = training_curve(&d).unwrap();
        let last = pts.last().unwrap();
        assert_eq!(last.0, 100.0);
        // Mean of episodes 60..99: (0.60 + 0.99) / 2.
        assert!((last.1 - 0.795).abs() < 1e-12, "{last:?}");
        let first = pts.first().unwrap();
        assert_eq!((first.0, first.1), (1.0, 0.0));
        std::fs::remove_dir_all(&d).ok();
    }
}
