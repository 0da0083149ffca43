//! Path planning on a top-down grid: fast-marching distance fields with
//! scikit-fmm's semantics ([`Fmm`]), obstacle dilation by the agent's radius
//! ([`dilate_disk`]), steepest descent to a short-term waypoint
//! ([`descend`]), the local controller ([`steer`]) and progress monitoring
//! ([`ProgressMonitor`]); [`Planner`] ties them together for one agent.
//!
//! Grids are row-major; cell `(row, col)`. This crate takes a free/blocked mask
//! and cell coordinates, never a scene, a map type or a file.

mod control;
mod descent;
mod dilate;
mod fmm;
mod heap;
mod planner;

pub use control::{steer, wrap_angle, Command, Progress, ProgressMonitor};
pub use descent::{descend, Descent};
pub use dilate::{dilate_disk, DilateScratch};
pub use fmm::{Fmm, Order, SolveOptions, SolveStats, Stop};
pub use planner::{Plan, Planner, PlannerConfig};

/// A borrowed free/blocked mask: `free[r * cols + c]` is true where the agent
/// may be.
#[derive(Clone, Copy, Debug)]
pub struct Mask<'a> {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Row-major, `rows * cols` entries.
    pub free: &'a [bool],
}

impl<'a> Mask<'a> {
    /// Wraps a slice, checking its length.
    ///
    /// # Errors
    /// If `free.len() != rows * cols`.
    pub fn new(rows: usize, cols: usize, free: &'a [bool]) -> Result<Self, PlanError> {
        if free.len() != rows * cols {
            return Err(PlanError::Shape {
                what: "mask",
                got: free.len(),
                want: rows * cols,
            });
        }
        Ok(Self { rows, cols, free })
    }

    /// Whether `(r, c)` is inside and free.
    pub fn is_free(&self, r: usize, c: usize) -> bool {
        r < self.rows && c < self.cols && self.free[r * self.cols + c]
    }
}

/// A rectangle of cells: rows `row0..row0 + rows`, columns `col0..col0 + cols`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    /// First row.
    pub row0: usize,
    /// First column.
    pub col0: usize,
    /// Number of rows.
    pub rows: usize,
    /// Number of columns.
    pub cols: usize,
}

impl Window {
    /// The whole `rows x cols` grid.
    pub fn full(rows: usize, cols: usize) -> Self {
        Self {
            row0: 0,
            col0: 0,
            rows,
            cols,
        }
    }

    /// The bounding box of `cells` grown by `margin` on every side, clipped to a
    /// `rows x cols` grid. `None` for no cells.
    pub fn around(
        cells: &[(usize, usize)],
        margin: usize,
        rows: usize,
        cols: usize,
    ) -> Option<Self> {
        let (mut r0, mut c0, mut r1, mut c1) = (usize::MAX, usize::MAX, 0, 0);
        for &(r, c) in cells {
            r0 = r0.min(r);
            c0 = c0.min(c);
            r1 = r1.max(r);
            c1 = c1.max(c);
        }
        if cells.is_empty() {
            return None;
        }
        let r0 = r0.saturating_sub(margin);
        let c0 = c0.saturating_sub(margin);
        let r1 = (r1 + margin).min(rows.saturating_sub(1));
        let c1 = (c1 + margin).min(cols.saturating_sub(1));
        Window {
            row0: r0,
            col0: c0,
            rows: r1 + 1 - r0,
            cols: c1 + 1 - c0,
        }
        .clipped(rows, cols)
    }

    /// The window that holds every cell a first-order solve from `source`
    /// with [`Stop::Narrow`]`(band)` and cell size `dx` can freeze, clipped
    /// to a `rows x cols` grid (`None` if `source` is outside it). Such a
    /// solve gives the same field with this window as without one.
    ///
    /// Why: a first-order update exceeds the smaller of the frozen values
    /// it reads by at least `dx / sqrt(2)` (the two-term update with equal
    /// values), so a frozen value of at most `band` lies at most
    /// `sqrt(2) band / dx` steps from the source. Cells outside that reach
    /// are never frozen and enter no frozen cell's update.
    pub fn narrow_reach(
        source: (usize, usize),
        band: f64,
        dx: f64,
        rows: usize,
        cols: usize,
    ) -> Option<Self> {
        if source.0 >= rows || source.1 >= cols {
            return None;
        }
        let steps = std::f64::consts::SQRT_2 * band / dx;
        // Two cells more than the bound, against rounding.
        let reach = if steps.is_finite() && steps < (rows + cols) as f64 {
            steps.max(0.0).ceil() as usize + 2
        } else {
            rows + cols
        };
        Window::around(&[source], reach, rows, cols)
    }

    /// This window clipped to a `rows x cols` grid; `None` if nothing is left.
    pub fn clipped(self, rows: usize, cols: usize) -> Option<Self> {
        let r1 = (self.row0 + self.rows).min(rows);
        let c1 = (self.col0 + self.cols).min(cols);
        (self.row0 < r1 && self.col0 < c1).then(|| Window {
            row0: self.row0,
            col0: self.col0,
            rows: r1 - self.row0,
            cols: c1 - self.col0,
        })
    }

