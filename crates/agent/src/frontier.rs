//! The classic frontier agent (Yamauchi 1997), the paper's baseline: go to
//! the nearest frontier by geodesic distance, then rotate a full turn;
//! repeat. Goals that cannot be reached or stall are blacklisted by the
//! macro layer, so the agent keeps going while reachable frontiers remain.
//!
//! As in Yamauchi's formulation, frontier cells are grouped into
//! 8-connected regions and regions smaller than a minimum size are ignored
//! (single cells at the foot of walls and behind furniture legs are not
//! worth a trip).

use crate::macros::{MacroConfig, MacroRunner};
use mapping::{Layer, MapState};
use planning::PlannerConfig;
use planning::{
    dilate_disk, DilateScratch, DistanceField, Fmm, Mask, Order, SolveOptions, Stop, Window,
};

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
    hops: Vec<u32>,
    queue: Vec<usize>,
    candidates: Vec<(i64, usize, usize)>,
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

/// A frontier chooser with the two planners that drive to its goals: goals
/// are looked for with obstacles grown by the agent's radius, and, when
/// none is found (the agent in a tight spot, pressed against furniture,
/// where the full growth can close every way out), with half of it, and
/// then driven to with a planner that grows obstacles as little.
pub struct FrontierDriver {
    /// Drives to goals found with the full growth.
    pub runner: MacroRunner,
    /// Drives to goals found only with half of it.
    pub thin_runner: MacroRunner,
    chooser: FrontierChooser,
    chooser_cfg: ChooserConfig,
}

impl FrontierDriver {
    /// Planners with `cfg` (and half its agent radius), and a chooser with
    /// `chooser`'s region and approach rules at the planner's radius.
    pub fn new(cfg: MacroConfig, chooser: ChooserConfig) -> FrontierDriver {
        let thin = MacroConfig {
            planner: PlannerConfig {
                agent_radius_cells: 0.5 * cfg.planner.agent_radius_cells,
                ..cfg.planner
            },
            ..cfg
        };
        FrontierDriver {
            runner: MacroRunner::new(cfg),
            thin_runner: MacroRunner::new(thin),
            chooser: FrontierChooser::default(),
            chooser_cfg: ChooserConfig {
                radius_cells: cfg.planner.agent_radius_cells,
                ..chooser
            },
        }
    }

