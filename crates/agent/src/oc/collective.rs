//! Data-parallel training over several processes, in the DD-PPO pattern:
//! every rank steps its own environments and computes gradients on its
//! own rollouts; the gradients are averaged over the ranks before every
//! Adam step, so the parameters stay the same on every rank.
//!
//! This module holds what the trainer asks of the processes it runs on
//! ([`Collective`]) and the operations built on it; the transport (MPI,
//! in the runner's `mpi` feature) lives outside `agent`.

use std::sync::{Arc, Barrier, Mutex};

use nn::{Grads, Kind, ParamId, ParamStore, Tensor};

use crate::oc::error::TrainError;

/// The processes of one training run and the exchanges between them.
/// Every rank calls each method at the same point of the run, with data
/// of the same length where a length is asked for.
pub trait Collective {
    /// This process's index, `0..size()`.
    fn rank(&self) -> usize;
    /// The number of processes.
    fn size(&self) -> usize;
    /// Replaces `data` on every rank by its element-wise sum over the
    /// ranks; every rank ends with the same bits.
    fn sum(&self, data: &mut [f32]);
    /// Replaces `data` on every rank by rank 0's.
    fn broadcast(&self, data: &mut [f32]);
    /// Every rank's bytes, in rank order, on every rank.
    fn all_gather(&self, bytes: &[u8]) -> Vec<Vec<u8>>;
}

/// One process alone: every exchange is the identity.
#[derive(Clone, Copy, Debug, Default)]
pub struct Single;

impl Collective for Single {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn sum(&self, _data: &mut [f32]) {}
    fn broadcast(&self, _data: &mut [f32]) {}
    fn all_gather(&self, bytes: &[u8]) -> Vec<Vec<u8>> {
        vec![bytes.to_vec()]
    }
}

/// Ranks as threads of one process, exchanging through shared memory:
/// data-parallel training on one machine without MPI, and the tests'
/// stand-in for it. Sums add in rank order.
#[derive(Debug)]
pub struct ThreadRanks {
    rank: usize,
    size: usize,
    slots: Arc<Mutex<Vec<Vec<u8>>>>,
    barrier: Arc<Barrier>,
}

impl ThreadRanks {
    /// The `size` ranks of one group, each to move to its own thread.
    pub fn group(size: usize) -> Vec<ThreadRanks> {
        let slots = Arc::new(Mutex::new(vec![Vec::new(); size]));
        let barrier = Arc::new(Barrier::new(size));
        (0..size)
            .map(|rank| ThreadRanks {
                rank,
                size,
                slots: slots.clone(),
                barrier: barrier.clone(),
            })
            .collect()
    }

    /// Every rank's `mine`, once all have given theirs.
    fn exchange(&self, mine: Vec<u8>) -> Vec<Vec<u8>> {
        // A rank that panicked while holding the lock poisons it; the
        // data is still whole (only whole vectors are stored).
        let lock = || self.slots.lock().unwrap_or_else(|e| e.into_inner());
        lock()[self.rank] = mine;
        self.barrier.wait();
        let all = lock().clone();
        self.barrier.wait();
        all
    }
}

