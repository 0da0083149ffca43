//! An indexed 4-ary min-heap over grid cells, with decrease/increase-key.
//!
//! Keys are non-negative `f64`s compared through their bit patterns (for
//! non-negative floats the IEEE order and the unsigned integer order agree),
//! stored beside the cell in one array so that a sift touches one cache line
//! per level. `pos[cell]` holds the cell's slot while it is queued, and the
//! cell's state otherwise ([`FAR`], [`FROZEN`], [`MASKED`]): the solver reads
//! one word per neighbour to learn both whether it is queued and where.
//! Buffers are kept between solves: once grown, pushing and popping allocate
//! nothing.
//!
//! (Measured on the 512 x 512 house grid, order 2: a lazy-deletion heap
//! without the position table took 25 ms against 15 ms per solve. Slower
//! than this layout and dropped: Floyd's bottom-up pop, keys and cells in
//! separate arrays, each node's children on one aligned 64-byte line, a
//! bucket queue of equal-width buckets (twice: unordered lists, and
//! circular lists with a sentinel per bucket, 1.2x), a radix heap over the
//! keys' bits (1.7x the time: nearly one redistribution a pop), a pop's
//! sift through a fixed count of levels with selects over sentinel-padded
//! levels, an 8-ary heap, and a heap of the keys below a split over an
//! unordered list of the rest, refilled as the split moves (1.06-1.19x);
//! see `docs/benchmarks.md`.)

/// Not yet reached (and not queued).
pub(crate) const FAR: u32 = u32::MAX - 2;
/// Popped: its value is final.
pub(crate) const FROZEN: u32 = u32::MAX - 1;
/// Never queued (an obstacle or the padding).
pub(crate) const MASKED: u32 = u32::MAX;
const ARITY: usize = 4;

#[derive(Clone, Copy, Debug)]
struct Entry {
    key: u64,
    cell: u32,
}

#[derive(Default, Debug)]
pub(crate) struct CellHeap {
    entries: Vec<Entry>,
    pos: Vec<u32>,
}

#[inline]
fn bits(key: f64) -> u64 {
    debug_assert!(key >= 0.0, "heap keys are non-negative, got {key}");
    key.to_bits()
}

impl CellHeap {
    /// Empties the heap and makes room for `n` cells, all [`MASKED`].
    pub(crate) fn reset(&mut self, n: usize) {
        self.entries.clear();
        self.pos.clear();
        self.pos.resize(n, MASKED);
    }

    /// The cell's slot if it is queued (a value below [`FAR`]), else its state.
    #[inline(always)]
    pub(crate) fn state(&self, cell: usize) -> u32 {
        self.pos[cell]
    }

    /// [`CellHeap::state`] without the bounds check.
    ///
    /// # Safety
    /// `cell < self.cells()`.
    #[inline(always)]
    #[allow(unsafe_code)]
    pub(crate) unsafe fn state_unchecked(&self, cell: usize) -> u32 {
        debug_assert!(cell < self.pos.len());
        // SAFETY: as the caller promises.
        unsafe { *self.pos.get_unchecked(cell) }
    }

    /// How many cells the heap was reset for.
    #[inline(always)]
    pub(crate) fn cells(&self) -> usize {
        self.pos.len()
    }

    /// Sets the state of a cell that is not queued.
    #[inline(always)]
    pub(crate) fn mark(&mut self, cell: usize, state: u32) {
        debug_assert!(state >= FAR && self.pos[cell] >= FAR);
        self.pos[cell] = state;
    }

    /// Marks the cells from `start` on [`FAR`] where `free` holds and
    /// [`MASKED`] elsewhere (none of them may be queued).
    #[inline(always)]
    pub(crate) fn mark_row(&mut self, start: usize, free: &[bool]) {
        for (p, &f) in self.pos[start..start + free.len()].iter_mut().zip(free) {
            debug_assert!(*p >= FAR);
            *p = if f { FAR } else { MASKED };
        }
    }

    /// The cell with the smallest key.
    #[inline(always)]
    pub(crate) fn peek_cell(&self) -> Option<usize> {
        self.entries.first().map(|e| e.cell as usize)
    }

    /// Asks the cache for `cell`'s entry in the position table.
    ///
    /// # Safety
    /// `cell < self.cells()`.
    #[inline(always)]
    #[allow(unsafe_code)]
    pub(crate) unsafe fn prefetch_state(&self, cell: usize) {
        debug_assert!(cell < self.pos.len());
        // SAFETY: as the caller promises.
        crate::prefetch(Some(unsafe { self.pos.get_unchecked(cell) }));
    }

    #[inline(always)]
    pub(crate) fn peek_key(&self) -> Option<f64> {
        self.entries.first().map(|e| f64::from_bits(e.key))
    }

