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
//! by three masked cells on every side. Every cell the march freezes is a
//! free cell of the window, so everything its relaxation reads (its
//! neighbours' states, and their stencils two cells out) lies within three
//! rows and columns of it, inside the padded grid. The relaxation checks
//! that once a cell and then reads without bounds checks (see
//! [`Fmm::relax_cell`]); the rare jump update, which reaches further, reads
//! with them.
//!
//! A far neighbour of a cell frozen without a tie has that cell as its one
//! frozen neighbour (every cell frozen before it was relaxed, and queued
//! its far neighbours), so its update reads two cells, not its stencil
//! ([`Fmm::far_update`]): the same value, with a quarter of the reads.

use crate::heap::{CellHeap, FAR, FROZEN};
use crate::{DistanceField, Mask, PlanError, Window};

const PAD: usize = 3;
/// How far the relaxation of a cell reads, in rows (`REACH * stride`) and
/// columns: a neighbour's stencil, two cells past the neighbour.
const REACH: usize = 3;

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
        Self {
            order: Order::Second,
            dx: 1.0,
            window: None,
            stop: Stop::Complete,
        }
    }
}

/// Caller-owned workspace of the fast-marching solver. Buffers grow to the
/// largest grid (window) solved and are reused: after the first solve of a
/// given size, solves allocate nothing.
#[derive(Default, Debug)]
pub struct Fmm {
    /// Final value of frozen cells, `f64::INFINITY` elsewhere (the output's
    /// value for cells never solved): the updates read only this, so they
    /// need no flag tests, and the solved window is copied out as it is.
    frozen: Vec<f64>,
    /// `1 / speed` per padded cell (travel time only).
    inv_speed: Vec<f64>,
    /// One-term step per dimension: `[dx, 2 dx / 3]` (first, second order).
    step: [[f64; 2]; 2],
    /// `1 / (2 a)` of the two-term quadratic, by (dim 0, dim 1) term kind
    /// (0 = first order, 1 = second order): a multiply instead of a divide on
    /// the solver's critical path.
    inv_2a: [[f64; 2]; 2],
    heap: CellHeap,
    batch: Vec<u32>,
    /// Padded width.
    stride: usize,
    /// The cells `i` with everything within [`REACH`] rows and columns in
    /// the padded grid are those with `i - inner.0 < inner.1` (wrapping):
    /// set by [`Fmm::march`] from the buffers' length, which it does not
    /// change, and emptied when it returns. Derivable from `stride` and
    /// the length, but kept: deriving it in each test took 1.02-1.04x the
    /// solve's time (`docs/benchmarks.md`).
    inner: (usize, usize),
    idx2: [f64; 2],
    /// Whether every far cell next to a frozen one is far only because
    /// that frozen cell has not been relaxed yet: true until an update of
    /// a far cell gives no value (see [`Fmm::far_update`]).
    far_fresh: bool,
    /// Tests only: every far cell's update from its whole stencil, the
    /// reference for [`Fmm::far_update`].
    #[cfg(test)]
    far_from_stencil: bool,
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
            return Err(PlanError::Shape {
                what: "speed map",
                got: speed.len(),
                want: mask.rows * mask.cols,
            });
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
            return Err(PlanError::BadParameter {
                name: "dx",
                value: opts.dx,
            });
        }
        let win = match opts.window {
            Some(w) => w
                .clipped(mask.rows, mask.cols)
                .ok_or(PlanError::EmptyWindow(w))?,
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
                return Err(PlanError::GoalOutside {
                    goal: (r, c),
                    rows: mask.rows,
                    cols: mask.cols,
                });
            }
            if !win.contains(r, c) {
                return Err(PlanError::GoalOutsideWindow {
                    goal: (r, c),
                    window: win,
                });
            }
            if !free_at(r, c) {
                return Err(PlanError::GoalBlocked { goal: (r, c) });
            }
        }
        let (pr, pc) = (win.rows + 2 * PAD, win.cols + 2 * PAD);
        let n = pr * pc;
        self.stride = pc;
        self.idx2 = [1.0 / (opts.dx * opts.dx); 2];
        self.step = [[opts.dx, opts.dx * (2.0 / 3.0)]; 2];
        let coef = [1.0, 9.0 / 4.0];
        for (k0, c0) in coef.into_iter().enumerate() {
            for (k1, c1) in coef.into_iter().enumerate() {
                let a = self.idx2[0] * c0 + self.idx2[1] * c1;
                self.inv_2a[k0][k1] = 1.0 / (2.0 * a);
            }
        }
        self.frozen.clear();
        self.frozen.resize(n, f64::INFINITY);
        self.heap.reset(n);
        if let Some(s) = speed {
            self.inv_speed.clear();
            self.inv_speed.resize(n, 0.0);
            for r in 0..win.rows {
                let src = (win.row0 + r) * mask.cols + win.col0;
                let dst = (r + PAD) * pc + PAD;
                for c in 0..win.cols {
                    let v = s[src + c];
                    self.inv_speed[dst + c] = 1.0 / v;
                }
            }
        }
        for r in 0..win.rows {
            let dst = (r + PAD) * pc + PAD;
            let src = (win.row0 + r) * mask.cols + win.col0;
            match speed {
                None => self.heap.mark_row(dst, &mask.free[src..src + win.cols]),
                Some(_) => {
                    for c in 0..win.cols {
                        if free_at(win.row0 + r, win.col0 + c) {
                            self.heap.mark(dst + c, FAR);
                        }
                    }
                }
            }
        }
        let to_padded = |r: usize, c: usize| (r - win.row0 + PAD) * pc + (c - win.col0 + PAD);
        // The frozen goals seed the march: their neighbours form the narrow band.
        self.batch.clear();
        for &(r, c) in goals {
            let i = to_padded(r, c);
            if self.heap.state(i) == FAR {
                self.heap.mark(i, FROZEN);
            }
            self.freeze(i, 0.0);
            self.batch.push(i as u32);
        }
        let target = match opts.stop {
            Stop::Reached { cell, .. } if win.contains(cell.0, cell.1) => {
                Some(to_padded(cell.0, cell.1))
            }
            _ => None,
        };
        let limit = match opts.stop {
            Stop::Narrow(v) => v,
            _ => f64::INFINITY,
        };
        let stop = opts.stop;
        let frozen = goals.len()
            + match (opts.order, speed.is_some()) {
                (Order::First, false) => March::<false, false>::run(self, target, limit, stop),
                (Order::Second, false) => March::<true, false>::run(self, target, limit, stop),
                (Order::First, true) => March::<false, true>::run(self, target, limit, stop),
                (Order::Second, true) => March::<true, true>::run(self, target, limit, stop),
            };
        // Copy the solved window out (unsolved cells already hold
        // infinity); outside it, only the last solve's window needs clearing.
        out.prepare_window(mask.rows, mask.cols, win);
        for r in 0..win.rows {
            let src = (r + PAD) * pc + PAD;
            out.write_window_row(win, r, &self.frozen[src..src + win.cols]);
        }
        Ok(SolveStats {
            frozen,
            window: win,
        })
    }

    /// The main loop: relaxes the neighbours of the frozen batch (the goals on
    /// entry), pops the smallest open cell and every cell tied with it, freezes
    /// them, and repeats. Returns the number of cells frozen after the goals.
    /// Tentative values live only in the heap.
    #[inline(always)]
    fn march<const O2: bool, const TT: bool>(
        &mut self,
        target: Option<usize>,
        mut limit: f64,
        stop: Stop,
    ) -> usize {
        let n = self.frozen.len();
        assert_eq!(n, self.heap.cells());
        let margin = REACH * (self.stride + 1);
        self.inner = (margin, n.saturating_sub(2 * margin));
        self.far_fresh = true;
        #[cfg(test)]
        {
            self.far_fresh = !self.far_from_stencil;
        }
        let mut frozen = 0;
        // The cell frozen last when it had no tie (the common case), else
        // `None` and the cells are in `self.batch` (the goals on entry).
        let mut single = None;
        loop {
            match single {
                Some(a) => self.relax_cell::<O2, TT, true>(a),
                None => self.relax_batch::<O2, TT>(),
            }
            let Some((addr, value)) = self.heap.pop() else {
                break;
            };
            if value > limit {
                break;
            }
            self.freeze(addr as usize, value);
            if self.heap.peek_key() == Some(value) {
                self.batch.clear();
                self.batch.push(addr);
                while self.heap.peek_key() == Some(value) {
                    let (a, _) = self.heap.pop().expect("peeked");
                    self.freeze(a as usize, value);
                    self.batch.push(a);
                }
                frozen += self.batch.len();
                single = None;
            } else {
                frozen += 1;
                single = Some(addr as usize);
            }
            // The next cell to pop is most likely the one now on top: its
            // neighbours' values and states are asked for while this
            // batch's neighbours are relaxed.
            if let Some(next) = self.heap.peek_cell() {
                self.prefetch_around::<O2>(next);
            }
            if let (Some(t), Stop::Reached { margin, .. }) = (target, stop) {
                if limit.is_infinite() && self.heap.state(t) == FROZEN {
                    limit = self.frozen[t] + margin;
                }
            }
        }
        // No cell is inner outside a march: the bounds hold only for the
        // buffers this march ran on.
        self.inner = (0, 0);
        frozen
    }

    /// Updates the neighbours of the just-frozen cells in `self.batch`: far
    /// cells join the narrow band, narrow cells get their value recomputed
    /// (replaced up or down, as scikit-fmm; 0 or non-finite means "no update").
    #[inline(always)]
    fn relax_batch<const O2: bool, const TT: bool>(&mut self) {
        for k in 0..self.batch.len() {
            self.relax_cell::<O2, TT, false>(self.batch[k] as usize);
        }
    }

    /// Updates the neighbours of the just-frozen cell `a` (see
    /// [`Fmm::relax_batch`]).
    ///
    /// Checks once that everything within [`REACH`] rows and columns of
    /// `a` is inside the padded grid, which the unchecked reads below rely
    /// on. It always holds: `a` is a free cell of the window.
    #[inline(always)]
    fn relax_cell<const O2: bool, const TT: bool, const LONE: bool>(&mut self, a: usize) {
        let pc = self.stride;
        assert!(self.is_inner(a), "cell {a} too near the padded grid's edge");
        // Written out four times rather than looped: the loop's own
        // bookkeeping is a measurable share of a cell's instructions.
        self.relax_neighbour::<O2, TT, LONE>(a, a - pc);
        self.relax_neighbour::<O2, TT, LONE>(a, a + pc);
        self.relax_neighbour::<O2, TT, LONE>(a, a - 1);
        self.relax_neighbour::<O2, TT, LONE>(a, a + 1);
    }

    /// Updates `nb`, a neighbour of the just-frozen cell `a`, whose
    /// surroundings [`Fmm::relax_cell`] checked. `LONE`: `a` is the one
    /// frozen cell not yet relaxed (it was frozen without a tie), so a far
    /// `nb` takes [`Fmm::far_update`].
    #[inline(always)]
    #[allow(unsafe_code)]
    fn relax_neighbour<const O2: bool, const TT: bool, const LONE: bool>(
        &mut self,
        a: usize,
        nb: usize,
    ) {
        // SAFETY: `nb` and `nb - (a - nb)` are one and two cells from `a`,
        // and a stencil of `nb` reaches two cells further: all within
        // `REACH` of `a`, which `relax_cell` checked to be in the padded
        // grid, of `frozen.len() == heap.cells()` cells.
        let state = unsafe { self.heap.state_unchecked(nb) };
        if state < FAR {
            // Queued: `state` is its slot.
            let d = self.update::<O2, TT>(nb, unsafe { self.stencil_unchecked::<O2>(nb) });
            if usable(d) {
                self.heap.set(state, nb as u32, d);
            }
        } else if state == FAR {
            let d = if LONE && self.far_fresh {
                // SAFETY: it reads `a` and the cell one past it, within
                // `REACH` of `a` as above.
                unsafe { self.far_update::<O2, TT>(a, nb) }
            } else {
                self.update::<O2, TT>(nb, unsafe { self.stencil_unchecked::<O2>(nb) })
            };
            if usable(d) {
                self.heap.push(nb as u32, d);
            } else {
                self.far_fresh = false;
            }
        } else if O2
            && state == FROZEN
            && unsafe { self.frozen_unchecked(a) <= self.frozen_unchecked(nb) }
        {
            self.jump_update::<O2, TT>(a, nb);
        }
    }

    /// Second order: the cell two steps from `a` sees `a` through its
    /// frozen neighbour `nb` ("jump" update, as scikit-fmm). `a` enters
    /// that cell's stencil only as a second neighbour no larger than
    /// `nb`; otherwise its update would reproduce the value it holds, so
    /// the caller tests that first. Rare (about 3 000 a solve on the
    /// 512 house): out of line.
    #[cold]
    #[inline(never)]
    fn jump_update<const O2: bool, const TT: bool>(&mut self, a: usize, nb: usize) {
        let nb2 = 2 * nb - a;
        let state2 = self.heap.state(nb2);
        if state2 < FAR {
            let d = self.update::<O2, TT>(nb2, self.stencil::<O2>(nb2));
            if usable(d) {
                self.heap.set(state2, nb2 as u32, d);
            }
        }
    }

    /// The update of `nb`, a far neighbour of `a`, the one frozen cell not
    /// yet relaxed: the same value as [`Fmm::update`] from `nb`'s stencil,
    /// read from two cells.
    ///
    /// Every other frozen cell has been relaxed, and a relaxed cell's far
    /// neighbours were queued, unless their update gave no value (then
    /// `far_fresh` is false and this is not called). So `a` is `nb`'s one
    /// frozen neighbour: in the other dimension `nb` has no term, and in
    /// `a`'s the term is `a`'s, of the second order where the cell past `a`
    /// is frozen and no larger (as [`terms_second`] picks it).
    ///
    /// # Safety
    /// As for [`Fmm::relax_neighbour`]: `2 a - nb` is within [`REACH`] of `a`.
    #[inline(always)]
    #[allow(unsafe_code)]
    unsafe fn far_update<const O2: bool, const TT: bool>(&self, a: usize, nb: usize) -> f64 {
        let va = unsafe { self.frozen_unchecked(a) };
        let va2 = if O2 {
            unsafe { self.frozen_unchecked(2 * a - nb) }
        } else {
            f64::INFINITY
        };
        // The steps of `one_term`'s two kinds of term (either dimension:
        // both have the same).
        let (v, step) = if va2 <= va {
            (ONE_THIRD * (4.0 * va - va2), self.step[0][1])
        } else {
            (va, self.step[0][0])
        };
        self.advance::<TT>(nb, v, step)
    }

    /// Asks the cache for the rows around cell `i` that its relaxation
    /// reads: the neighbours' states and the frozen values of their
    /// stencils (two rows each way at second order, and the frozen values
    /// three rows away, where the vertical neighbours' stencils end). A
    /// stencil's five values in a row can straddle two cache lines, so
    /// both ends are asked for; in `i`'s own row, the ends the horizontal
    /// neighbours' stencils reach.
    #[inline(always)]
    #[allow(unsafe_code)]
    fn prefetch_around<const O2: bool>(&self, i: usize) {
        let pc = self.stride;
        // One test for all of them: everything asked for is within `REACH`
        // rows and columns of `i`.
        if !self.is_inner(i) {
            return;
        }
        let reach = if O2 { 2 } else { 1 };
        let ends = reach + 1;
        // SAFETY (every call): the cell is within `REACH` rows and columns
        // of `i`, in the grid by the test above.
        unsafe {
            self.prefetch_frozen(i - ends);
            self.prefetch_frozen(i + ends);
            for k in 1..=reach {
                for c in [i - k * pc, i + k * pc] {
                    self.prefetch_frozen(c - 2);
                    self.prefetch_frozen(c + 2);
                    self.heap.prefetch_state(c);
                }
            }
            if O2 {
                self.prefetch_frozen(i - REACH * pc);
                self.prefetch_frozen(i + REACH * pc);
            }
        }
    }

    /// Asks the cache for `self.frozen[i]`.
    ///
    /// # Safety
    /// `i < self.frozen.len()`.
    #[inline(always)]
    #[allow(unsafe_code)]
    unsafe fn prefetch_frozen(&self, i: usize) {
        debug_assert!(i < self.frozen.len());
        // SAFETY: as the caller promises.
        crate::prefetch(Some(unsafe { self.frozen.get_unchecked(i) }));
    }

    /// Whether everything within [`REACH`] rows and columns of cell `i`
    /// is in the padded grid, of `frozen.len() == heap.cells()` cells
    /// (during [`Fmm::march`]).
    #[inline(always)]
    fn is_inner(&self, i: usize) -> bool {
        i.wrapping_sub(self.inner.0) < self.inner.1
    }

    #[inline(always)]
    fn freeze(&mut self, i: usize, value: f64) {
        self.frozen[i] = value;
    }

    /// The upwind update of cell `i` from its frozen neighbours, `stencil`
    /// (from [`Fmm::stencil`]).
    #[inline(always)]
    fn update<const O2: bool, const TT: bool>(&self, i: usize, stencil: Stencil) -> f64 {
        let terms = if O2 {
            terms_second(&stencil)
        } else {
            terms_first(&stencil)
        };
        self.solve_quadratic::<TT>(i, &terms)
    }

    /// The frozen values around `i` that its update reads, by dimension
    /// (rows, then columns): two cells back, one back, one on, two on. At
    /// first order the cells two away are not read (infinity).
    #[inline(always)]
    fn stencil<const O2: bool>(&self, i: usize) -> Stencil {
        stencil_from::<O2>(i, self.stride, |j| self.frozen[j])
    }

    /// [`Fmm::stencil`] without bounds checks.
    ///
    /// # Safety
    /// `i - 2 * stride` and `i + 2 * stride` must be cells of the padded grid.
    #[inline(always)]
    #[allow(unsafe_code)]
    unsafe fn stencil_unchecked<const O2: bool>(&self, i: usize) -> Stencil {
        // SAFETY: every index read is within two rows or columns of `i`,
        // as the caller promises.
        stencil_from::<O2>(i, self.stride, |j| unsafe { self.frozen_unchecked(j) })
    }

    /// `self.frozen[i]` without the bounds check.
    ///
    /// # Safety
    /// `i < self.frozen.len()`.
    #[inline(always)]
    #[allow(unsafe_code)]
    unsafe fn frozen_unchecked(&self, i: usize) -> f64 {
        debug_assert!(i < self.frozen.len());
        // SAFETY: as the caller promises.
        unsafe { *self.frozen.get_unchecked(i) }
    }

    /// The one-term update of cell `i` from the term `(c, v)` of
    /// dimension `dim`: `v + dx / (sqrt(c) speed)`, the step looked up.
    #[inline(always)]
    fn one_term<const TT: bool>(&self, i: usize, c: f64, v: f64, dim: usize) -> f64 {
        let step = if c == 1.0 {
            self.step[dim][0]
        } else {
            self.step[dim][1]
        };
        self.advance::<TT>(i, v, step)
    }

    /// `v` plus `step` (of cell size), over the speed of cell `i` for
    /// travel time.
    #[inline(always)]
    fn advance<const TT: bool>(&self, i: usize, v: f64, step: f64) -> f64 {
        v + if TT { step * self.inv_speed[i] } else { step }
    }

    /// Solves `sum_k w_k c_k (t - v_k)^2 = 1 / speed^2` for the larger root,
    /// `w_k = 1 / dx^2`. One term: closed form `v + dx / (sqrt(c) speed)`. Two
    /// terms: the quadratic with scikit-fmm's operation order; a degenerate
    /// discriminant gives 0 ("no update") for distance, and the smaller
    /// one-term solution for travel time (as scikit-fmm's fallback).
    #[inline(always)]
    fn solve_quadratic<const TT: bool>(&self, i: usize, terms: &[(f64, f64); 2]) -> f64 {
        let [(c0, v0), (c1, v1)] = *terms;
        if c1 == 0.0 {
            return if c0 == 0.0 {
                0.0
            } else {
                self.one_term::<TT>(i, c0, v0, 0)
            };
        }
        if c0 == 0.0 {
            return self.one_term::<TT>(i, c1, v1, 1);
        }
        let rhs = if TT {
            self.inv_speed[i] * self.inv_speed[i]
        } else {
            1.0
        };
        let [w0, w1] = self.idx2;
        // scikit-fmm sums `a` and `c` from 0 and forms `b = 0 - p0 - p1`.
        // Here `a` and `c` start from their first product, which is never
        // negative, so adding it to 0 changes no bit; and `minus_b` is
        // `p0 + p1`, the exact negation of `b` but for the sign of a zero
        // `b`, which neither `b * b` nor `-b + sqrt(det)` with `det > 0`
        // can see (nor `det == 0`, where both give `+0`). One addition
        // fewer on the path to the result.
        let a = w0 * c0 + w1 * c1;
        let inv_2a = self.inv_2a[(c0 != 1.0) as usize][(c1 != 1.0) as usize];
        let minus_b = w0 * 2.0 * c0 * v0 + w1 * 2.0 * c1 * v1;
        let c = w0 * c0 * (v0 * v0) + w1 * c1 * (v1 * v1) - rhs;
        let det = minus_b * minus_b - 4.0 * a * c;
        // scikit-fmm divides by 2 and by a; multiplying by the precomputed
        // reciprocal differs from it by at most one rounding.
        if det > 0.0 || (TT && det == 0.0) {
            (minus_b + det.sqrt()) * inv_2a
        } else if TT {
            self.one_term::<TT>(i, c0, v0, 0)
                .min(self.one_term::<TT>(i, c1, v1, 1))
        } else {
            0.0
        }
    }
}