fn to_bytes(d: &[f32]) -> Vec<u8> {
    d.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn to_f32(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

impl Collective for ThreadRanks {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.size
    }
    fn sum(&self, data: &mut [f32]) {
        let all = self.exchange(to_bytes(data));
        data.fill(0.0);
        for b in all {
            for (d, v) in data.iter_mut().zip(to_f32(&b)) {
                *d += v;
            }
        }
    }
    fn broadcast(&self, data: &mut [f32]) {
        let all = self.exchange(to_bytes(data));
        data.copy_from_slice(&to_f32(&all[0]));
    }
    fn all_gather(&self, bytes: &[u8]) -> Vec<Vec<u8>> {
        self.exchange(bytes.to_vec())
    }
}

/// Replaces every gradient in `grads`, and the figures in `extra`, by
/// their mean over the ranks. With equal mini-batches on every rank and a
/// loss that averages over its samples, that is the gradient of the loss
/// over the union of the ranks' mini-batches. Returns the number of
/// floats exchanged (0 on one process).
///
/// # Errors
/// The ranks hold gradients of different parameters (another network or
/// configuration on some rank).
pub fn mean_gradients(
    c: &dyn Collective,
    grads: &mut Grads,
    extra: &mut [f32],
) -> Result<usize, TrainError> {
    if c.size() == 1 {
        return Ok(0);
    }
    let layout: Vec<u8> = grads
        .iter_mut()
        .flat_map(|t| (t.numel() as u64).to_le_bytes())
        .collect();
    let layouts = c.all_gather(&layout);
    if let Some(r) = layouts.iter().position(|l| *l != layout) {
        return Err(TrainError::Mismatch(format!(
            "rank {r} computed gradients of other parameters than rank {}: \
             every rank must run the same method and configuration",
            c.rank()
        )));
    }
    let floats: usize = grads.iter_mut().map(|t| t.numel()).sum();
    let mut flat: Vec<f32> = Vec::with_capacity(floats + extra.len());
    for t in grads.iter_mut() {
        flat.extend_from_slice(t.data());
    }
    flat.extend_from_slice(extra);
    c.sum(&mut flat);
    let inv = 1.0 / c.size() as f32;
    let mut rest = flat.as_slice();
    for t in grads.iter_mut() {
        let (head, tail) = rest.split_at(t.numel());
        for (d, &s) in t.data_mut().iter_mut().zip(head) {
            *d = s * inv;
        }
        rest = tail;
    }
    for (d, &s) in extra.iter_mut().zip(rest) {
        *d = s * inv;
    }
    Ok(flat.len())
}

/// [`crate::oc::normalise_advantages`] over all ranks' rollouts: the
/// mean and deviation are those of every rank's advantages together, as
/// one process over all the ranks' environments would take them.
pub fn normalise_advantages_over(c: &dyn Collective, advs: &mut [Vec<f32>], min_sd: f32) -> f32 {
    if c.size() == 1 {
        return crate::oc::normalise_advantages(advs, min_sd);
    }
    let mut first = [
        advs.iter().map(Vec::len).sum::<usize>() as f32,
        advs.iter().flatten().sum::<f32>(),
    ];
    c.sum(&mut first);
    let n = first[0].max(1.0);
    let mean = first[1] / n;
    let mut sq = [advs
        .iter()
        .flatten()
        .map(|a| (a - mean) * (a - mean))
        .sum::<f32>()];
    c.sum(&mut sq);
    let raw = (sq[0] / n).sqrt();
    let sd = raw.max(min_sd).max(1e-8);
    for a in advs.iter_mut().flatten() {
        *a = (*a - mean) / sd;
    }
    raw
}

/// Sets every entry of `store` (parameters and buffers) to rank 0's, so
/// that all ranks start from the same bits.
pub fn broadcast_store(c: &dyn Collective, store: &mut ParamStore) {
    if c.size() == 1 {
        return;
    }
    let ids: Vec<ParamId> = store
        .ids()
        .filter(|&id| store.kind(id) != Kind::Counter)
        .collect();
    let mut flat: Vec<f32> = Vec::new();
    for &id in &ids {
        flat.extend_from_slice(store.get(id).data());
    }
    c.broadcast(&mut flat);
    let mut rest = flat.as_slice();
    for id in ids {
        let t = store.get_mut(id);
        let (head, tail) = rest.split_at(t.numel());
        t.data_mut().copy_from_slice(head);
        rest = tail;
    }
}

/// Pools batch-norm statistics computed on each rank's own states into
/// the statistics of all ranks' states: the mean of the means, and the
/// mean of `var + mean^2` less the pooled mean squared for the variance
/// (exact for equal counts per rank, up to the `n / (n - 1)` of the
/// unbiased estimate). `updates` are a training-mode graph's
/// running-statistic updates, `running_mean` / `running_var` pairs by
/// name; other entries are averaged.
pub fn pool_norm_stats(c: &dyn Collective, store: &ParamStore, updates: &mut [(ParamId, Tensor)]) {
    if c.size() == 1 {
        return;
    }
    let is_mean = |id: ParamId| store.name(id).ends_with("running_mean");
    let is_var = |id: ParamId| store.name(id).ends_with("running_var");
    // Each variance becomes var + mean^2 of its layer (the mean is the
    // entry before it), so that one sum pools both moments.
    let mut flat: Vec<f32> = Vec::new();
    for k in 0..updates.len() {
        let (id, t) = &updates[k];
        let paired = k > 0 && is_var(*id) && is_mean(updates[k - 1].0);
        if paired {
            let m = updates[k - 1].1.data();
            flat.extend(t.data().iter().zip(m).map(|(v, m)| v + m * m));
        } else {
            flat.extend_from_slice(t.data());
        }
    }
    c.sum(&mut flat);
    let inv = 1.0 / c.size() as f32;
    let mut rest = flat.as_slice();
    for k in 0..updates.len() {
        let n = updates[k].1.numel();
        let (head, tail) = rest.split_at(n);
        rest = tail;
        let paired = k > 0 && is_var(updates[k].0) && is_mean(updates[k - 1].0);
        if paired {
            let (before, now) = updates.split_at_mut(k);
            let m = before[k - 1].1.data();
            for ((d, &s), &m) in now[0].1.data_mut().iter_mut().zip(head).zip(m) {
                *d = (s * inv - m * m).max(0.0);
            }
        } else {
            for (d, &s) in updates[k].1.data_mut().iter_mut().zip(head) {
                *d = s * inv;
            }
        }
    }
}

/// FNV-1a (64 bits) of every parameter's and buffer's name and bits, in
/// creation order: equal on two ranks exactly when their networks are.
pub fn store_digest(store: &ParamStore) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |b: &[u8]| {
        for &x in b {
            h = (h ^ u64::from(x)).wrapping_mul(0x100_0000_01b3);
        }
    };
    for id in store.ids() {
        eat(store.name(id).as_bytes());
        for v in store.get(id).data() {
            eat(&v.to_bits().to_le_bytes());
        }
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs `f(rank)` on `size` thread-ranks; their results in rank order.
    fn on_ranks<T: Send + 'static>(
        size: usize,
        f: impl Fn(&ThreadRanks) -> T + Send + Sync + 'static,
    ) -> Vec<T> {
        let f = Arc::new(f);
        let hs: Vec<_> = ThreadRanks::group(size)
            .into_iter()
            .map(|c| {
                let f = f.clone();
                std::thread::spawn(move || f(&c))
            })
            .collect();
        hs.into_iter().map(|h| h.join().expect("rank")).collect()
    }

    fn store_with_bn(mean: &[f32], var: &[f32]) -> (ParamStore, Vec<(ParamId, Tensor)>) {
        let mut s = ParamStore::new();
        let w = s
            .add("bn.weight", Kind::Param, Tensor::zeros(&[2]))
            .expect("add");
        let m = s
            .add("bn.running_mean", Kind::Buffer, Tensor::zeros(&[2]))
            .expect("add");
        let v = s
            .add("bn.running_var", Kind::Buffer, Tensor::zeros(&[2]))
            .expect("add");
        let _ = w;
        let ups = vec![
            (m, Tensor::new(&[2], mean.to_vec()).expect("t")),
            (v, Tensor::new(&[2], var.to_vec()).expect("t")),
        ];
        (s, ups)
    }

    #[test]
    fn pooled_statistics_are_those_of_the_union_of_the_ranks_samples() {
        // Rank r holds samples x of one channel; its (biased) mean and
        // variance go in, the pooled pair must be the union's.
        let samples = [vec![1.0f32, 2.0, 4.0, 9.0], vec![-3.0f32, 0.5, 7.0, 2.5]];
        let moments = |x: &[f32]| {
            let n = x.len() as f32;
            let m = x.iter().sum::<f32>() / n;
            (m, x.iter().map(|v| (v - m) * (v - m)).sum::<f32>() / n)
        };
        let union: Vec<f32> = samples.concat();
        let (um, uv) = moments(&union);
        let per: Vec<(f32, f32)> = samples.iter().map(|x| moments(x)).collect();
        let got = on_ranks(2, move |c| {
            let (m, v) = per[c.rank()];
            let (s, mut ups) = store_with_bn(&[m, 0.0], &[v, 1.0]);
            pool_norm_stats(c, &s, &mut ups);
            (ups[0].1.data().to_vec(), ups[1].1.data().to_vec())
        });
        for (m, v) in &got {
            assert!((m[0] - um).abs() < 1e-5, "{} vs {um}", m[0]);
            assert!((v[0] - uv).abs() < 1e-4, "{} vs {uv}", v[0]);
            // A channel whose ranks agree keeps its statistics.
            assert_eq!((m[1], v[1]), (0.0, 1.0));
        }
        assert_eq!(got[0], got[1]);
    }

    #[test]
    fn gradients_of_other_parameters_on_one_rank_are_refused() {
        let got = on_ranks(2, |c| {
            let mut s = ParamStore::new();
            let n = 2 + c.rank();
            let id = s.add("w", Kind::Param, Tensor::zeros(&[n])).expect("add");
            let mut g = nn::Graph::new(&s, nn::Workspace::new());
            let w = g.param(id);
            let l = g.sum(w);
            let mut grads = Grads::new();
            g.backward(l, &mut grads).expect("backward");
            mean_gradients(c, &mut grads, &mut []).map_err(|e| e.to_string())
        });
        for r in got {
            let e = r.expect_err("layouts differ");
            assert!(e.contains("same method and configuration"), "{e}");
        }
    }

    #[test]
    fn one_process_changes_nothing_and_a_broadcast_gives_rank_zeros_store() {
        let mut s = ParamStore::new();
        s.add(
            "w",
            Kind::Param,
            Tensor::new(&[2], vec![1.0, 2.0]).expect("t"),
        )
        .expect("add");
        let before = store_digest(&s);
        broadcast_store(&Single, &mut s);
        assert_eq!(store_digest(&s), before);
        let digests = on_ranks(3, |c| {
            let mut s = ParamStore::new();
            let v = c.rank() as f32;
            s.add("w", Kind::Param, Tensor::new(&[2], vec![v, -v]).expect("t"))
                .expect("add");
            broadcast_store(c, &mut s);
            (store_digest(&s), s.by_name("w").expect("w").data().to_vec())
        });
        for (d, v) in &digests {
            assert_eq!(*d, digests[0].0);
            assert_eq!(v, &vec![0.0, -0.0]);
        }
    }
}
