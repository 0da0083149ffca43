//! One agent's planner: dilate, march from the goal, descend from the agent.

use crate::{
    descend, dilate_disk, Descent, DilateScratch, DistanceField, Fmm, Mask, Order, PlanError,
    SolveOptions, Stop, Window,
};

/// Planner parameters (all lengths in cells).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlannerConfig {
    /// Obstacles are grown by this radius (the agent's radius), cells.
    pub agent_radius_cells: f32,
    /// Cells within this radius of the agent are always free for planning (the
    /// agent stands there, even if the dilation says otherwise), cells.
    pub free_radius_cells: f32,
    /// Fast-marching order.
    pub order: Order,
    /// Path length to the short-term waypoint, cells.
    pub lookahead_cells: f64,
    /// When set, the solve is limited to the agent-goal bounding box grown by
    /// this margin, cells.
    pub window_margin: Option<usize>,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        // 0.18 m agent radius and 0.25 m steps on a 5 cm grid.
        Self {
            agent_radius_cells: 3.6,
            free_radius_cells: 2.0,
            order: Order::Second,
            lookahead_cells: 5.0,
            window_margin: None,
        }
    }
}

/// A plan from the agent to the goal.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// Geodesic distance from the agent to the goal, cells; `None` if unreachable.
    pub distance: Option<f64>,
    /// The short-term waypoint (end of the descent), if reachable.
    pub waypoint: Option<(usize, usize)>,
    /// Whether the descent reached the goal within the lookahead.
    pub reaches_goal: bool,
}

/// Planner state with every buffer it needs; reused across steps.
#[derive(Debug, Default)]
pub struct Planner {
    /// Parameters.
    pub config: PlannerConfig,
    fmm: Fmm,
    scratch: DilateScratch,
    traversable: Vec<bool>,
    sub_blocked: Vec<bool>,
    sub_dilated: Vec<bool>,
    field: DistanceField,
    descent: Descent,
}

impl Planner {
    /// A planner with `config`.
    pub fn new(config: PlannerConfig) -> Self {
        Self {
            config,
            ..Default::default()
        }
    }

    /// The last solved field.
    pub fn field(&self) -> &DistanceField {
        &self.field
    }
    /// The traversable mask of the last plan (after dilation).
    pub fn traversable(&self) -> &[bool] {
        &self.traversable
    }
    /// The path of the last plan.
    pub fn path(&self) -> &[(usize, usize)] {
        &self.descent.path
    }

    /// Plans from `agent` to `goal` on a `rows x cols` grid whose `blocked`
    /// cells are obstacles (unknown cells should not be blocked).
    ///
    /// # Errors
    /// Wrong buffer sizes, or a goal outside the grid. A goal that ends up
    /// inside the dilated obstacles is not an error: the plan is unreachable.
    pub fn plan(
        &mut self,
        blocked: &[bool],
        rows: usize,
        cols: usize,
        agent: (usize, usize),
        goal: (usize, usize),
    ) -> Result<Plan, PlanError> {
        if blocked.len() != rows * cols {
            return Err(PlanError::Shape {
                what: "blocked mask",
                got: blocked.len(),
                want: rows * cols,
            });
        }
        self.plan_rows(
            |r, c0, out: &mut [bool]| {
                out.copy_from_slice(&blocked[r * cols + c0..r * cols + c0 + out.len()]);
            },
            rows,
            cols,
            agent,
            goal,
        )
    }

    /// Like [`Planner::plan`], with obstacles given by a predicate. See
    /// [`Planner::plan_rows`].
    ///
    /// # Errors
    /// A goal or agent outside the grid.
    pub fn plan_with(
        &mut self,
        blocked: impl Fn(usize, usize) -> bool,
        rows: usize,
        cols: usize,
        agent: (usize, usize),
        goal: (usize, usize),
    ) -> Result<Plan, PlanError> {
        self.plan_rows(
            |r, c0, out: &mut [bool]| {
                for (k, o) in out.iter_mut().enumerate() {
                    *o = blocked(r, c0 + k);
                }
            },
            rows,
            cols,
            agent,
            goal,
        )
    }