    /// Queues `cell`, which must not be queued, with key `key`.
    ///
    /// # Panics
    /// If `cell` is not below [`CellHeap::cells`].
    #[inline(always)]
    #[allow(unsafe_code)]
    pub(crate) fn push(&mut self, cell: u32, key: f64) {
        // The one check of an entry's cell: every cell queued is below
        // `pos.len()`, which the unchecked writes of slots rely on.
        assert!(
            (cell as usize) < self.pos.len(),
            "cell {cell} outside the heap"
        );
        let slot = self.entries.len();
        let e = Entry {
            key: bits(key),
            cell,
        };
        self.entries.push(e);
        // SAFETY: `slot` is the last entry, and `e.cell` was checked above.
        unsafe { self.sift_up(slot, e) };
    }

    /// Changes the key of the cell queued at `slot` (its [`CellHeap::state`]).
    ///
    /// # Panics
    /// If no cell is queued at `slot`.
    #[inline(always)]
    #[allow(unsafe_code)]
    pub(crate) fn set(&mut self, slot: u32, cell: u32, key: f64) {
        let slot = slot as usize;
        let old = self.entries[slot];
        debug_assert!(old.cell == cell);
        let new = Entry {
            key: bits(key),
            cell: old.cell,
        };
        if new.key < old.key {
            // SAFETY: `slot` was checked above, and the cell is the queued
            // one's.
            unsafe { self.sift_up(slot, new) };
        } else if new.key > old.key {
            self.sift_down_cold(slot, new);
        }
    }

    /// Removes the smallest key; its cell becomes [`FROZEN`].
    #[inline(always)]
    #[allow(unsafe_code)]
    pub(crate) fn pop(&mut self) -> Option<(u32, f64)> {
        let top = *self.entries.first()?;
        // SAFETY: a queued cell is below `pos.len()` (`push`).
        unsafe { self.set_slot(top.cell, FROZEN) };
        let last = self.entries.pop().expect("non-empty");
        let n = self.entries.len();
        if n > 0 {
            self.sift_down(0, last);
        }
        Some((top.cell, f64::from_bits(top.key)))
    }

    /// `self.entries[slot]` without the bounds check.
    ///
    /// # Safety
    /// `slot < self.entries.len()`.
    #[inline(always)]
    #[allow(unsafe_code)]
    unsafe fn entry(&self, slot: usize) -> Entry {
        debug_assert!(slot < self.entries.len());
        // SAFETY: as the caller promises.
        unsafe { *self.entries.get_unchecked(slot) }
    }

    /// Puts `e` at `slot` and records the slot as its cell's state, without
    /// bounds checks.
    ///
    /// # Safety
    /// `slot < self.entries.len()` and `e.cell < self.pos.len()`.
    #[inline(always)]
    #[allow(unsafe_code)]
    unsafe fn place(&mut self, slot: usize, e: Entry) {
        debug_assert!(slot < self.entries.len());
        // SAFETY: as the caller promises.
        unsafe {
            *self.entries.get_unchecked_mut(slot) = e;
            self.set_slot(e.cell, slot as u32);
        }
    }

    /// `self.pos[cell] = state` without the bounds check.
    ///
    /// # Safety
    /// `cell < self.pos.len()`.
    #[inline(always)]
    #[allow(unsafe_code)]
    unsafe fn set_slot(&mut self, cell: u32, state: u32) {
        debug_assert!((cell as usize) < self.pos.len());
        // SAFETY: as the caller promises.
        unsafe { *self.pos.get_unchecked_mut(cell as usize) = state };
    }

    /// # Safety
    /// `slot < self.entries.len()` and `e.cell < self.pos.len()`.
    #[inline(always)]
    #[allow(unsafe_code)]
    unsafe fn sift_up(&mut self, mut slot: usize, e: Entry) {
        while slot > 0 {
            let parent = (slot - 1) / ARITY;
            // SAFETY: `parent < slot`, and a queued cell is below
            // `pos.len()` (`push`); so is `e`'s, as the caller promises.
            unsafe {
                let p = self.entry(parent);
                if p.key <= e.key {
                    break;
                }
                self.place(slot, p);
            }
            slot = parent;
        }
        // SAFETY: as above.
        unsafe { self.place(slot, e) };
    }

    /// Index of the smallest key among the (up to four) children starting
    /// at `first`. Full groups use selects instead of branches: which child
    /// is smallest is data-dependent and would mispredict about half the
    /// time.
    ///
    /// # Safety
    /// `first < n == self.entries.len()`.
    #[inline(always)]
    #[allow(unsafe_code)]
    unsafe fn min_child(&self, first: usize, n: usize) -> (usize, u64) {
        debug_assert!(first < n && n == self.entries.len());
        // SAFETY (both arms): every slot read is below `n`, the length.
        if first + ARITY <= n {
            let (k0, k1, k2, k3) = unsafe {
                (
                    self.entry(first).key,
                    self.entry(first + 1).key,
                    self.entry(first + 2).key,
                    self.entry(first + 3).key,
                )
            };
            let (m01, i01) = if k1 < k0 { (k1, 1) } else { (k0, 0) };
            let (m23, i23) = if k3 < k2 { (k3, 3) } else { (k2, 2) };
            let (m, i) = if m23 < m01 { (m23, i23) } else { (m01, i01) };
            (first + i, m)
        } else {
            let mut child = first;
            let mut ck = unsafe { self.entry(first).key };
            for i in first + 1..n {
                let k = unsafe { self.entry(i).key };
                if k < ck {
                    ck = k;
                    child = i;
                }
            }
            (child, ck)
        }
    }

