//! `cargo xtask fmm`: fast marching on an occupancy grid, scikit-fmm style.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use planning::{DistanceField, Fmm, Mask, Order, SolveOptions};

use crate::{grid, npy};

/// Arguments of `cargo xtask fmm`.
#[derive(clap::Args, Debug, Clone)]
pub struct FmmArgs {
    /// Occupancy grid: .pgm/.png (0 = obstacle, anything else free) or .npy
    /// (non-zero = obstacle).
    #[arg(long)]
    pub grid: PathBuf,
    /// Goal cell as ROW,COL.
    #[arg(long, value_parser = parse_cell)]
    pub goal: (usize, usize),
    /// Difference order, 1 or 2.
    #[arg(long, default_value_t = 2)]
    pub order: u32,
    /// Cell size (distances are in units of it; 1 = cells).
    #[arg(long, default_value_t = 1.0)]
    pub dx: f64,
    /// Optional speed map (.npy, same shape): solve travel time instead.
    #[arg(long)]
    pub speed: Option<PathBuf>,
    /// Output .npy (float64, NaN on obstacles and unreachable cells).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Solve N times and print the solve time (JSON line).
    #[arg(long)]
    pub repeat: Option<usize>,
}

/// Parses `ROW,COL`.
pub fn parse_cell(s: &str) -> Result<(usize, usize), String> {
    let (a, b) = s
        .split_once(',')
        .ok_or_else(|| format!("expected ROW,COL, got {s:?}"))?;
    let p = |x: &str| {
        x.trim()
            .parse::<usize>()
            .map_err(|_| format!("expected ROW,COL of non-negative integers, got {s:?}"))
    };
    Ok((p(a)?, p(b)?))
}

/// Runs the command.
pub fn run(args: &FmmArgs) -> Result<()> {
    let Some(order) = Order::from_number(args.order) else {
        bail!("--order must be 1 or 2, got {}", args.order)
    };
    let g = grid::load(&args.grid)?;
    let (r, c) = args.goal;
    if r >= g.rows || c >= g.cols {
        bail!(
            "--goal {r},{c} is outside the {}x{} grid {}",
            g.rows,
            g.cols,
            args.grid.display()
        );
    }
    if !g.free[r * g.cols + c] {
        bail!(
            "--goal {r},{c} is on an obstacle in {}",
            args.grid.display()
        );
    }
    let speed = match &args.speed {
        Some(p) => {
            let a = npy::read(p)?;
            if a.shape != [g.rows, g.cols] {
                bail!(
                    "{}: speed map shape {:?} differs from the grid's [{}, {}]",
                    p.display(),
                    a.shape,
                    g.rows,
                    g.cols
                );
            }
            Some(a.data)
        }
        None => None,
    };
    let mask = Mask::new(g.rows, g.cols, &g.free)?;
    let opts = SolveOptions {
        order,
        dx: args.dx,
        ..Default::default()
    };
    let mut fmm = Fmm::new();
    let mut field = DistanceField::new();
    let mut solve = |field: &mut DistanceField| match &speed {
        Some(s) => fmm.travel_time(&mask, s, &[args.goal], &opts, field),
        None => fmm.distance(&mask, &[args.goal], &opts, field),
    };
    let stats = solve(&mut field).with_context(|| format!("solving on {}", args.grid.display()))?;
    if let Some(n) = args.repeat {
        let n = n.max(1);
        let mut times = Vec::with_capacity(n);
        for _ in 0..n {
            let t = Instant::now();
            solve(&mut field)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let s = crate::bench_record::Summary::of(&times);
        println!(
            "{}",
            serde_json::json!({
                "grid": args.grid.display().to_string(),
                "rows": g.rows, "cols": g.cols, "order": args.order,
                "repeat": n, "median_ms": s.median, "min_ms": s.min, "max_ms": s.max,
                "reachable_cells": stats.frozen,
            })
        );
    }
    if let Some(out) = &args.out {
        let data: Vec<f64> = field
            .data()
            .iter()
            .map(|&v| if v.is_finite() { v } else { f64::NAN })
            .collect();
        crate::write_atomic(out, &npy::encode(&[g.rows, g.cols], npy::Dtype::F64, &data))?;
    }
    Ok(())
}