/// Whether an update's result `d` (never negative) is a value: not 0 ("no
/// update") and finite. One integer compare: `0 < d < inf` holds exactly
/// when `d`'s bits less one are below infinity's less one.
#[inline(always)]
fn usable(d: f64) -> bool {
    d.to_bits().wrapping_sub(1) < f64::INFINITY.to_bits() - 1
}

/// The march compiled for the CPU's instruction set (`pulp`): the same
/// operations, so the same bits, with the encodings of the widest set the
/// CPU has.
struct March<'a, const O2: bool, const TT: bool> {
    fmm: &'a mut Fmm,
    target: Option<usize>,
    limit: f64,
    stop: Stop,
}

impl<'a, const O2: bool, const TT: bool> March<'a, O2, TT> {
    /// [`Fmm::march`] through `pulp`'s dispatch.
    fn run(fmm: &'a mut Fmm, target: Option<usize>, limit: f64, stop: Stop) -> usize {
        pulp::Arch::new().dispatch(March::<O2, TT> {
            fmm,
            target,
            limit,
            stop,
        })
    }
}

impl<const O2: bool, const TT: bool> pulp::WithSimd for March<'_, O2, TT> {
    type Output = usize;
    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) -> usize {
        self.fmm.march::<O2, TT>(self.target, self.limit, self.stop)
    }
}

