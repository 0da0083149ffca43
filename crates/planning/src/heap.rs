//! An indexed binary min-heap over grid cells, with decrease/increase-key.
//!
//! `pos[cell]` holds the cell's slot in the heap while it is queued. All buffers
//! are kept between solves: once they have grown to the grid size, pushing and
//! popping allocate nothing.

const NONE: u32 = u32::MAX;

#[derive(Default, Debug)]
pub(crate) struct CellHeap {
    keys: Vec<f64>,
    cells: Vec<u32>,
    pos: Vec<u32>,
}

impl CellHeap {
    /// Empties the heap and makes room for `n` cells.
    pub(crate) fn reset(&mut self, n: usize) {
        self.keys.clear();
        self.cells.clear();
        self.pos.clear();
        self.pos.resize(n, NONE);
    }

    #[inline]
    pub(crate) fn peek_key(&self) -> Option<f64> {
        self.keys.first().copied()
    }

    #[inline]
    pub(crate) fn push(&mut self, cell: u32, key: f64) {
        let slot = self.keys.len();
        self.keys.push(key);
        self.cells.push(cell);
        self.pos[cell as usize] = slot as u32;
        self.sift_up(slot);
    }

    /// Changes the key of a queued cell.
    #[inline]
    pub(crate) fn set(&mut self, cell: u32, key: f64) {
        let slot = self.pos[cell as usize] as usize;
        debug_assert!(slot != NONE as usize);
        let old = self.keys[slot];
        self.keys[slot] = key;
        if key < old {
            self.sift_up(slot);
        } else {
            self.sift_down(slot);
        }
    }

    #[inline]
    pub(crate) fn pop(&mut self) -> Option<(u32, f64)> {
        let n = self.keys.len();
        if n == 0 {
            return None;
        }
        let (cell, key) = (self.cells[0], self.keys[0]);
        self.pos[cell as usize] = NONE;
        let last = n - 1;
        if last > 0 {
            self.keys[0] = self.keys[last];
            self.cells[0] = self.cells[last];
            self.pos[self.cells[0] as usize] = 0;
        }
        self.keys.pop();
        self.cells.pop();
        if last > 1 {
            self.sift_down(0);
        }
        Some((cell, key))
    }

    #[inline]
    fn sift_up(&mut self, mut slot: usize) {
        let key = self.keys[slot];
        let cell = self.cells[slot];
        while slot > 0 {
            let parent = (slot - 1) / 2;
            if self.keys[parent] <= key {
                break;
            }
            self.keys[slot] = self.keys[parent];
            self.cells[slot] = self.cells[parent];
            self.pos[self.cells[slot] as usize] = slot as u32;
            slot = parent;
        }
        self.keys[slot] = key;
        self.cells[slot] = cell;
        self.pos[cell as usize] = slot as u32;
    }

    #[inline]
    fn sift_down(&mut self, mut slot: usize) {
        let n = self.keys.len();
        let key = self.keys[slot];
        let cell = self.cells[slot];
        loop {
            let l = 2 * slot + 1;
            if l >= n {
                break;
            }
            let r = l + 1;
            let child = if r < n && self.keys[r] < self.keys[l] { r } else { l };
            if self.keys[child] >= key {
                break;
            }
            self.keys[slot] = self.keys[child];
            self.cells[slot] = self.cells[child];
            self.pos[self.cells[slot] as usize] = slot as u32;
            slot = child;
        }
        self.keys[slot] = key;
        self.cells[slot] = cell;
        self.pos[cell as usize] = slot as u32;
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
                    h.set(cell, key);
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
                last = key;
                seen += 1;
            }
            prop_assert_eq!(seen, reference.len());
        }
    }
}
