//! The classic frontier agent (Yamauchi 1997), the paper's baseline: go to
//! the nearest frontier by geodesic distance, then rotate a full turn;
//! repeat. Goals that cannot be reached or stall are blacklisted by the
//! macro layer, so the agent keeps going while reachable frontiers remain.

use mapping::{Layer, MapState};
use planning::{dilate_disk, DilateScratch, DistanceField, Fmm, Mask, Order, SolveOptions};

/// Chooses frontier goals; keeps its buffers between calls.
#[derive(Debug, Default)]
pub struct FrontierChooser {
    fmm: Fmm,
    field: DistanceField,
    scratch: DilateScratch,
    blocked: Vec<bool>,
    dilated: Vec<bool>,
}

/// A chosen goal.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrontierGoal {
    /// The frontier cell.
    pub frontier: (usize, usize),
    /// The traversable cell near it the agent drives to.
    pub approach: (usize, usize),
    /// Geodesic distance from the agent to the approach cell, cells.
    pub distance: f64,
}

impl FrontierChooser {
    /// The frontier cell nearest to `agent` by geodesic distance on the map
    /// (obstacles grown by `radius_cells`, unknown cells free), with the
    /// traversable cell within `approach_cells` of it that is nearest to the
    /// agent. `None` when no frontier is reachable.
    pub fn nearest(&mut self, map: &MapState, agent: (usize, usize), radius_cells: f32, approach_cells: u32) -> Option<FrontierGoal> {
        let g = *map.geometry();
        let (rows, cols) = (g.rows, g.cols);
        self.blocked.clear();
        self.blocked.extend((0..rows * cols).map(|i| map.is_blocked(i / cols, i % cols)));
        self.dilated.resize(rows * cols, false);
        dilate_disk(&self.blocked, rows, cols, radius_cells, &mut self.scratch, &mut self.dilated);
        for d in &mut self.dilated {
            *d = !*d;
        }
        // The agent's own cell is free for planning even if the dilation says
        // otherwise (it stands there).
        for dr in -2i64..=2 {
            for dc in -2i64..=2 {
                let (r, c) = (agent.0 as i64 + dr, agent.1 as i64 + dc);
                if g.contains(r, c) && !self.blocked[r as usize * cols + c as usize] {
                    self.dilated[r as usize * cols + c as usize] = true;
                }
            }
        }
        let mask = Mask::new(rows, cols, &self.dilated).ok()?;
        let opts = SolveOptions {
            order: Order::First,
            ..Default::default()
        };
        self.fmm.distance(&mask, &[agent], &opts, &mut self.field).ok()?;
        let a = i64::from(approach_cells);
        let mut best: Option<FrontierGoal> = None;
        for (fr, fc) in map.layer(Layer::Frontier).iter_ones() {
            for dr in -a..=a {
                for dc in -a..=a {
                    if dr * dr + dc * dc > a * a {
                        continue;
                    }
                    let (r, c) = (fr as i64 + dr, fc as i64 + dc);
                    if !g.contains(r, c) {
                        continue;
                    }
                    if let Some(d) = self.field.get(r as usize, c as usize) {
                        if best.is_none_or(|b| d < b.distance) {
                            best = Some(FrontierGoal {
                                frontier: (fr, fc),
                                approach: (r as usize, c as usize),
                                distance: d,
                            });
                        }
                    }
                }
            }
        }
        best
    }
}
