//! Optimisers with PyTorch's semantics, and gradient-norm clipping.

use crate::{Grads, Kind, ParamStore, Tensor};

/// Stochastic gradient descent settings (`torch.optim.SGD`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SgdConfig {
    /// Learning rate.
    pub lr: f32,
    /// Momentum factor (0 = plain SGD).
    pub momentum: f32,
    /// L2 penalty added to the gradient.
    pub weight_decay: f32,
}

impl Default for SgdConfig {
    fn default() -> Self {
        SgdConfig {
            lr: 0.01,
            momentum: 0.0,
            weight_decay: 0.0,
        }
    }
}

/// SGD with optional momentum (PyTorch: `v = mu v + g; p -= lr v`, the
/// first step taking `v = g`).
#[derive(Clone, Debug, Default)]
pub struct Sgd {
    /// Settings.
    pub config: SgdConfig,
    velocity: Vec<Option<Tensor>>,
}

impl Sgd {
    /// A new optimiser.
    pub fn new(config: SgdConfig) -> Sgd {
        Sgd {
            config,
            velocity: Vec::new(),
        }
    }

    /// One step over every trainable entry that has a gradient.
    pub fn step(&mut self, store: &mut ParamStore, grads: &Grads) {
        let c = self.config;
        let ids: Vec<_> = store
            .ids()
            .filter(|&id| store.kind(id) == Kind::Param)
            .collect();
        if self.velocity.len() < store.len() {
            self.velocity.resize(store.len(), None);
        }
        for id in ids {
            let Some(g) = grads.get(id) else { continue };
            let p = store.get_mut(id);
            let first = self.velocity[id.index()].is_none();
            let v = self.velocity[id.index()].get_or_insert_with(|| Tensor::zeros(g.shape()));
            for ((pv, &gv), vv) in p.data_mut().iter_mut().zip(g.data()).zip(v.data_mut()) {
                let d = gv + c.weight_decay * *pv;
                let step = if c.momentum == 0.0 {
                    d
                } else {
                    *vv = if first { d } else { c.momentum * *vv + d };
                    *vv
                };
                *pv -= c.lr * step;
            }
        }
    }
}

/// Adam settings (`torch.optim.Adam` defaults but the learning rate).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f32,
    /// First-moment decay.
    pub beta1: f32,
    /// Second-moment decay.
    pub beta2: f32,
    /// Added to the root of the second moment.
    pub eps: f32,
    /// L2 penalty added to the gradient (not AdamW's decoupled decay).
    pub weight_decay: f32,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

/// Adam with bias correction, as PyTorch computes it.
#[derive(Clone, Debug, Default)]
pub struct Adam {
    /// Settings.
    pub config: AdamConfig,
    /// Steps taken.
    pub t: u64,
    m: Vec<Option<Tensor>>,
    v: Vec<Option<Tensor>>,
}

impl Adam {
    /// A new optimiser.
    pub fn new(config: AdamConfig) -> Adam {
        Adam {
            config,
            ..Default::default()
        }
    }

    /// One step over every trainable entry that has a gradient.
    pub fn step(&mut self, store: &mut ParamStore, grads: &Grads) {
        let c = self.config;
        self.t += 1;
        let t = self.t as i32;
        let bc1 = 1.0 - f64::from(c.beta1).powi(t);
        let bc2 = 1.0 - f64::from(c.beta2).powi(t);
        let step_size = (f64::from(c.lr) / bc1) as f32;
        let bc2_sqrt = bc2.sqrt() as f32;
        if self.m.len() < store.len() {
            self.m.resize(store.len(), None);
            self.v.resize(store.len(), None);
        }
        let ids: Vec<_> = store
            .ids()
            .filter(|&id| store.kind(id) == Kind::Param)
            .collect();
        for id in ids {
            let Some(g) = grads.get(id) else { continue };
            let p = store.get_mut(id);
            let m = self.m[id.index()].get_or_insert_with(|| Tensor::zeros(g.shape()));
            let v = self.v[id.index()].get_or_insert_with(|| Tensor::zeros(g.shape()));
            let k = AdamStep {
                beta1: c.beta1,
                beta2: c.beta2,
                eps: c.eps,
                weight_decay: c.weight_decay,
                step_size,
                bc2_sqrt,
            };
            over_chunks4(
                p.data_mut(),
                g.data(),
                m.data_mut(),
                v.data_mut(),
                |p, g, m, v| {
                    k.apply(p, g, m, v);
                },
            );
        }
    }