    /// Whether the window holds `(r, c)`.
    pub fn contains(&self, r: usize, c: usize) -> bool {
        r >= self.row0 && r < self.row0 + self.rows && c >= self.col0 && c < self.col0 + self.cols
    }
}

/// A solved field, row-major: distance (or travel time) per cell,
/// `f64::INFINITY` where the cell is blocked, outside the solved window, or
/// unreachable. Owned by the caller and reused across solves.
///
/// Invariant: every cell outside the window `finite_in` is infinity (every
/// cell, when it is `None`), so a windowed solve clears that window and
/// writes its own instead of clearing the whole grid.
#[derive(Clone, Debug, Default)]
pub struct DistanceField {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
    finite_in: Option<Window>,
}

impl PartialEq for DistanceField {
    fn eq(&self, other: &Self) -> bool {
        (self.rows, self.cols) == (other.rows, other.cols) && self.data == other.data
    }
}

impl DistanceField {
    /// An empty field (grows on first solve).
    pub fn new() -> Self {
        Self::default()
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Values, row-major, `rows * cols`.
    pub fn data(&self) -> &[f64] {
        &self.data
    }

    /// The values, row-major, taken out.
    pub fn into_data(self) -> Vec<f64> {
        self.data
    }

    /// Resizes to `rows x cols` and sets every cell unreachable.
    pub fn reset(&mut self, rows: usize, cols: usize) {
        self.rows = rows;
        self.cols = cols;
        self.data.clear();
        self.data.resize(rows * cols, f64::INFINITY);
        self.finite_in = None;
    }

    /// Makes `rows x cols` cells ready for a solve that then writes every
    /// row of `win` (inside the grid) with [`DistanceField::write_window_row`]:
    /// every cell outside it is infinity. Only the last solve's window is
    /// cleared when the shape is the same.
    pub(crate) fn prepare_window(&mut self, rows: usize, cols: usize, win: Window) {
        if (self.rows, self.cols) != (rows, cols) || self.data.len() != rows * cols {
            self.reset(rows, cols);
        } else if let Some(last) = self.finite_in.filter(|&last| last != win) {
            for r in last.row0..last.row0 + last.rows {
                let at = r * cols + last.col0;
                self.data[at..at + last.cols].fill(f64::INFINITY);
            }
        }
        self.finite_in = Some(win);
    }

    /// Writes row `r` of the solved window `win` (`vals`, `win.cols` long).
    pub(crate) fn write_window_row(&mut self, win: Window, r: usize, vals: &[f64]) {
        let at = (win.row0 + r) * self.cols + win.col0;
        self.data[at..at + win.cols].copy_from_slice(vals);
    }

    /// The value at `(r, c)`; `None` outside the grid or where unreachable.
    #[inline]
    pub fn get(&self, r: usize, c: usize) -> Option<f64> {
        if r < self.rows && c < self.cols {
            let v = self.data[r * self.cols + c];
            v.is_finite().then_some(v)
        } else {
            None
        }
    }

    /// The raw value at signed `(r, c)`: infinity outside or where unreachable.
    #[inline]
    pub fn at(&self, r: i64, c: i64) -> f64 {
        if r >= 0 && c >= 0 && (r as usize) < self.rows && (c as usize) < self.cols {
            self.data[r as usize * self.cols + c as usize]
        } else {
            f64::INFINITY
        }
    }
}

/// What can go wrong when planning.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// A buffer does not have the grid's size.
    #[error("{what} has {got} cells, the grid has {want}")]
    Shape {
        /// Which input.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The grid's cell count.
        want: usize,
    },
    /// No goal cell was given.
    #[error("no goal cell given")]
    NoGoal,
    /// A goal lies outside the grid.
    #[error("goal (row {}, col {}) is outside the {rows} x {cols} grid", goal.0, goal.1)]
    GoalOutside {
        /// The goal.
        goal: (usize, usize),
        /// Grid rows.
        rows: usize,
        /// Grid columns.
        cols: usize,
    },
    /// A goal lies outside the solve window.
    #[error("goal (row {}, col {}) is outside the solve window {window:?}", goal.0, goal.1)]
    GoalOutsideWindow {
        /// The goal.
        goal: (usize, usize),
        /// The window.
        window: Window,
    },
    /// A goal lies on an obstacle.
    #[error("goal (row {}, col {}) is on an obstacle", goal.0, goal.1)]
    GoalBlocked {
        /// The goal.
        goal: (usize, usize),
    },
    /// The solve window does not overlap the grid.
    #[error("solve window {0:?} does not overlap the grid")]
    EmptyWindow(Window),
    /// A numeric parameter is out of range.
    #[error("parameter `{name}` = {value} is out of range")]
    BadParameter {
        /// The parameter.
        name: &'static str,
        /// Its value.
        value: f64,
    },
}

/// A hint to bring `v`'s cache line into every level of the cache (x86-64;
/// no effect on other targets, nor for `None`). The solver's and the
/// raycaster's (`sim`) prefetches.
#[inline(always)]
pub fn prefetch<T>(v: Option<&T>) {
    #[cfg(target_arch = "x86_64")]
    if let Some(v) = v {
        safe_arch::prefetch_t0(v);
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = v;
}