/// The weight of the cell past the nearest in a second-order term's value.
const ONE_THIRD: f64 = 1.0 / 3.0;

/// A cell's frozen neighbours two either side, by dimension: see
/// [`Fmm::stencil`].
type Stencil = [[f64; 4]; 2];

/// The stencil of `i` in a grid of width `stride`, each value read with
/// `at` (see [`Fmm::stencil`]).
#[inline(always)]
fn stencil_from<const O2: bool>(i: usize, stride: usize, at: impl Fn(usize) -> f64) -> Stencil {
    let mut out = [[f64::INFINITY; 4]; 2];
    for (dim, off) in [stride, 1].into_iter().enumerate() {
        out[dim][1] = at(i - off);
        out[dim][2] = at(i + off);
        if O2 {
            out[dim][0] = at(i - 2 * off);
            out[dim][3] = at(i + 2 * off);
        }
    }
    out
}

/// Per dimension: `(coefficient, value)` of the upwind term, coefficient
/// 0 (no frozen neighbour) or 1 (first order, value = nearest frozen).
#[inline(always)]
fn terms_first(stencil: &Stencil) -> [(f64, f64); 2] {
    let mut terms = [(0.0, 0.0); 2];
    for (dim, &[_, a1, b1, _]) in stencil.iter().enumerate() {
        // Values are non-negative: no absolute values needed.
        let value = a1.min(b1);
        terms[dim] = if value < f64::INFINITY {
            (1.0, value)
        } else {
            (0.0, 0.0)
        };
    }
    terms
}

