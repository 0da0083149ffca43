//! What training and evaluation share: the observation of a state (the
//! pooled map, the camera image, the heading), the network's heads on a
//! batch of states without a tape, and the decisions of Algorithm 1.

use mapping::Pool;
use nn::{Graph, NnError, ParamStore, Rng, Tensor, Var, Workspace};

use crate::env::Env;
use crate::oc::act::{choose_option, sample_squashed, terminates, NAVIGATE};
use crate::oc::error::TrainError;
use crate::oc::loss::squashed_log_prob_of;
use crate::oc::net::{NetConfig, OptionCriticNet, ATOMIC_ACTIONS};

/// What the policy reads from an environment besides the map.
pub trait PolicyEnv: Env + Send {
    /// Writes the current RGB view as `[3, side, side]` floats, ImageNet
    /// normalised; `false` when the environment has no camera.
    fn rgb_chw(&mut self, side: usize, out: &mut [f32]) -> bool;
}

impl PolicyEnv for crate::env::ExploreEnv {
    fn rgb_chw(&mut self, side: usize, out: &mut [f32]) -> bool {
        let f = self.rgb();
        resize_rgb(&f.rgb, f.width, f.height, side, out);
        true
    }
}

impl PolicyEnv for crate::fake::FakeEnv {
    fn rgb_chw(&mut self, _side: usize, _out: &mut [f32]) -> bool {
        false
    }
}

/// Box-averaged (or nearest, when upscaling) resize of packed RGB bytes to
/// `[3, side, side]`, ImageNet normalised.
fn resize_rgb(rgb: &[u8], w: usize, h: usize, side: usize, out: &mut [f32]) {
    const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
    const STD: [f32; 3] = [0.229, 0.224, 0.225];
    let hw = side * side;
    for r in 0..side {
        let (y0, y1) = (
            r * h / side,
            ((r + 1) * h / side).max(r * h / side + 1).min(h),
        );
        for c in 0..side {
            let (x0, x1) = (
                c * w / side,
                ((c + 1) * w / side).max(c * w / side + 1).min(w),
            );
            let mut acc = [0.0f32; 3];
            for y in y0..y1 {
                for x in x0..x1 {
                    for (k, a) in acc.iter_mut().enumerate() {
                        *a += f32::from(rgb[(y * w + x) * 3 + k]);
                    }
                }
            }
            let n = ((y1 - y0) * (x1 - x0)).max(1) as f32;
            for k in 0..3 {
                out[k * hw + r * side + c] = (acc[k] / n / 255.0 - MEAN[k]) / STD[k];
            }
        }
    }
}

/// The network's inputs for one state.
#[derive(Clone)]
pub(crate) struct StateIn {
    /// The map layers max-pooled to `[5, map_input, map_input]`, a bit a
    /// value.
    pub map: PackedMap,
    /// The camera image `[3, rgb_input, rgb_input]` (empty without RGB).
    pub rgb: Vec<f32>,
    /// `cos`, `sin` of the agent's yaw.
    pub heading: [f32; 2],
    /// The share of the episode's step budget left, in [0, 1].
    pub time_left: f32,
}

/// Values that are all 0 or 1 (the max-pooled bit layers), packed 64 to a
/// word: a rollout's states hold their maps at 1/32 of the f32 size, and
/// are expanded only when batched for the network.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct PackedMap {
    bits: Vec<u64>,
    len: usize,
}

impl PackedMap {
    /// `values` packed; `None` when one of them is neither 0 nor 1.
    pub fn pack(values: &[f32]) -> Option<PackedMap> {
        let mut bits = vec![0u64; values.len().div_ceil(64)];
        for (i, &v) in values.iter().enumerate() {
            if v == 1.0 {
                bits[i / 64] |= 1 << (i % 64);
            } else if v != 0.0 {
                return None;
            }
        }
        Some(PackedMap {
            bits,
            len: values.len(),
        })
    }

    /// Appends the values, as 0.0 and 1.0, to `out`.
    pub fn extend_into(&self, out: &mut Vec<f32>) {
        out.extend((0..self.len).map(|i| (self.bits[i / 64] >> (i % 64) & 1) as f32));
    }

    /// Bytes held.
    #[cfg(test)]
    pub fn bytes(&self) -> usize {
        8 * self.bits.len()
    }
}

