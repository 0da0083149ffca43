//! Fast marching (Sethian) on a 2D grid, with scikit-fmm's semantics.
//!
//! The zero level set is the set of goal cells (distance 0); obstacle cells are
//! masked out; every other cell gets the first- or second-order upwind solution
//! of `|grad T| = 1 / speed` marched outward in order of increasing value. Cells
//! that the front never reaches are unreachable. The update rules, the
//! tie handling (every cell whose value equals the popped one is frozen before
//! the neighbours are updated), the second-order "jump" update and the
//! degenerate-discriminant rule all follow scikit-fmm, so the fields agree with
//! `skfmm.distance(phi, dx, order)` / `skfmm.travel_time` to rounding.
//!
//! Internally the solve runs on a copy of the grid (or of a window of it) padded
//! by two masked cells on every side, so neighbour look-ups need no bounds
//! checks beyond the slice's own.

use crate::heap::CellHeap;
use crate::{DistanceField, Mask, PlanError, Window};

const FAR: u8 = 0;
const NARROW: u8 = 1;
const FROZEN: u8 = 2;
const MASKED: u8 = 3;
const PAD: usize = 2;

/// Accuracy of the upwind finite differences.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Order {
    /// First-order upwind differences.
    First,
    /// Second-order upwind differences where two frozen cells line up
    /// (scikit-fmm's default).
    #[default]
    Second,
}

impl Order {
    /// From 1 or 2.
    pub fn from_number(n: u32) -> Option<Order> {
        match n {
            1 => Some(Order::First),
            2 => Some(Order::Second),
            _ => None,
        }
    }
}

/// When to stop marching.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum Stop {
    /// March until every reachable cell is solved.
    #[default]
    Complete,
    /// Stop once the smallest open value exceeds this (scikit-fmm's `narrow`);
    /// cells beyond it are reported unreachable.
    Narrow(f64),
    /// Stop once `cell` (row, col) is solved and the front has moved `margin`
    /// further; enough to descend from `cell` over `margin` cells.
    Reached {
        /// The cell that must be solved (usually the agent's).
        cell: (usize, usize),
        /// How far past its value to keep marching, in the field's units.
        margin: f64,
    },
}

/// Options of one solve.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SolveOptions {
    /// Difference order.
    pub order: Order,
    /// Cell size in the output's length unit (1.0 = distances in cells).
    pub dx: f64,
    /// Limit the solve to this window; cells outside are treated as obstacles.
    pub window: Option<Window>,
    /// Early stop.
    pub stop: Stop,
}

impl Default for SolveOptions {
    fn default() -> Self {
        Self { order: Order::Second, dx: 1.0, window: None, stop: Stop::Complete }
    }
}

/// Caller-owned workspace of the fast-marching solver. Buffers grow to the
/// largest grid (window) solved and are reused: after the first solve of a
/// given size, solves allocate nothing.
#[derive(Default, Debug)]
pub struct Fmm {
    flags: Vec<u8>,
    dist: Vec<f64>,
    /// Right-hand side `1 / speed^2` per padded cell (travel time only).
    rhs: Vec<f64>,
    heap: CellHeap,
    batch: Vec<u32>,
    /// Padded width.
    stride: usize,
    idx2: [f64; 2],
    order: Order,
    travel_time: bool,
}

impl Fmm {
    /// An empty workspace.
    pub fn new() -> Self {
        Self::default()
    }

    /// Distance from the goal cells through the free cells of `mask`
    /// (`skfmm.distance`). Writes `out` (resized to the mask's shape): distance in
    /// units of `dx`, `f64::INFINITY` on obstacles, outside the window and on
    /// unreachable cells.
    ///
    /// # Errors
    /// No goal, a goal outside the grid or window, or a goal on an obstacle.
    pub fn distance(
        &mut self,
        mask: &Mask<'_>,
        goals: &[(usize, usize)],
        opts: &SolveOptions,
        out: &mut DistanceField,
    ) -> Result<SolveStats, PlanError> {
        self.solve(mask, None, goals, opts, out)
    }

    /// Travel time from the goal cells with a per-cell speed (`skfmm.travel_time`):
    /// `speed` is row-major in the mask's shape, cells with speed <= 0 or
    /// non-finite count as obstacles.
    ///
    /// # Errors
    /// As [`Fmm::distance`], and a speed map of the wrong size.
    pub fn travel_time(
        &mut self,
        mask: &Mask<'_>,
        speed: &[f64],
        goals: &[(usize, usize)],
        opts: &SolveOptions,
        out: &mut DistanceField,
    ) -> Result<SolveStats, PlanError> {
        if speed.len() != mask.rows * mask.cols {
            return Err(PlanError::Shape { what: "speed map", got: speed.len(), want: mask.rows * mask.cols });
        }
        self.solve(mask, Some(speed), goals, opts, out)
    }