    /// Like [`Planner::plan`], with obstacles read a run of cells at a
    /// time: `blocked_row(r, c0, out)` sets `out[k]` to whether cell
    /// `(r, c0 + k)` is blocked. With [`PlannerConfig::window_margin`] set,
    /// only the cells of the solve window (grown by the agent radius) are
    /// read and dilated, so a plan costs in proportion to the window, not
    /// the map; the [`Planner::traversable`] mask is then valid inside that
    /// window only. The window never changes reachability: when no path
    /// exists inside it (the way round leaves the window), the whole grid is
    /// solved.
    ///
    /// # Errors
    /// A goal or agent outside the grid.
    pub fn plan_rows(
        &mut self,
        blocked_row: impl Fn(usize, usize, &mut [bool]),
        rows: usize,
        cols: usize,
        agent: (usize, usize),
        goal: (usize, usize),
    ) -> Result<Plan, PlanError> {
        let margin = self.config.window_margin;
        let plan = self.plan_in(&blocked_row, rows, cols, agent, goal, margin)?;
        if plan.distance.is_none() && margin.is_some() {
            return self.plan_in(&blocked_row, rows, cols, agent, goal, None);
        }
        Ok(plan)
    }

    fn plan_in(
        &mut self,
        blocked_row: &impl Fn(usize, usize, &mut [bool]),
        rows: usize,
        cols: usize,
        agent: (usize, usize),
        goal: (usize, usize),
        window_margin: Option<usize>,
    ) -> Result<Plan, PlanError> {
        if goal.0 >= rows || goal.1 >= cols {
            return Err(PlanError::GoalOutside { goal, rows, cols });
        }
        if agent.0 >= rows || agent.1 >= cols {
            return Err(PlanError::GoalOutside {
                goal: agent,
                rows,
                cols,
            });
        }
        let window = window_margin.and_then(|m| Window::around(&[agent, goal], m, rows, cols));
        // The region to dilate: the window grown by the radius (whole grid
        // without a window).
        let grow = self.config.agent_radius_cells.max(0.0).ceil() as usize + 1;
        let region = match window {
            Some(w) => Window {
                row0: w.row0.saturating_sub(grow),
                col0: w.col0.saturating_sub(grow),
                rows: w.rows + 2 * grow,
                cols: w.cols + 2 * grow,
            }
            .clipped(rows, cols)
            .unwrap_or(w),
            None => Window::full(rows, cols),
        };
        let n = region.rows * region.cols;
        self.sub_blocked.resize(n, false);
        for (k, row) in self.sub_blocked.chunks_exact_mut(region.cols).enumerate() {
            blocked_row(region.row0 + k, region.col0, row);
        }
        self.sub_dilated.resize(n, false);
        dilate_disk(
            &self.sub_blocked,
            region.rows,
            region.cols,
            self.config.agent_radius_cells,
            &mut self.scratch,
            &mut self.sub_dilated,
        );
        self.traversable.resize(rows * cols, false);
        for (k, row) in self.sub_dilated.chunks_exact(region.cols).enumerate() {
            let start = (region.row0 + k) * cols + region.col0;
            for (t, &d) in self.traversable[start..start + region.cols]
                .iter_mut()
                .zip(row)
            {
                *t = !d;
            }
        }
        let fr = self.config.free_radius_cells;
        let fri = fr.ceil() as i64;
        for dr in -fri..=fri {
            for dc in -fri..=fri {
                let (r, c) = (agent.0 as i64 + dr, agent.1 as i64 + dc);
                if (dr * dr + dc * dc) as f32 <= fr * fr
                    && r >= 0
                    && c >= 0
                    && (r as usize) < rows
                    && (c as usize) < cols
                {
                    let (r, c) = (r as usize, c as usize);
                    let blocked = if region.contains(r, c) {
                        self.sub_blocked[(r - region.row0) * region.cols + c - region.col0]
                    } else {
                        let mut cell = [false];
                        blocked_row(r, c, &mut cell);
                        cell[0]
                    };
                    if !blocked {
                        self.traversable[r * cols + c] = true;
                    }
                }
            }
        }
        let unreachable = Plan {
            distance: None,
            waypoint: None,
            reaches_goal: false,
        };
        if !self.traversable[goal.0 * cols + goal.1] {
            self.field.reset(rows, cols);
            return Ok(unreachable);
        }
        let opts = SolveOptions {
            order: self.config.order,
            dx: 1.0,
            window,
            stop: Stop::Reached {
                cell: agent,
                margin: self.config.lookahead_cells + 2.0,
            },
        };
        let mask = Mask::new(rows, cols, &self.traversable)?;
        self.fmm.distance(&mask, &[goal], &opts, &mut self.field)?;
        let Some(distance) = self.field.get(agent.0, agent.1) else {
            return Ok(unreachable);
        };
        descend(
            &self.field,
            agent,
            self.config.lookahead_cells,
            &mut self.descent,
        );
        Ok(Plan {
            distance: Some(distance),
            waypoint: self.descent.waypoint(),
            reaches_goal: self.descent.reached_goal,
        })
    }
}