/// As [`terms_first`], with coefficient 9/4 and value `(4 v1 - v2) / 3`
/// where two frozen cells line up (second order).
#[inline(always)]
fn terms_second(stencil: &Stencil) -> [(f64, f64); 2] {
    const AA: f64 = 9.0 / 4.0;
    let mut terms = [(0.0, 0.0); 2];
    for (dim, &[a2, a1, b1, b2]) in stencil.iter().enumerate() {
        // As scikit-fmm: side -1 first, then side +1 if strictly nearer;
        // the second neighbour is taken on the winning side, and kept from
        // side -1 when side +1 wins without a usable one.
        let mut value1 = a1;
        let mut value2 = if a1 < f64::INFINITY && a2 <= a1 {
            a2
        } else {
            f64::INFINITY
        };
        let take_b = b1 < value1;
        value1 = if take_b { b1 } else { value1 };
        value2 = if take_b && b2 <= b1 { b2 } else { value2 };
        terms[dim] = if value2 < f64::INFINITY {
            (AA, ONE_THIRD * (4.0 * value1 - value2))
        } else if value1 < f64::INFINITY {
            (1.0, value1)
        } else {
            (0.0, 0.0)
        };
    }
    terms
}

/// What a solve did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SolveStats {
    /// Cells solved (goals included).
    pub frozen: usize,
    /// The window that was solved (the whole grid if none was given).
    pub window: Window,
}