/// Observes one environment: its map pooled to the network's input and,
/// when the network reads RGB, the camera image.
pub(crate) fn observe_env<E: PolicyEnv>(
    env: &mut E,
    nc: &NetConfig,
) -> Result<StateIn, TrainError> {
    let side = nc.map_input;
    let map = env.map();
    let n = map.config().size;
    if !n.is_multiple_of(side) {
        return Err(TrainError::Mismatch(format!(
            "map size {n} is not a multiple of net.map_input {side}"
        )));
    }
    let mut m = vec![0.0f32; 5 * side * side];
    map.export_channels(n / side, Pool::Max, &mut m)
        .map_err(|e| TrainError::Mismatch(e.to_string()))?;
    let mut rgb = Vec::new();
    if nc.rgb {
        rgb = vec![0.0f32; 3 * nc.rgb_input * nc.rgb_input];
        if !env.rgb_chw(nc.rgb_input, &mut rgb) {
            return Err(TrainError::Mismatch(
                "net.rgb is on but the environment has no camera".into(),
            ));
        }
    }
    let yaw = env.pose().yaw;
    let budget = env.config().max_steps.max(1);
    let time_left = budget.saturating_sub(env.steps()) as f32 / budget as f32;
    Ok(StateIn {
        map: PackedMap::pack(&m).ok_or_else(|| {
            TrainError::Mismatch("a max-pooled map layer holds a value other than 0 or 1".into())
        })?,
        rgb,
        heading: [yaw.cos(), yaw.sin()],
        time_left,
    })
}

/// RGB features of states, computed once per state (no tape).
pub(crate) fn rgb_features_of(
    net: &OptionCriticNet,
    store: &ParamStore,
    ws: &mut Workspace,
    states: &[StateIn],
) -> Result<Vec<Vec<f32>>, TrainError> {
    let nc = net.config;
    if !nc.rgb {
        return Ok(vec![Vec::new(); states.len()]);
    }
    let s = nc.rgb_input;
    let b = states.len();
    let mut x = Vec::with_capacity(b * 3 * s * s);
    for st in states {
        x.extend_from_slice(&st.rgb);
    }
    let mut g = Graph::no_grad(store, std::mem::take(ws));
    let xv = g.input(Tensor::new(&[b, 3, s, s], x)?);
    let f = net.rgb_features(&mut g, xv)?;
    let out = g.value(f).data().chunks(512).map(<[f32]>::to_vec).collect();
    *ws = g.into_workspace();
    Ok(out)
}

/// The heads on a batch of states without a tape.
pub(crate) fn heads_of(
    net: &OptionCriticNet,
    store: &ParamStore,
    ws: &mut Workspace,
    states: &[StateIn],
    feats: &[Vec<f32>],
) -> Result<Vec<HeadVals>, TrainError> {
    let mut g = Graph::no_grad(store, std::mem::take(ws));
    let sr: Vec<&StateIn> = states.iter().collect();
    let fr: Vec<&Vec<f32>> = feats.iter().collect();
    let (maps, rgb) = batch_inputs(&net.config, &sr, &fr)?;
    let mv = g.input(maps);
    let rv = rgb.map(|r| g.input(r));
    let sv = state_input(&net.config, &sr, false)?.map(|s| g.input(s));
    let o = net.forward(&mut g, mv, rv, sv)?;
    let get = |v: Var, k: usize| {
        g.value(v)
            .data()
            .chunks(k)
            .map(<[f32]>::to_vec)
            .collect::<Vec<_>>()
    };
    let (values, betas, nm, ns, lm, ls) = (
        get(o.values, 2),
        get(o.betas, 2),
        get(o.nav_mean, 2),
        get(o.nav_log_std, 2),
        get(o.look_mean, 1),
        get(o.look_log_std, 1),
    );
    let out = (0..states.len())
        .map(|i| HeadVals {
            values: [values[i][0], values[i][1]],
            betas: [betas[i][0], betas[i][1]],
            nav: (nm[i].clone(), ns[i].clone()),
            look: (lm[i].clone(), ls[i].clone()),
        })
        .collect();
    *ws = g.into_workspace();
    Ok(out)
}