    /// The goal `pick` finds with the full growth, else with half of it,
    /// and the runner to drive there; `None` when neither finds one.
    pub fn choose<T>(
        &mut self,
        map: &MapState,
        pick: impl Fn(&mut FrontierChooser, &MapState, &ChooserConfig) -> Option<T>,
    ) -> Option<(T, &mut MacroRunner)> {
        if let Some(goal) = pick(&mut self.chooser, map, &self.chooser_cfg) {
            return Some((goal, &mut self.runner));
        }
        let thin = ChooserConfig {
            radius_cells: 0.5 * self.chooser_cfg.radius_cells,
            ..self.chooser_cfg
        };
        pick(&mut self.chooser, map, &thin).map(|goal| (goal, &mut self.thin_runner))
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
        self.prepare(map, agent, cfg);
        let mask = Mask::new(rows, cols, &self.traversable).ok()?;
        let frontier = map.layer(Layer::Frontier);
        let a = i64::from(cfg.approach_cells);
        let mut band = 60.0f64;
        loop {
            let reach = Window::narrow_reach(agent, band, 1.0, rows, cols);
            let opts = SolveOptions {
                order: Order::First,
                stop: Stop::Narrow(band),
                window: reach,
                ..Default::default()
            };
            self.fmm
                .distance(&mask, &[agent], &opts, &mut self.field)
                .ok()?;
            // The field is infinite outside the reach, so a frontier cell
            // farther than `a` from it has no approach cell with a
            // distance: the pass skips those, and looks at them again for
            // an open cell only if it finds no goal.
            let near_reach = |fr: usize, fc: usize| {
                reach.is_none_or(|w| {
                    let a = a as usize;
                    fr + a >= w.row0
                        && fr < w.row0 + w.rows + a
                        && fc + a >= w.col0
                        && fc < w.col0 + w.cols + a
                })
            };
            // The traversable cells within `a` of a frontier cell, rows
            // then columns.
            let traversable = &self.traversable;
            let approach = |fr: usize, fc: usize| {
                (-a..=a)
                    .flat_map(move |dr| (-a..=a).map(move |dc| (dr, dc)))
                    .filter(move |&(dr, dc)| dr * dr + dc * dc <= a * a)
                    .map(move |(dr, dc)| (fr as i64 + dr, fc as i64 + dc))
                    .filter(move |&(r, c)| {
                        g.contains(r, c) && traversable[r as usize * cols + c as usize]
                    })
                    .map(|(r, c)| (r as usize, c as usize))
            };
            let mut best: Option<FrontierGoal> = None;
            let (mut any_open, mut skipped) = (false, false);
            for (fr, fc) in frontier.iter_ones() {
                if self.sizes[self.region[fr * cols + fc] as usize] < cfg.min_region_cells {
                    continue;
                }
                if !near_reach(fr, fc) {
                    skipped = true;
                    continue;
                }
                for (r, c) in approach(fr, fc) {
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
            if best.is_none() && !any_open && skipped {
                any_open = frontier.iter_ones().any(|(fr, fc)| {
                    self.sizes[self.region[fr * cols + fc] as usize] >= cfg.min_region_cells
                        && !near_reach(fr, fc)
                        && approach(fr, fc).next().is_some()
                });
            }
            if best.is_some() || !any_open || band > (rows + cols) as f64 * 2.0 {
                return best;
            }
            band *= 2.0;
        }
    }

    /// The frontier cell of a region of at least `min_region_cells` that is
    /// nearest to `target` (Euclidean) among those with a traversable cell
    /// within `approach_cells` that the agent can reach (obstacles grown by
    /// the radius, unknown cells free), with the reachable such cell nearest
    /// to the frontier cell (the frontier cell itself when it is reachable;
    /// on ties, the one the agent reaches first): how a goal sampled
    /// anywhere on the map becomes a frontier goal the agent can drive to.
    /// `distance` is the length of a shortest 4-connected path to the
    /// approach cell, cells. `None` when no frontier region is reachable.
    pub fn nearest_to(
        &mut self,
        map: &MapState,
        agent: (usize, usize),
        target: (usize, usize),
        cfg: &ChooserConfig,
    ) -> Option<FrontierGoal> {
        let g = *map.geometry();
        let (rows, cols) = (g.rows, g.cols);
        if agent.0 >= rows || agent.1 >= cols {
            return None;
        }
        self.prepare(map, agent, cfg);
        if !self.hops_from(agent, rows, cols) {
            return None;
        }
        let frontier = map.layer(Layer::Frontier);
        self.candidates.clear();
        for (fr, fc) in frontier.iter_ones() {
            if self.sizes[self.region[fr * cols + fc] as usize] < cfg.min_region_cells {
                continue;
            }
            let (dr, dc) = (fr as i64 - target.0 as i64, fc as i64 - target.1 as i64);
            self.candidates.push((dr * dr + dc * dc, fr, fc));
        }
        self.candidates.sort_unstable();
        let a = i64::from(cfg.approach_cells);
        for &(_, fr, fc) in &self.candidates {
            // (squared distance to the frontier cell, hops, cell)
            let mut best: Option<(i64, u32, (usize, usize))> = None;
            for dr in -a..=a {
                for dc in -a..=a {
                    let (r, c) = (fr as i64 + dr, fc as i64 + dc);
                    let d2 = dr * dr + dc * dc;
                    if d2 > a * a || !g.contains(r, c) {
                        continue;
                    }
                    let (r, c) = (r as usize, c as usize);
                    let h = self.hops[r * cols + c];
                    if h != u32::MAX && best.is_none_or(|b| (d2, h) < (b.0, b.1)) {
                        best = Some((d2, h, (r, c)));
                    }
                }
            }
            if let Some((_, h, approach)) = best {
                return Some(FrontierGoal {
                    frontier: (fr, fc),
                    approach,
                    distance: f64::from(h),
                });
            }
        }
        None
    }

    /// The cell the agent can reach (obstacles grown by the radius, unknown
    /// cells free) that is nearest to `target` (Euclidean; on ties, the one
    /// the agent reaches first, then the first in row-major order): `target`
    /// itself when it is reachable. How a point sampled anywhere on the map,
    /// outside the house included, becomes a goal the agent can drive to.
    /// `None` when the agent stands on no traversable cell.
    pub fn reachable_nearest_to(
        &mut self,
        map: &MapState,
        agent: (usize, usize),
        target: (usize, usize),
        cfg: &ChooserConfig,
    ) -> Option<(usize, usize)> {
        let g = *map.geometry();
        let (rows, cols) = (g.rows, g.cols);
        if agent.0 >= rows || agent.1 >= cols || target.0 >= rows || target.1 >= cols {
            return None;
        }
        self.grow(map, agent, cfg);
        if !self.hops_from(agent, rows, cols) {
            return None;
        }
        let (tr, tc) = (target.0 as i64, target.1 as i64);
        self.queue
            .iter()
            .map(|&i| {
                let (r, c) = (i / cols, i % cols);
                let (dr, dc) = (r as i64 - tr, c as i64 - tc);
                (dr * dr + dc * dc, self.hops[i], i)
            })
            .min()
            .map(|(_, _, i)| (i / cols, i % cols))
    }

    /// Breadth-first path lengths (`hops`) from `agent` over the
    /// traversable cells; `queue` holds the cells reached, in the order
    /// reached. False when the agent's own cell is not traversable.
    fn hops_from(&mut self, agent: (usize, usize), rows: usize, cols: usize) -> bool {
        self.hops.clear();
        self.hops.resize(rows * cols, u32::MAX);
        self.queue.clear();
        let start = agent.0 * cols + agent.1;
        if !self.traversable[start] {
            return false;
        }
        self.hops[start] = 0;
        self.queue.push(start);
        let mut head = 0;
        while let Some(&i) = self.queue.get(head) {
            head += 1;
            let (r, c) = (i / cols, i % cols);
            let next = self.hops[i] + 1;
            for (ok, j) in [
                (r > 0, i.wrapping_sub(cols)),
                (r + 1 < rows, i + cols),
                (c > 0, i.wrapping_sub(1)),
                (c + 1 < cols, i + 1),
            ] {
                if ok && self.traversable[j] && self.hops[j] == u32::MAX {
                    self.hops[j] = next;
                    self.queue.push(j);
                }
            }
        }
        true
    }

    /// Obstacles, traversable cells (obstacles grown by the radius, the
    /// agent's own surroundings free) and frontier regions of `map`.
    fn prepare(&mut self, map: &MapState, agent: (usize, usize), cfg: &ChooserConfig) {
        self.grow(map, agent, cfg);
        self.label_regions(map);
    }

    /// Obstacles and traversable cells (obstacles grown by the radius, the
    /// agent's own surroundings free) of `map`.
    fn grow(&mut self, map: &MapState, agent: (usize, usize), cfg: &ChooserConfig) {
        let g = *map.geometry();
        let (rows, cols) = (g.rows, g.cols);
        self.blocked.resize(rows * cols, false);
        for (r, row) in self.blocked.chunks_exact_mut(cols).enumerate() {
            map.blocked_row(r, 0, row);
        }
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
    }

    /// Labels 8-connected frontier regions; `sizes[label]` is the cell count
    /// (label 0 = not a frontier).
    fn label_regions(&mut self, map: &MapState) {
        let f = map.layer(Layer::Frontier);
        let (rows, cols) = (f.rows(), f.cols());
        // Labels are read at frontier cells only, so only those need
        // clearing of the last call's labels.
        self.region.resize(rows * cols, 0);
        for (r, c) in f.iter_ones() {
            self.region[r * cols + c] = 0;
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn map64() -> MapState {
        let cfg = mapping::MapConfig {
            size: 64,
            ..mapping::MapConfig::default()
        };
        MapState::new(cfg, 0.0, 0.0).expect("map")
    }

    /// A `size` x `size` map that cannot grow.
    fn fixed_map(size: usize) -> MapState {
        let cfg = mapping::MapConfig {
            size,
            max_size: size,
            ..mapping::MapConfig::default()
        };
        MapState::new(cfg, 0.0, 0.0).expect("map")
    }

    /// Obstacles grown by one cell, approach within 3, regions of 6.
    fn cfg_r1() -> ChooserConfig {
        ChooserConfig {
            radius_cells: 1.0,
            approach_cells: 3,
            min_region_cells: 6,
        }
    }

    /// Walls the square with corners (lo, lo) and (hi, hi) on `map`.
    fn wall_square(map: &mut MapState, lo: usize, hi: usize) {
        for i in lo..=hi {
            for (r, c) in [(lo, i), (hi, i), (i, lo), (i, hi)] {
                map.layer_mut(Layer::Occupancy).set(r, c);
            }
        }
    }

    /// The chooser's obstacles are `MapState::is_blocked`, cell by cell,
    /// on a map whose width is not a multiple of 64 (the rows' last words
    /// partly padding).
    #[test]
    fn the_grown_obstacles_start_from_the_blocked_cells() {
        let mut map = fixed_map(100);
        let mut x = 0x2545_f491_4f6c_dd1du64;
        let mut cells = Vec::new();
        for _ in 0..900 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let (r, c) = ((x % 100) as usize, ((x >> 20) % 100) as usize);
            if x >> 40 & 1 == 0 {
                map.layer_mut(Layer::Occupancy).set(r, c);
            } else {
                cells.push((r as i64, c as i64));
            }
        }
        map.mark_collision(cells);
        let mut chooser = FrontierChooser::default();
        chooser.grow(&map, (50, 50), &cfg_r1());
        let want: Vec<bool> = (0..100 * 100)
            .map(|i| map.is_blocked(i / 100, i % 100))
            .collect();
        assert!(want.iter().any(|&b| b) && map.collision().count_ones() > 0);
        assert_eq!(chooser.blocked, want);
    }

    /// A frontier past the first band's reach: the first pass skips it,
    /// finds no goal and, the frontier being open, widens the band until
    /// the goal is found, at the distance of a full solve. A closed one
    /// nearer by is passed over.
    #[test]
    fn a_frontier_beyond_the_first_band_is_found() {
        let mut map = fixed_map(300);
        let agent = (10, 10);
        for c in 136..144 {
            map.layer_mut(Layer::Frontier).set(250, c);
        }
        // The same, with a closed box near the agent around a second
        // frontier region.
        let mut boxed = map.clone();
        wall_square(&mut boxed, 30, 50);
        for c in 36..44 {
            boxed.layer_mut(Layer::Frontier).set(40, c);
        }
        let cfg = cfg_r1();
        let mut chooser = FrontierChooser::default();
        for map in [map, boxed] {
            let g = chooser
                .nearest(&map, agent, &cfg)
                .expect("the far frontier");
            assert_eq!(g.frontier.0, 250, "{g:?}");
            assert!(g.distance > 2.0 * 60.0, "{g:?}");
            // The full solve's distance to the chosen approach cell.
            let mask = Mask::new(300, 300, &chooser.traversable).expect("mask");
            let mut full = DistanceField::new();
            let opts = SolveOptions {
                order: Order::First,
                ..Default::default()
            };
            Fmm::new()
                .distance(&mask, &[agent], &opts, &mut full)
                .expect("solve");
            assert_eq!(full.get(g.approach.0, g.approach.1), Some(g.distance));
        }
    }

    #[test]
    fn goals_near_a_point_are_reachable_frontier_regions() {
        let mut map = map64();
        let cfg = cfg_r1();
        let agent = (45, 45);
        assert_eq!(map64().layer(Layer::Frontier).iter_ones().count(), 0);
        // A closed box (rows and columns 6..=24) around a frontier region.
        wall_square(&mut map, 6, 24);
        let f = map.layer_mut(Layer::Frontier);
        for c in 12..20 {
            f.set(15, c); // inside the box: nearest to the target, unreachable
            f.set(55, c); // outside: reachable, farther
        }
        for c in 28..30 {
            f.set(15, c); // outside, near the target, but a 2-cell sliver
        }
        let mut chooser = FrontierChooser::default();
        let g = chooser
            .nearest_to(&map, agent, (15, 15), &cfg)
            .expect("a reachable frontier");
        assert_eq!(g.frontier, (55, 15), "{g:?}");
        // Reachable itself: it is its own approach cell, at the path length
        // from the agent (Manhattan on this open floor).
        assert_eq!(g.approach, g.frontier, "{g:?}");
        assert_eq!(g.distance, (10 + 30) as f64);
        // The nearest frontier by plain distance is the unreachable one.
        assert_eq!(
            crate::oc::snap_to_frontier(&map, (15, 15)).map(|p| p.0),
            Some(15)
        );
        // Beside an obstacle: the grown obstacle covers the frontier cell;
        // of the reachable cells one away, (54, 15) and (55, 16) are 39
        // hops from the agent, (55, 14) 41: the first of the two.
        map.layer_mut(Layer::Occupancy).set(56, 15);
        let g = chooser
            .nearest_to(&map, agent, (15, 15), &cfg)
            .expect("goal");
        assert_eq!((g.frontier, g.approach), ((55, 15), (54, 15)), "{g:?}");
        assert_eq!(g.distance, 39.0);
        map.layer_mut(Layer::Occupancy).clear(56, 15);
        // Open the box: now the inside region is the answer.
        map.layer_mut(Layer::Occupancy).clear(24, 15);
        map.layer_mut(Layer::Occupancy).clear(24, 16);
        map.layer_mut(Layer::Occupancy).clear(24, 17);
        let g = chooser
            .nearest_to(&map, agent, (15, 15), &cfg)
            .expect("goal");
        assert_eq!(g.frontier, (15, 15), "{g:?}");
        // Nothing reachable: none.
        let mut shut = map.clone();
        wall_square(&mut shut, 41, 49);
        assert_eq!(chooser.nearest_to(&shut, agent, (15, 15), &cfg), None);
    }

    #[test]
    fn an_unreachable_target_becomes_the_reachable_cell_nearest_to_it() {
        let mut map = map64();
        let cfg = cfg_r1();
        // A closed box (rows and columns 6..=24) with the agent inside; the
        // grown walls leave rows and columns 8..=22 traversable.
        wall_square(&mut map, 6, 24);
        let agent = (15, 15);
        let mut ch = FrontierChooser::default();
        let mut near = |map: &MapState, t| ch.reachable_nearest_to(map, agent, t, &cfg);
        assert_eq!(near(&map, (10, 12)), Some((10, 12)), "inside: itself");
        assert_eq!(near(&map, (15, 60)), Some((15, 22)), "east: the east wall");
        assert_eq!(
            near(&map, (40, 40)),
            Some((22, 22)),
            "south-east: the corner"
        );
        assert_eq!(near(&map, (7, 15)), Some((8, 15)), "on the grown wall");
        // Reference: every reachable cell by flood fill, the nearest by brute force.
        let free = |r: usize, c: usize| (8..=22).contains(&r) && (8..=22).contains(&c);
        for t in [(0, 0), (63, 5), (30, 14), (2, 40)] {
            let best = (0..64 * 64)
                .map(|i| (i / 64, i % 64))
                .filter(|&(r, c)| free(r, c))
                .map(|(r, c)| {
                    let (dr, dc) = (r as i64 - t.0 as i64, c as i64 - t.1 as i64);
                    dr * dr + dc * dc
                })
                .min();
            let got = near(&map, t).expect("reachable");
            let (dr, dc) = (got.0 as i64 - t.0 as i64, got.1 as i64 - t.1 as i64);
            assert!(free(got.0, got.1), "{t:?} -> {got:?}");
            assert_eq!(Some(dr * dr + dc * dc), best, "{t:?} -> {got:?}");
        }
        // A door in the south wall: the outside is reachable, so the
        // target itself.
        for c in 14..=16 {
            map.layer_mut(Layer::Occupancy).clear(24, c);
        }
        assert_eq!(near(&map, (40, 40)), Some((40, 40)));
        // Standing in a wall: nothing.
        assert_eq!(ch.reachable_nearest_to(&map, (6, 10), (40, 40), &cfg), None);
    }
}