#[cfg(test)]
mod tests {
    use super::{usable, Fmm, Order, SolveOptions, Stop};
    use crate::{DistanceField, Mask, Window};
    use proptest::prelude::*;

    /// One solve's field and stats, with far cells updated by
    /// [`Fmm::far_update`] or from their whole stencil.
    fn solve_with(
        from_stencil: bool,
        mask: &Mask<'_>,
        speed: Option<&[f64]>,
        goals: &[(usize, usize)],
        opts: &SolveOptions,
    ) -> (Vec<u64>, usize) {
        let mut fmm = Fmm {
            far_from_stencil: from_stencil,
            ..Fmm::default()
        };
        let mut out = DistanceField::new();
        let stats = match speed {
            Some(s) => fmm.travel_time(mask, s, goals, opts, &mut out),
            None => fmm.distance(mask, goals, opts, &mut out),
        }
        .expect("a valid solve");
        let bits = out.data().iter().map(|v| v.to_bits()).collect();
        (bits, stats.frozen)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]
        /// The far cells' two-cell update gives every field the bits of
        /// the update from the whole stencil: both orders, distance and
        /// travel time, ties (open grids, several goals, unit speeds),
        /// windows, early stops, and updates that give no value (cells of
        /// 1e307 overflow; speeds of 1e-310 have an infinite inverse),
        /// after which the whole stencil is read again.
        #[test]
        fn far_updates_match_the_whole_stencil(
            (rows, cols) in (3usize..24, 3usize..24),
            wall_share in prop::sample::select(vec![0.0f64, 0.15, 0.4]),
            walls in prop::collection::vec(0.0f64..1.0, 24 * 24),
            goals in prop::collection::vec((0usize..24, 0usize..24), 1..4),
            second in any::<bool>(),
            dx in prop::sample::select(vec![1.0f64, 0.05, 1.7, 1e307]),
            speeds in prop::option::of(prop::collection::vec(
                prop::sample::select(vec![1.0f64, 0.5, 2.0, 0.37, 1e-310, 1e300]),
                24 * 24,
            )),
            window in prop::option::of((0usize..12, 0usize..12, 3usize..24, 3usize..24)),
            narrow in prop::option::of(0.0f64..30.0),
        ) {
            let mut free: Vec<bool> = (0..rows * cols)
                .map(|i| walls[i] >= wall_share)
                .collect();
            let window = window.map(|(row0, col0, r, c)| Window { row0, col0, rows: r, cols: c });
            let win = window
                .and_then(|w| w.clipped(rows, cols))
                .unwrap_or(Window::full(rows, cols));
            let goals: Vec<(usize, usize)> = goals
                .into_iter()
                .map(|(r, c)| (win.row0 + r % win.rows, win.col0 + c % win.cols))
                .collect();
            for &(r, c) in &goals {
                free[r * cols + c] = true;
            }
            let speed: Option<Vec<f64>> = speeds.map(|s| {
                let mut s = s[..rows * cols].to_vec();
                for &(r, c) in &goals {
                    s[r * cols + c] = 1.0;
                }
                s
            });
            let mask = Mask::new(rows, cols, &free).expect("mask");
            let opts = SolveOptions {
                order: if second { Order::Second } else { Order::First },
                dx,
                window: Some(win),
                stop: narrow.map_or(Stop::Complete, |v| Stop::Narrow(v * dx)),
            };
            let two_cells = solve_with(false, &mask, speed.as_deref(), &goals, &opts);
            let stencil = solve_with(true, &mask, speed.as_deref(), &goals, &opts);
            prop_assert_eq!(two_cells.1, stencil.1, "cells frozen");
            for (i, (a, b)) in two_cells.0.iter().zip(&stencil.0).enumerate() {
                prop_assert_eq!(
                    a, b,
                    "cell ({}, {}): {} against {}",
                    i / cols, i % cols, f64::from_bits(*a), f64::from_bits(*b)
                );
            }
        }
    }

    /// The one-compare test agrees with `d != 0 && d is finite` on every
    /// value an update can give (none negative), its edges, and NaN.
    #[test]
    fn usable_is_nonzero_and_finite() {
        let tiny = f64::from_bits(1);
        let mut values = vec![
            0.0,
            -0.0,
            tiny,
            f64::MIN_POSITIVE,
            0.5,
            1.0,
            1e300,
            f64::MAX,
            f64::INFINITY,
            f64::NAN,
            f64::from_bits(f64::INFINITY.to_bits() - 1),
        ];
        values.extend((0..2000).map(|k| (k as f64 * 0.37).exp2() * 1e-300));
        for d in values {
            assert_eq!(usable(d), d != 0.0 && d.is_finite(), "{d:e}");
        }
    }
}