/// The atomic network's value and logits on a batch of states, without a
/// tape.
pub(crate) fn atomic_heads_of(
    net: &OptionCriticNet,
    store: &ParamStore,
    ws: &mut Workspace,
    states: &[StateIn],
    feats: &[Vec<f32>],
) -> Result<Vec<(f32, [f32; ATOMIC_ACTIONS])>, TrainError> {
    let mut g = Graph::no_grad(store, std::mem::take(ws));
    let sr: Vec<&StateIn> = states.iter().collect();
    let fr: Vec<&Vec<f32>> = feats.iter().collect();
    let (maps, rgb) = batch_inputs(&net.config, &sr, &fr)?;
    let mv = g.input(maps);
    let rv = rgb.map(|r| g.input(r));
    let hv = state_input(&net.config, &sr, true)?
        .map(|s| g.input(s))
        .ok_or_else(|| TrainError::Mismatch("the atomic network reads no state".into()))?;
    let o = net.forward_atomic(&mut g, mv, rv, hv)?;
    let v = g.value(o.value).data().to_vec();
    let l = g.value(o.logits).data();
    let out = (0..states.len())
        .map(|i| {
            let mut logits = [0.0f32; ATOMIC_ACTIONS];
            logits.copy_from_slice(&l[i * ATOMIC_ACTIONS..(i + 1) * ATOMIC_ACTIONS]);
            (v[i], logits)
        })
        .collect();
    *ws = g.into_workspace();
    Ok(out)
}

/// The agent-state input of states for the option-critic or the `atomic`
/// network ([`NetConfig::state_width`]: the heading, then the time left),
/// `[B, width]`; `None` when the network reads none.
pub(crate) fn state_input(
    nc: &NetConfig,
    states: &[&StateIn],
    atomic: bool,
) -> Result<Option<Tensor>, NnError> {
    let w = nc.state_width(atomic);
    if w == 0 {
        return Ok(None);
    }
    let mut v = Vec::with_capacity(states.len() * w);
    for s in states {
        let all = [s.heading[0], s.heading[1], s.time_left];
        v.extend_from_slice(if w == 2 { &all[..2] } else { &all });
    }
    Tensor::new(&[states.len(), w], v).map(Some)
}

/// One decision of Algorithm 1.
pub(crate) struct Decision {
    /// The option to run.
    pub option: usize,
    /// Whether a new option was chosen (rather than the current kept).
    pub chose: bool,
    /// Pre-squash action, padded to 2.
    pub u: [f32; 2],
    /// Its log-probability.
    pub logp: f32,
    /// The squashed action.
    pub a: Vec<f32>,
}

/// Keeps the current option unless it terminates (Bernoulli(beta) at this
/// state), else chooses one epsilon-greedily; then samples the option's
/// action (its mean when `deterministic`).
pub(crate) fn decide(
    hv: &HeadVals,
    current: Option<usize>,
    allowed: [bool; 2],
    epsilon: f32,
    deterministic: bool,
    rng: &mut Rng,
) -> Decision {
    let keep = current.filter(|&w| !terminates(hv.betas[w], rng));
    let (option, chose) = match keep {
        Some(w) => (w, false),
        None => (choose_option(hv.values, allowed, epsilon, rng), true),
    };
    let (mean, log_std) = if option == NAVIGATE {
        &hv.nav
    } else {
        &hv.look
    };
    let (u, a) = sample_squashed(mean, log_std, deterministic, rng);
    let logp = squashed_log_prob_of(mean, log_std, &u);
    let mut up = [0.0f32; 2];
    up[..u.len()].copy_from_slice(&u);
    Decision {
        option,
        chose,
        u: up,
        logp,
        a,
    }
}

/// Head outputs for one state.
#[derive(Clone, Debug)]
pub(crate) struct HeadVals {
    /// The option values `V(s, w)` (navigate, look around).
    pub values: [f32; 2],
    /// The terminations `beta(s, w)`.
    pub betas: [f32; 2],
    /// Navigation's pre-squash mean and log standard deviation.
    pub nav: (Vec<f32>, Vec<f32>),
    /// Look-around's.
    pub look: (Vec<f32>, Vec<f32>),
}

/// Stacks per-state inputs into the network's batch tensors.
pub(crate) fn batch_inputs(
    nc: &NetConfig,
    states: &[&StateIn],
    feats: &[&Vec<f32>],
) -> Result<(Tensor, Option<Tensor>), NnError> {
    let b = states.len();
    let s = nc.map_input;
    let mut maps = Vec::with_capacity(b * 5 * s * s);
    for st in states {
        st.map.extend_into(&mut maps);
    }
    let maps = Tensor::new(&[b, 5, s, s], maps)?;
    let rgb = if nc.rgb {
        let mut f = Vec::with_capacity(b * 512);
        for x in feats {
            f.extend_from_slice(x);
        }
        Some(Tensor::new(&[b, 512], f)?)
    } else {
        None
    };
    Ok((maps, rgb))
}