    /// The moment estimates by entry index (for checkpoints).
    pub fn moments(&self) -> impl Iterator<Item = (usize, &Tensor, &Tensor)> {
        self.m
            .iter()
            .zip(&self.v)
            .enumerate()
            .filter_map(|(i, (m, v))| Some((i, m.as_ref()?, v.as_ref()?)))
    }

    /// Restores the moments of entry `index` (for checkpoints).
    pub fn set_moments(&mut self, index: usize, m: Tensor, v: Tensor) {
        if self.m.len() <= index {
            self.m.resize(index + 1, None);
            self.v.resize(index + 1, None);
        }
        self.m[index] = Some(m);
        self.v[index] = Some(v);
    }
}

/// Scales all gradients so that their joint L2 norm is at most `max_norm`
/// (`torch.nn.utils.clip_grad_norm_`: factor `max_norm / (norm + 1e-6)`
/// when below 1). Returns the norm before clipping.
pub fn clip_grad_norm(grads: &mut Grads, max_norm: f32) -> f32 {
    let sq: f64 = grads
        .iter_mut()
        .map(|t| {
            t.data()
                .iter()
                .map(|&v| f64::from(v) * f64::from(v))
                .sum::<f64>()
        })
        .sum();
    let norm = sq.sqrt() as f32;
    let k = max_norm / (norm + 1e-6);
    if k < 1.0 {
        for t in grads.iter_mut() {
            t.data_mut().iter_mut().for_each(|v| *v *= k);
        }
    }
    norm
}

/// The constants of one Adam step.
#[derive(Clone, Copy)]
struct AdamStep {
    beta1: f32,
    beta2: f32,
    eps: f32,
    weight_decay: f32,
    step_size: f32,
    bc2_sqrt: f32,
}

impl AdamStep {
    /// The update of one run of entries, compiled for the widest vector
    /// unit found at run time (the same operations lane by lane: no fused
    /// multiply-add, so every value is the scalar loop's).
    fn apply(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        let k = *self;
        pulp::Arch::new().dispatch(
            #[inline(always)]
            || {
                for (((pv, &gv), mv), vv) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut())
                {
                    let gv = gv + k.weight_decay * *pv;
                    *mv = k.beta1 * *mv + (1.0 - k.beta1) * gv;
                    *vv = k.beta2 * *vv + (1.0 - k.beta2) * gv * gv;
                    let denom = vv.sqrt() / k.bc2_sqrt + k.eps;
                    *pv -= k.step_size * *mv / denom;
                }
            },
        );
    }
}

/// Entries per parallel task of an optimiser step (256 KiB per array).
const STEP_CHUNK: usize = 1 << 16;

/// `f` over matching runs of four equally long arrays: in parallel runs of
/// [`STEP_CHUNK`] when threads allow and the arrays are long, else at once.
/// Entries are independent, so the split changes no value.
fn over_chunks4(
    a: &mut [f32],
    b: &[f32],
    c: &mut [f32],
    d: &mut [f32],
    f: impl Fn(&mut [f32], &[f32], &mut [f32], &mut [f32]) + Sync + Send,
) {
    use rayon::prelude::*;
    if crate::threads() == 1 || a.len() <= STEP_CHUNK {
        f(a, b, c, d);
        return;
    }
    a.par_chunks_mut(STEP_CHUNK)
        .zip(b.par_chunks(STEP_CHUNK))
        .zip(c.par_chunks_mut(STEP_CHUNK))
        .zip(d.par_chunks_mut(STEP_CHUNK))
        .for_each(|(((a, b), c), d)| f(a, b, c, d));
}