    fn solve(
        &mut self,
        mask: &Mask<'_>,
        speed: Option<&[f64]>,
        goals: &[(usize, usize)],
        opts: &SolveOptions,
        out: &mut DistanceField,
    ) -> Result<SolveStats, PlanError> {
        if !(opts.dx.is_finite() && opts.dx > 0.0) {
            return Err(PlanError::BadParameter { name: "dx", value: opts.dx });
        }
        let win = match opts.window {
            Some(w) => w.clipped(mask.rows, mask.cols).ok_or(PlanError::EmptyWindow(w))?,
            None => Window::full(mask.rows, mask.cols),
        };
        if goals.is_empty() {
            return Err(PlanError::NoGoal);
        }
        let free_at = |r: usize, c: usize| {
            let i = r * mask.cols + c;
            mask.free[i] && speed.is_none_or(|s| s[i].is_finite() && s[i] > 0.0)
        };
        for &(r, c) in goals {
            if r >= mask.rows || c >= mask.cols {
                return Err(PlanError::GoalOutside { goal: (r, c), rows: mask.rows, cols: mask.cols });
            }
            if !win.contains(r, c) {
                return Err(PlanError::GoalOutsideWindow { goal: (r, c), window: win });
            }
            if !free_at(r, c) {
                return Err(PlanError::GoalBlocked { goal: (r, c) });
            }
        }
        let (pr, pc) = (win.rows + 2 * PAD, win.cols + 2 * PAD);
        let n = pr * pc;
        self.stride = pc;
        self.order = opts.order;
        self.idx2 = [1.0 / (opts.dx * opts.dx); 2];
        self.travel_time = speed.is_some();
        self.flags.clear();
        self.flags.resize(n, MASKED);
        self.dist.clear();
        self.dist.resize(n, 0.0);
        self.heap.reset(n);
        if let Some(s) = speed {
            self.rhs.clear();
            self.rhs.resize(n, 0.0);
            for r in 0..win.rows {
                let src = (win.row0 + r) * mask.cols + win.col0;
                let dst = (r + PAD) * pc + PAD;
                for c in 0..win.cols {
                    let v = s[src + c];
                    self.rhs[dst + c] = 1.0 / (v * v);
                }
            }
        }
        for r in 0..win.rows {
            let dst = (r + PAD) * pc + PAD;
            for c in 0..win.cols {
                if free_at(win.row0 + r, win.col0 + c) {
                    self.flags[dst + c] = FAR;
                }
            }
        }
        let to_padded = |r: usize, c: usize| (r - win.row0 + PAD) * pc + (c - win.col0 + PAD);
        for &(r, c) in goals {
            let i = to_padded(r, c);
            self.flags[i] = FROZEN;
            self.dist[i] = 0.0;
        }
        // Narrow band: far neighbours of the frozen goals.
        for &(r, c) in goals {
            let i = to_padded(r, c);
            for nb in [i - pc, i + pc, i - 1, i + 1] {
                if self.flags[nb] == FAR {
                    self.flags[nb] = NARROW;
                    let d = self.update(nb);
                    self.dist[nb] = d;
                    self.heap.push(nb as u32, d.abs());
                }
            }
        }
        let target = match opts.stop {
            Stop::Reached { cell, .. } if win.contains(cell.0, cell.1) => Some(to_padded(cell.0, cell.1)),
            _ => None,
        };
        let mut limit = match opts.stop {
            Stop::Narrow(v) => v,
            _ => f64::INFINITY,
        };
        let mut frozen = goals.len();
        self.batch.clear();
        while let Some((addr, value)) = self.heap.pop() {
            if value > limit {
                break;
            }
            self.flags[addr as usize] = FROZEN;
            self.batch.clear();
            self.batch.push(addr);
            while self.heap.peek_key() == Some(value) {
                let (a, _) = self.heap.pop().expect("peeked");
                self.flags[a as usize] = FROZEN;
                self.batch.push(a);
            }
            frozen += self.batch.len();
            if let (Some(t), Stop::Reached { margin, .. }) = (target, opts.stop) {
                if limit.is_infinite() && self.flags[t] == FROZEN {
                    limit = self.dist[t].abs() + margin;
                }
            }
            for k in 0..self.batch.len() {
                let a = self.batch[k] as usize;
                for (off, sign) in [(pc, -1isize), (pc, 1), (1, -1), (1, 1)] {
                    let nb = offset(a, off, sign);
                    match self.flags[nb] {
                        NARROW => {
                            let d = self.update(nb);
                            if d != 0.0 && d.is_finite() {
                                self.heap.set(nb as u32, d.abs());
                                self.dist[nb] = d;
                            }
                        }
                        FAR => {
                            let d = self.update(nb);
                            if d != 0.0 && d.is_finite() {
                                self.dist[nb] = d;
                                self.flags[nb] = NARROW;
                                self.heap.push(nb as u32, d.abs());
                            }
                        }
                        _ => {}
                    }
                    if self.order == Order::Second && self.flags[nb] == FROZEN {
                        let nb2 = offset(a, 2 * off, sign);
                        if self.flags[nb2] == NARROW {
                            let d = self.update(nb2);
                            if d != 0.0 && d.is_finite() {
                                self.heap.set(nb2 as u32, d.abs());
                                self.dist[nb2] = d;
                            }
                        }
                    }
                }
            }
        }
        // Copy the solved window out.
        out.reset(mask.rows, mask.cols);
        for r in 0..win.rows {
            let src = (r + PAD) * pc + PAD;
            let dst = (win.row0 + r) * mask.cols + win.col0;
            let flags = &self.flags[src..src + win.cols];
            let dist = &self.dist[src..src + win.cols];
            for (c, (&f, &d)) in flags.iter().zip(dist).enumerate() {
                if f == FROZEN {
                    out.data[dst + c] = d;
                }
            }
        }
        Ok(SolveStats { frozen, window: win })
    }

