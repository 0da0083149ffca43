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

use std::path::PathBuf;

use agent::MacroAction;
use anyhow::{bail, Context, Result};
use plotters::prelude::*;

use agent::protocol::{coverage_at as at, mean_ci, paired as paired_at, pairs};

use crate::report_data::{env_note, load, training_curve, Group, Series, TRAIN_WINDOW};
use crate::report_plot::{
    coverage_at_length, curve, line_chart, options, register_font, save_png, trajectories,
};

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
    /// Also write `index.html`: the tables, the figures inline and an
    /// episode viewer replaying trajectories over their final maps, in
    /// one file that needs no network.
    #[arg(long)]
    pub html: bool,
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
    s += "\n| Method | Dataset | Episodes | Coverage @ 200 forward moves | Coverage @ 400 forward moves |\n|---|---|---|---|---|\n";
    for g in groups {
        let at_len = |k: usize| -> Vec<f64> {
            g.episodes
                .iter()
                .map(|e| coverage_at_length(e, k))
                .collect()
        };
        s += &format!(
            "| {} | {} | {} | {} | {} |\n",
            g.method,
            g.dataset,
            g.episodes.len(),
            cell(at_len(200), 3),
            cell(at_len(400), 3)
        );
    }
    s += "\nThe paper's second metric: coverage against trajectory length, counted in forward moves only (50 m and 100 m at the default 0.25 m a move); an episode that ended, its step budget spent, before that many moves counts with its final coverage.\n";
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
    let mut constant = Vec::new();
    for g in groups {
        let mut gaps = Vec::new();
        let mut first = Vec::new();
        let mut nav = Vec::new();
        let mut looks = 0usize;
        for e in &g.episodes {
            for (k, m) in e.macros.iter().enumerate() {
                if let Some(v) = m.values {
                    let gap = f64::from(v[1]) - f64::from(v[0]);
                    gaps.push(gap);
                    nav.push(f64::from(v[0]));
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
        if values_constant(&nav) {
            constant.push(format!("`{}` on {}", g.method, g.dataset));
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
    if !constant.is_empty() {
        s += &format!(
            "\nValues constant across states ({}): V(s, navigate) varies by less than 0.1 % of its size over the decisions, so the policy has not learned to tell states apart; its choices come from the design, not from learning (`cargo xtask probe` shows why).\n",
            constant.join(", ")
        );
    }
    if !s.is_empty() {
        s += "\nGap = V(s, look around) - V(s, navigate) at each decision (every macro-step: keep or choose), in the values' unit (discounted coverage fraction); the greedy policy over options chooses look-around only where it is positive.\n";
    }
    s
}

/// Whether values hardly vary: their standard deviation is below 0.1 % of
/// their mean magnitude.
fn values_constant(v: &[f64]) -> bool {
    let n = v.len() as f64;
    if v.len() < 2 {
        return false;
    }
    let mean = v.iter().sum::<f64>() / n;
    let mag = v.iter().map(|x| x.abs()).sum::<f64>() / n;
    let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    sd <= 1e-3 * mag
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
    let mut figures = vec!["coverage_vs_steps".to_string()];
    figure!(out, "coverage_vs_steps", (800, 520), |root| {
        line_chart(
        &root,
        "Coverage vs time steps",
        "time steps",
        &by_steps,
        "Mean coverage of the explorable area over the episodes after each atomic step; band: 95 % interval."
    )
    });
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
    figures.push("coverage_vs_length".into());
    figure!(out, "coverage_vs_length", (800, 520), |root| {
        line_chart(
        &root,
        "Coverage vs trajectory length",
        "forward actions",
        &by_len,
        "Against forward moves only: turns (the frontier agent's sweeps, look-arounds) cost steps but no length."
    )
    });
    for g in &groups {
        let eps = crate::report_plot::trajectory_panels(&g.episodes, a.trajectories);
        if !eps.is_empty() {
            let name = format!("trajectories_{}_{}", g.method, g.dataset);
            let title = format!("{} on {}: final maps and trajectories", g.method, g.dataset);
            figure!(out, name, (300 * eps.len() as u32, 340), |root| {
                trajectories(&root, &title, &eps)
            });
            figures.push(name);
        }
        if g.episodes
            .iter()
            .any(|e| e.macros.iter().any(|m| m.option.is_some()))
        {
            let name = format!("options_{}_{}", g.method, g.dataset);
            let title = format!("{} on {}: options per macro-step", g.method, g.dataset);
            figure!(out, name, (900, 360), |root| options(&root, &title, g));
            figures.push(name);
        }
    }
    if !a.runs.is_empty() {
        let series = a
            .runs
            .iter()
            .map(|r| training_curve(r))
            .collect::<Result<Vec<_>>>()?;
        let most = series.iter().map(|(_, s)| s.len()).max().unwrap_or(0);
        let title = if most > TRAIN_WINDOW {
            format!("Training: final coverage, mean of the last {TRAIN_WINDOW} episodes")
        } else {
            format!("Training: final coverage, mean of all {most} episodes so far")
        };
        figures.push("training_curves".into());
        figure!(out, "training_curves", (800, 520), |root| {
            line_chart(
            &root,
            &title,
            "training episodes",
            &series,
            "Each training episode's final coverage, as a trailing mean in the order episodes finished; band: 95 % interval."
        )
        });
    }
    if a.html {
        crate::report_html::write(&out, &t, &groups, &figures, a.trajectories)?;
        eprintln!(
            "wrote table.md, figures (PNG, SVG) and index.html to {}",
            out.display()
        );
    } else {
        eprintln!("wrote table.md and figures (PNG, SVG) to {}", out.display());
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::report_plot::{count_label, option_counts};
    use agent::{EnvConfig, EpisodeRecord};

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
    fn trajectory_panels_come_from_different_scenes_first() {
        let eps: Vec<EpisodeRecord> = [("a", 0), ("a", 1), ("b", 0), ("b", 1), ("c", 0)]
            .iter()
            .map(|&(scene, index)| {
                let mut e = episode_with(&[], &[]);
                e.scene = scene.into();
                e.index = index;
                e
            })
            .collect();
        let pick = |k| {
            crate::report_plot::trajectory_panels(&eps, k)
                .iter()
                .map(|e| format!("{}{}", e.scene, e.index))
                .collect::<Vec<_>>()
        };
        assert_eq!(pick(2), ["a0", "b0"]);
        assert_eq!(pick(4), ["a0", "b0", "c0", "a1"]);
        assert_eq!(pick(9).len(), 5);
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
    fn constant_values_are_flagged() {
        let e = episode_with(
            &[Some([0.5, 0.25]), Some([0.5, 0.5]), Some([0.5001, 0.1])],
            &[0, 0, 0],
        );
        let g = Group {
            env: EnvConfig::default(),
            method: "full".into(),
            dataset: "d".into(),
            episodes: vec![e],
        };
        assert!(value_gaps(&[g]).contains("Values constant across states (`full` on d)"));
        assert!(!values_constant(&[0.5, 0.6, 0.4]));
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