    /// [`CellHeap::sift_down`] out of line, for the rare key increase.
    #[cold]
    #[inline(never)]
    fn sift_down_cold(&mut self, slot: usize, e: Entry) {
        self.sift_down(slot, e);
    }

    /// One level of a sift down: moves the smallest child of `slot` up
    /// into it if that is smaller than `e`, and returns the child's slot.
    ///
    /// # Safety
    /// `slot < n == self.entries.len()`.
    #[inline(always)]
    #[allow(unsafe_code)]
    unsafe fn sift_step(&mut self, slot: usize, e: Entry, n: usize) -> Option<usize> {
        let first = ARITY * slot + 1;
        if first >= n {
            return None;
        }
        // SAFETY: `first < n == self.entries.len()`, as the caller promises.
        let (child, ck) = unsafe { self.min_child(first, n) };
        if ck >= e.key {
            return None;
        }
        // SAFETY: `slot < child < n`, the length (`min_child`), and a
        // queued cell is below `pos.len()` (`push`).
        unsafe {
            let c = self.entry(child);
            self.place(slot, c);
        }
        Some(child)
    }

    /// Sifts `e` down from `slot`, for `slot < self.entries.len()` and `e`
    /// a queued cell's entry.
    #[inline(always)]
    #[allow(unsafe_code)]
    fn sift_down(&mut self, mut slot: usize, e: Entry) {
        let n = self.entries.len();
        assert!(slot < n && (e.cell as usize) < self.pos.len());
        // The first four levels written out (a 512 x 512 solve's heap is
        // rarely deeper): each level's exit is a branch of its own, which
        // predicts better than one loop's exit.
        'levels: {
            // SAFETY (every level): `slot` is the start or a child that
            // `sift_step` returned, below `n`, the length.
            macro_rules! level {
                () => {
                    match unsafe { self.sift_step(slot, e, n) } {
                        Some(child) => slot = child,
                        None => break 'levels,
                    }
                };
            }
            level!();
            level!();
            level!();
            level!();
            while let Some(child) = unsafe { self.sift_step(slot, e, n) } {
                slot = child;
            }
        }
        // SAFETY: `slot` is `slot` or a child returned by `sift_step`, all
        // below `n`; `e.cell` was checked above.
        unsafe { self.place(slot, e) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn pops_in_key_order(ops in proptest::collection::vec((0u32..64, 0.0f64..100.0), 1..200)) {
            let mut h = CellHeap::default();
            h.reset(64);
            let mut reference = std::collections::BTreeMap::new();
            for (cell, key) in ops {
                if reference.contains_key(&cell) {
                    h.set(h.state(cell as usize), cell, key);
                } else {
                    h.push(cell, key);
                }
                reference.insert(cell, key);
            }
            let mut last = f64::NEG_INFINITY;
            let mut seen = 0;
            while let Some((cell, key)) = h.pop() {
                prop_assert!(key >= last);
                prop_assert_eq!(reference[&cell], key);
                prop_assert_eq!(h.state(cell as usize), FROZEN);
                last = key;
                seen += 1;
            }
            prop_assert_eq!(seen, reference.len());
        }
    }

    proptest! {
        // Each case checks the whole heap after each of up to 6 000 steps.
        #![proptest_config(ProptestConfig::with_cases(32))]

        /// Heaps deep enough for every written-out level of the pop's sift
        /// and the loop after them, pushes, key changes up and down, and pops
        /// interleaved: each pop is the smallest key, and every queued
        /// cell's slot holds it, with the heap order, after every step.
        #[test]
        fn deep_heaps_keep_order_and_slots(
            ops in proptest::collection::vec((0u32..3000, 0.0f64..1000.0, 0u8..8), 1..6000),
        ) {
            let mut h = CellHeap::default();
            h.reset(3000);
            for c in 0..3000 {
                h.mark(c, FAR);
            }
            let mut reference = std::collections::BTreeMap::new();
            for (cell, key, op) in ops {
                if op == 0 {
                    if let Some((c, k)) = h.pop() {
                        let min = reference.values().cloned().fold(f64::INFINITY, f64::min);
                        prop_assert_eq!(k, min);
                        prop_assert_eq!(reference.remove(&c), Some(k));
                        prop_assert_eq!(h.state(c as usize), FROZEN);
                    }
                } else {
                    match h.state(cell as usize) {
                        FROZEN => continue,
                        FAR => h.push(cell, key),
                        slot => h.set(slot, cell, key),
                    }
                    reference.insert(cell, key);
                }
                prop_assert_eq!(h.entries.len(), reference.len());
                for (s, e) in h.entries.iter().enumerate() {
                    prop_assert_eq!(h.state(e.cell as usize) as usize, s);
                    prop_assert_eq!(f64::from_bits(e.key), reference[&e.cell]);
                    if s > 0 {
                        prop_assert!(h.entries[(s - 1) / ARITY].key <= e.key);
                    }
                }
            }
        }
    }
}
