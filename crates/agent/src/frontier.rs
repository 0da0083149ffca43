//! The classic frontier agent (Yamauchi 1997), the paper's baseline: go to
//! the nearest frontier by geodesic distance, then rotate a full turn;
//! repeat. Goals that cannot be reached or stall are blacklisted by the
//! macro layer, so the agent keeps going while reachable frontiers remain.
//!
//! As in Yamauchi's formulation, frontier cells are grouped into
//! 8-connected regions and regions smaller than a minimum size are ignored
//! (single cells at the foot of walls and behind furniture legs are not
//! worth a trip).

use mapping::{Layer, MapState};
use planning::{dilate_disk, DilateScratch, DistanceField, Fmm, Mask, Order, SolveOptions, Stop};

/// Chooses frontier goals; keeps its buffers between calls.
#[derive(Debug, Default)]
pub struct FrontierChooser {
    fmm: Fmm,
    field: DistanceField,
    scratch: DilateScratch,
    blocked: Vec<bool>,
    traversable: Vec<bool>,
    region: Vec<u32>,
    sizes: Vec<u32>,
    stack: Vec<(usize, usize)>,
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

/// Parameters of the choice.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ChooserConfig {
    /// Obstacles are grown by this radius, cells.
    pub radius_cells: f32,
    /// The approach cell may be this far from the frontier cell, cells.
    pub approach_cells: u32,
    /// Frontier regions with fewer cells are ignored.
    pub min_region_cells: u32,
}

impl Default for ChooserConfig {
    fn default() -> Self {
        ChooserConfig {
            radius_cells: 3.6,
            approach_cells: 6,
            min_region_cells: 6,
        }
    }
}

impl FrontierChooser {
    /// The frontier cell nearest to `agent` by geodesic distance on the map
    /// (obstacles grown by the radius, unknown cells free), with the
    /// traversable cell within `approach_cells` of it that is nearest to the
    /// agent. `None` when no frontier region is reachable.
    ///
    /// The march from the agent stops early: first within 3 m, then a band
    /// twice as wide, and so on, so nearby goals cost a small solve.
    pub fn nearest(
        &mut self,
        map: &MapState,
        agent: (usize, usize),
        cfg: &ChooserConfig,
    ) -> Option<FrontierGoal> {
        let g = *map.geometry();
        let (rows, cols) = (g.rows, g.cols);
        self.blocked.clear();
        self.blocked
            .extend((0..rows * cols).map(|i| map.is_blocked(i / cols, i % cols)));
        self.traversable.resize(rows * cols, false);
        dilate_disk(
            &self.blocked,
            rows,
            cols,
            cfg.radius_cells,
            &mut self.scratch,
            &mut self.traversable,
        );
        for d in &mut self.traversable {
            *d = !*d;
        }
        // The agent stands where it stands, whatever the dilation says: the
        // cells around its centre that are not obstacles are free.
        let k = 2i64;
        for dr in -k..=k {
            for dc in -k..=k {
                let (r, c) = (agent.0 as i64 + dr, agent.1 as i64 + dc);
                if dr * dr + dc * dc <= k * k
                    && g.contains(r, c)
                    && !self.blocked[r as usize * cols + c as usize]
                {
                    self.traversable[r as usize * cols + c as usize] = true;
                }
            }
        }
        self.label_regions(map);
        let mask = Mask::new(rows, cols, &self.traversable).ok()?;
        let frontier = map.layer(Layer::Frontier);
        let a = i64::from(cfg.approach_cells);
        let mut band = 60.0f64;
        loop {
            let opts = SolveOptions {
                order: Order::First,
                stop: Stop::Narrow(band),
                ..Default::default()
            };
            self.fmm
                .distance(&mask, &[agent], &opts, &mut self.field)
                .ok()?;
            let mut best: Option<FrontierGoal> = None;
            let mut any_open = false;
            for (fr, fc) in frontier.iter_ones() {
                if self.sizes[self.region[fr * cols + fc] as usize] < cfg.min_region_cells {
                    continue;
                }
                for dr in -a..=a {
                    for dc in -a..=a {
                        let (r, c) = (fr as i64 + dr, fc as i64 + dc);
                        if dr * dr + dc * dc > a * a || !g.contains(r, c) {
                            continue;
                        }
                        let (r, c) = (r as usize, c as usize);
                        if !self.traversable[r * cols + c] {
                            continue;
                        }
                        any_open = true;
                        if let Some(d) = self.field.get(r, c) {
                            if best.is_none_or(|b| d < b.distance) {
                                best = Some(FrontierGoal {
                                    frontier: (fr, fc),
                                    approach: (r, c),
                                    distance: d,
                                });
                            }
                        }
                    }
                }
            }
            if best.is_some() || !any_open || band > (rows + cols) as f64 * 2.0 {
                return best;
            }
            band *= 2.0;
        }
    }

    /// Labels 8-connected frontier regions; `sizes[label]` is the cell count
    /// (label 0 = not a frontier).
    fn label_regions(&mut self, map: &MapState) {
        let f = map.layer(Layer::Frontier);
        let (rows, cols) = (f.rows(), f.cols());
        self.region.clear();
        self.region.resize(rows * cols, 0);
        self.sizes.clear();
        self.sizes.push(0);
        for (r, c) in f.iter_ones() {
            if self.region[r * cols + c] != 0 {
                continue;
            }
            let label = self.sizes.len() as u32;
            let mut n = 0u32;
            self.stack.clear();
            self.stack.push((r, c));
            self.region[r * cols + c] = label;
            while let Some((r, c)) = self.stack.pop() {
                n += 1;
                for dr in -1i64..=1 {
                    for dc in -1i64..=1 {
                        let (rr, cc) = (r as i64 + dr, c as i64 + dc);
                        if f.get_checked(rr, cc) == Some(true)
                            && self.region[rr as usize * cols + cc as usize] == 0
                        {
                            self.region[rr as usize * cols + cc as usize] = label;
                            self.stack.push((rr as usize, cc as usize));
                        }
                    }
                }
            }
            self.sizes.push(n);
        }
    }
}