    /// The upwind update of cell `i` from its frozen neighbours.
    #[inline]
    fn update(&self, i: usize) -> f64 {
        match self.order {
            Order::First => self.update_first(i),
            Order::Second => self.update_second(i),
        }
    }

    #[inline]
    fn update_first(&self, i: usize) -> f64 {
        let mut terms = [(0.0, 0.0, 0.0); 2];
        for (dim, off) in [self.stride, 1].into_iter().enumerate() {
            let mut value = f64::MAX;
            for nb in [i - off, i + off] {
                if self.flags[nb] == FROZEN && self.dist[nb].abs() < value.abs() {
                    value = self.dist[nb];
                }
            }
            if value < f64::MAX {
                let w = self.idx2[dim];
                terms[dim] = (w, w * 2.0 * value, w * (value * value));
            }
        }
        self.solve_quadratic(i, &terms)
    }

    #[inline]
    fn update_second(&self, i: usize) -> f64 {
        const AA: f64 = 9.0 / 4.0;
        const ONE_THIRD: f64 = 1.0 / 3.0;
        let mut terms = [(0.0, 0.0, 0.0); 2];
        for (dim, off) in [self.stride, 1].into_iter().enumerate() {
            let mut value1 = f64::MAX;
            let mut value2 = f64::MAX;
            for (nb, nb2) in [(i - off, i.wrapping_sub(2 * off)), (i + off, i + 2 * off)] {
                if self.flags[nb] == FROZEN && self.dist[nb].abs() < value1.abs() {
                    value1 = self.dist[nb];
                    // nb2 is inside the padded grid whenever nb is an unmasked cell.
                    let d2 = self.dist[nb2];
                    if self.flags[nb2] == FROZEN
                        && ((d2 <= value1 && value1 >= 0.0) || (d2 >= value1 && value1 <= 0.0))
                    {
                        value2 = d2;
                    }
                }
            }
            let w = self.idx2[dim];
            if value2 < f64::MAX {
                let tp = ONE_THIRD * (4.0 * value1 - value2);
                terms[dim] = (w * AA, w * 2.0 * AA * tp, w * AA * (tp * tp));
            } else if value1 < f64::MAX {
                terms[dim] = (w, w * 2.0 * value1, w * (value1 * value1));
            }
        }
        self.solve_quadratic(i, &terms)
    }

    /// Larger root of `a t^2 + b t + c = rhs`, summed over the dimensions'
    /// terms `(a_k, -b_k, c_k)`. Distance: a degenerate discriminant gives 0
    /// ("no update"), as in scikit-fmm. Travel time: falls back to the
    /// one-dimensional solutions and takes the smaller.
    #[inline]
    fn solve_quadratic(&self, i: usize, terms: &[(f64, f64, f64); 2]) -> f64 {
        let rhs = if self.travel_time { self.rhs[i] } else { 1.0 };
        let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
        for t in terms {
            a += t.0;
            b -= t.1;
            c += t.2;
        }
        c -= rhs;
        let det = b * b - 4.0 * a * c;
        if !self.travel_time {
            return if det > 0.0 { (-b + det.sqrt()) / 2.0 / a } else { 0.0 };
        }
        if det >= 0.0 {
            return (-b + det.sqrt()) / 2.0 / a;
        }
        // Drop one dimension at a time.
        let mut best = f64::INFINITY;
        for t in terms {
            if t.0 == 0.0 {
                continue;
            }
            let (a, b, c) = (t.0, -t.1, t.2 - rhs);
            let det = b * b - 4.0 * a * c;
            if det >= 0.0 {
                best = best.min((-b + det.sqrt()) / 2.0 / a);
            }
        }
        best
    }
}

#[inline]
fn offset(i: usize, off: usize, sign: isize) -> usize {
    if sign < 0 {
        i - off
    } else {
        i + off
    }
}

/// What a solve did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SolveStats {
    /// Cells solved (goals included).
    pub frozen: usize,
    /// The window that was solved (the whole grid if none was given).
    pub window: Window,
}