/// `n` states with random 128 x 128 maps (30 % of cells set) and, for
/// `rgb` above 0, random `rgb x rgb` images: inputs for tests of the
/// network.
#[cfg(test)]
pub(crate) fn random_states(rng: &mut Rng, n: usize, rgb: usize) -> Vec<StateIn> {
    (0..n)
        .map(|_| StateIn {
            map: PackedMap::pack(
                &(0..5 * 128 * 128)
                    .map(|_| f32::from(u8::from(rng.uniform() < 0.3)))
                    .collect::<Vec<_>>(),
            )
            .unwrap_or_else(|| unreachable!("0 and 1 pack")),
            rgb: (0..3 * rgb * rgb).map(|_| rng.normal()).collect(),
            heading: [1.0, 0.0],
            time_left: 1.0,
        })
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The evaluation path (one state at a time, RGB and heads sharing one
    /// workspace) gives the heads the trainer's batched path gives.
    #[test]
    fn heads_of_one_state_equal_the_batched_heads() {
        let nc = NetConfig {
            map_channels: [8, 8, 16, 16, 16, 16, 16],
            map_hidden: 32,
            rgb_input: 32,
            trunk: 32,
            ..NetConfig::default()
        };
        let mut store = ParamStore::new();
        let mut rng = Rng::new(4);
        let net = OptionCriticNet::new(&mut store, nc, &mut rng).unwrap();
        // Larger heads than the 0.01-scaled initial ones, so differences show.
        for name in ["head.value.weight", "head.beta.weight"] {
            let id = store.id(name).unwrap();
            store
                .get_mut(id)
                .data_mut()
                .iter_mut()
                .for_each(|v| *v *= 100.0);
        }
        let states = random_states(&mut rng, 8, 32);
        let (mut ws_rgb, mut ws) = (Workspace::new(), Workspace::new());
        let f = rgb_features_of(&net, &store, &mut ws_rgb, &states).unwrap();
        let batched = heads_of(&net, &store, &mut ws, &states, &f).unwrap();
        let mut shared = Workspace::new();
        for _ in 0..2 {
            for (i, s) in states.iter().enumerate() {
                let one = [s.clone()];
                let f1 = rgb_features_of(&net, &store, &mut shared, &one).unwrap();
                let h1 = heads_of(&net, &store, &mut shared, &one, &f1).unwrap();
                for (a, b) in f1[0].iter().zip(&f[i]) {
                    assert!(
                        (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                        "rgb {i}: {a} vs {b}"
                    );
                }
                for k in 0..2 {
                    let (a, b) = (h1[0].values[k], batched[i].values[k]);
                    assert!(
                        (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                        "value {i} {k}: {a} vs {b}"
                    );
                    let (a, b) = (h1[0].betas[k], batched[i].betas[k]);
                    assert!((a - b).abs() <= 1e-4, "beta {i} {k}: {a} vs {b}");
                }
            }
        }
    }

    /// Packing keeps every value and its position, refuses anything but
    /// 0 and 1, and holds a 5 x 128 x 128 map in 1/32 of the f32 bytes.
    #[test]
    fn packed_maps_round_trip_at_a_thirty_second_of_the_size() {
        let mut rng = Rng::new(8);
        let v: Vec<f32> = (0..5 * 128 * 128 + 7)
            .map(|_| f32::from(u8::from(rng.uniform() < 0.4)))
            .collect();
        let p = PackedMap::pack(&v).unwrap();
        let mut out = vec![9.0];
        p.extend_into(&mut out);
        assert_eq!(out[0], 9.0);
        assert_eq!(&out[1..], &v[..]);
        assert_eq!(p.bytes(), 8 * v.len().div_ceil(64));
        assert!(p.bytes() * 32 <= 4 * v.len() + 8 * 32);
        assert!(PackedMap::pack(&[0.0, 0.5]).is_none());
        assert!(PackedMap::pack(&[1.0, f32::NAN]).is_none());
    }
}
