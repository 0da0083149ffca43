//! The option-critic network (paper section 3.1): the map encoder over the
//! five map layers, RGB through ResNet18 as a feature extractor, features
//! concatenated into a shared trunk, and the heads: option values
//! `V(s, w)`, terminations `beta(s, w)`, the frontier-navigation goal
//! (a squashed Gaussian over the map, `[-1, 1]^2`) and the look-around
//! angle (a squashed Gaussian, scaled to at most a full turn).
//!
//! The `atomic` baseline uses the same encoders and trunk with other heads:
//! a state value `V(s)` and logits over the three atomic actions; its trunk
//! also reads the agent's heading (`cos`, `sin`), which the allocentric map
//! does not show and a policy over turns needs.

use nn::models::{Linear, MapEncoder, MapEncoderConfig, ResNet18};
use nn::{Graph, Kind, NnError, ParamId, ParamStore, Rng, Tensor, Var};
use serde::{Deserialize, Serialize};

/// Sizes of the network.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetConfig {
    /// Side of the map the encoder sees, cells: the agent's map max-pooled
    /// down to it (the paper feeds 512; 128 keeps the encoder a sixteenth
    /// of the cost on a CPU, and seven stride-2 convolutions still reduce
    /// it to one cell).
    pub map_input: usize,
    /// Output channels of the seven convolutions.
    pub map_channels: [usize; 7],
    /// Width of the map encoder's fully connected layers.
    pub map_hidden: usize,
    /// Feed RGB through ResNet18 (512 features).
    pub rgb: bool,
    /// Side of the RGB image the network sees, pixels.
    pub rgb_input: usize,
    /// Train ResNet18 with the rest (otherwise it is a fixed random
    /// feature extractor and its features are computed once per decision).
    pub rgb_trainable: bool,
    /// Width of the shared trunk.
    pub trunk: usize,
    /// Initial log standard deviation of both squashed Gaussians.
    pub init_log_std: f32,
    /// The trunk also reads the agent's state: the heading (`cos`, `sin`
    /// of the yaw), which the allocentric map does not show and a
    /// look-around angle is relative to, and the share of the episode's
    /// step budget left, on which the value of looking depends. (The atomic
    /// network always reads the heading; this adds the time left.)
    /// Checkpoints written before it existed read as `false`.
    pub state_inputs: bool,
    /// The squashed look-around value `|a|` at which the angle reaches a
    /// full turn (`angle = clamp(a / look_full_at, -1, 1) * 2 pi`). Below
    /// 1, a full turn is reachable without saturating `tanh`: at 0.8 it
    /// takes a pre-squash value of 1.1. Checkpoints written before it
    /// existed read as 1.
    pub look_full_at: f32,
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig {
            map_input: 128,
            map_channels: [32, 64, 128, 128, 256, 256, 256],
            map_hidden: 256,
            rgb: true,
            rgb_input: 64,
            rgb_trainable: false,
            trunk: 256,
            init_log_std: -0.5,
            state_inputs: true,
            look_full_at: 0.8,
        }
    }
}

impl NetConfig {
    /// Width of the agent-state input the trunk reads (heading, then time
    /// left), for the option-critic or the `atomic` network; 0 for none.
    pub fn state_width(&self, atomic: bool) -> usize {
        match (self.state_inputs, atomic) {
            (true, _) => 3,
            (false, true) => 2,
            (false, false) => 0,
        }
    }
}

/// The network; its parameters live in a [`ParamStore`] under
/// `map.*`, `rgb.*` (torchvision names), `trunk.*` and `head.*`.
#[derive(Clone, Debug)]
pub struct OptionCriticNet {
    /// Sizes.
    pub config: NetConfig,
    map: MapEncoder,
    rgb: Option<ResNet18>,
    trunk: Linear,
    heads: Heads,
}

/// The heads on top of the trunk.
#[derive(Clone, Debug)]
enum Heads {
    /// The option-critic's.
    Options {
        value: Linear,
        beta: Linear,
        nav_mean: Linear,
        nav_log_std: ParamId,
        look_mean: Linear,
        look_log_std: ParamId,
    },
    /// The atomic baseline's.
    Atomic { value: Linear, logits: Linear },
}

/// Atomic actions the `atomic` baseline chooses from, in logit order
/// (forward, left, right).
pub const ATOMIC_ACTIONS: usize = 3;

/// What the atomic baseline's network says about a batch of states.
#[derive(Clone, Copy, Debug)]
pub struct AtomicOut {
    /// `V(s)`, `[B, 1]`.
    pub value: Var,
    /// Logits over forward, left, right, `[B, 3]`.
    pub logits: Var,
}

/// What the network says about a batch of states (all on the tape).
#[derive(Clone, Copy, Debug)]
pub struct NetOut {
    /// `V(s, w)`, `[B, 2]` (option 0 = navigate, 1 = look around).
    pub values: Var,
    /// `beta(s, w)` in (0, 1), `[B, 2]`.
    pub betas: Var,
    /// Mean of the pre-squash goal, `[B, 2]` (map rows, columns).
    pub nav_mean: Var,
    /// Its log standard deviation, `[B, 2]`.
    pub nav_log_std: Var,
    /// Mean of the pre-squash angle, `[B, 1]`.
    pub look_mean: Var,
    /// Its log standard deviation, `[B, 1]`.
    pub look_log_std: Var,
}

impl OptionCriticNet {
    /// Adds the network to `store`, seeded initialisation (PyTorch's
    /// defaults; the value and policy heads start small so that early
    /// decisions are near uniform).
    ///
    /// # Errors
    /// A name already taken or a map input too small.
    pub fn new(
        store: &mut ParamStore,
        config: NetConfig,
        rng: &mut Rng,
    ) -> Result<OptionCriticNet, NnError> {
        let (map, rgb) = encoders(store, &config, rng)?;
        let feat = config.map_hidden + if config.rgb { 512 } else { 0 } + config.state_width(false);
        let trunk = Linear::new(store, "trunk", feat, config.trunk, true, rng)?;
        let value = head(store, config.trunk, "value", 2, rng)?;
        let beta = head(store, config.trunk, "beta", 2, rng)?;
        let nav_mean = head(store, config.trunk, "nav_mean", 2, rng)?;
        let look_mean = head(store, config.trunk, "look_mean", 1, rng)?;
        let nav_log_std = store.add(
            "head.nav_log_std",
            Kind::Param,
            Tensor::full(&[2], config.init_log_std),
        )?;
        let look_log_std = store.add(
            "head.look_log_std",
            Kind::Param,
            Tensor::full(&[1], config.init_log_std),
        )?;
        Ok(OptionCriticNet {
            config,
            map,
            rgb,
            trunk,
            heads: Heads::Options {
                value,
                beta,
                nav_mean,
                nav_log_std,
                look_mean,
                look_log_std,
            },
        })
    }

    /// The atomic baseline's network: the same encoders and trunk (which
    /// also reads the heading), a value head and logits over the atomic
    /// actions (`head.value`, `head.logits`).
    ///
    /// # Errors
    /// A name already taken or a map input too small.
    pub fn new_atomic(
        store: &mut ParamStore,
        config: NetConfig,
        rng: &mut Rng,
    ) -> Result<OptionCriticNet, NnError> {
        let (map, rgb) = encoders(store, &config, rng)?;
        let feat = config.map_hidden + if config.rgb { 512 } else { 0 } + config.state_width(true);
        let trunk = Linear::new(store, "trunk", feat, config.trunk, true, rng)?;
        let value = head(store, config.trunk, "value", 1, rng)?;
        let logits = head(store, config.trunk, "logits", ATOMIC_ACTIONS, rng)?;
        Ok(OptionCriticNet {
            config,
            map,
            rgb,
            trunk,
            heads: Heads::Atomic { value, logits },
        })
    }

    /// Whether this is the atomic baseline's network.
    pub fn is_atomic(&self) -> bool {
        matches!(self.heads, Heads::Atomic { .. })
    }

    /// RGB features `[B, 512]` of images `[B, 3, S, S]` (values in [0, 1]).
    ///
    /// # Errors
    /// No RGB branch, or a wrong shape.
    pub fn rgb_features(&self, g: &mut Graph<'_>, rgb: Var) -> Result<Var, NnError> {
        match &self.rgb {
            Some(r) => r.features(g, rgb),
            None => Err(NnError::Graph("the network has no RGB branch".into())),
        }
    }

    /// The heads over maps `[B, 5, S, S]`, when the network has an RGB
    /// branch RGB features `[B, 512]` (from [`OptionCriticNet::rgb_features`]),
    /// and with [`NetConfig::state_inputs`] the agent's state `[B, 3]`
    /// (`cos`, `sin` of the yaw, share of the step budget left).
    ///
    /// # Errors
    /// Shapes that do not fit, or RGB features or state missing or
    /// unexpected.
    pub fn forward(
        &self,
        g: &mut Graph<'_>,
        maps: Var,
        rgb_features: Option<Var>,
        state: Option<Var>,
    ) -> Result<NetOut, NnError> {
        let Heads::Options {
            value,
            beta,
            nav_mean,
            nav_log_std,
            look_mean,
            look_log_std,
        } = &self.heads
        else {
            return Err(NnError::Graph(
                "the atomic network has no option heads".into(),
            ));
        };
        let t = self.trunk_out(g, maps, rgb_features, state)?;
        let b = g.shape(t)[0];
        let values = value.forward(g, t)?;
        let bl = beta.forward(g, t)?;
        let betas = g.sigmoid(bl);
        let nav_mean = nav_mean.forward(g, t)?;
        let look_mean = look_mean.forward(g, t)?;
        let ns = g.param(*nav_log_std);
        let nav_log_std = g.broadcast_rows(ns, b)?;
        let ls = g.param(*look_log_std);
        let look_log_std = g.broadcast_rows(ls, b)?;
        Ok(NetOut {
            values,
            betas,
            nav_mean,
            nav_log_std,
            look_mean,
            look_log_std,
        })
    }

    /// The atomic baseline's heads over maps, RGB features (as
    /// [`OptionCriticNet::forward`]) and the agent's state: headings
    /// `[B, 2]` (`cos`, `sin` of the yaw), and with
    /// [`NetConfig::state_inputs`] the share of the budget left after them
    /// (`[B, 3]`).
    ///
    /// # Errors
    /// Not the atomic network, or shapes that do not fit.
    pub fn forward_atomic(
        &self,
        g: &mut Graph<'_>,
        maps: Var,
        rgb_features: Option<Var>,
        state: Var,
    ) -> Result<AtomicOut, NnError> {
        let Heads::Atomic { value, logits } = &self.heads else {
            return Err(NnError::Graph(
                "the option-critic network has no atomic heads".into(),
            ));
        };
        let t = self.trunk_out(g, maps, rgb_features, Some(state))?;
        Ok(AtomicOut {
            value: value.forward(g, t)?,
            logits: logits.forward(g, t)?,
        })
    }

    /// Encoders, concatenation and the trunk (after its ReLU).
    fn trunk_out(
        &self,
        g: &mut Graph<'_>,
        maps: Var,
        rgb_features: Option<Var>,
        extra: Option<Var>,
    ) -> Result<Var, NnError> {
        let m = self.map.forward(g, maps)?;
        let mut parts = vec![m];
        match (rgb_features, self.rgb.is_some()) {
            (Some(r), true) => parts.push(r),
            (None, false) => {}
            _ => {
                return Err(NnError::Graph(
                    "RGB features must be given exactly when the network has an RGB branch".into(),
                ))
            }
        }
        let want = self.config.state_width(self.is_atomic());
        match extra {
            Some(e) if want > 0 && g.shape(e).get(1) == Some(&want) => parts.push(e),
            None if want == 0 => {}
            _ => {
                return Err(NnError::Graph(format!(
                    "the network reads an agent state of width {want} ({})",
                    extra.map_or("none given".to_string(), |e| format!(
                        "given {:?}",
                        g.shape(e)
                    ))
                )))
            }
        }
        let feat = if parts.len() == 1 {
            m
        } else {
            g.concat(&parts)?
        };
        let t = self.trunk.forward(g, feat)?;
        Ok(g.relu(t))
    }

    /// The map encoder's features of maps `[B, 5, S, S]`, `[B, map_hidden]`.
    ///
    /// # Errors
    /// Shapes that do not fit.
    pub fn map_features(&self, g: &mut Graph<'_>, maps: Var) -> Result<Var, NnError> {
        self.map.forward(g, maps)
    }

    /// Whether the RGB branch's parameters are trained.
    pub fn trains_rgb(&self) -> bool {
        self.rgb.is_some() && self.config.rgb_trainable
    }
}

/// The map encoder and, when configured, ResNet18.
fn encoders(
    store: &mut ParamStore,
    config: &NetConfig,
    rng: &mut Rng,
) -> Result<(MapEncoder, Option<ResNet18>), NnError> {
    let map = MapEncoder::new(
        store,
        "map",
        MapEncoderConfig {
            in_channels: 5,
            channels: config.map_channels,
            input_size: config.map_input,
            hidden: config.map_hidden,
        },
        rng,
    )?;
    let rgb = if config.rgb {
        Some(ResNet18::new(store, "rgb", 3, None, rng)?)
    } else {
        None
    };
    Ok((map, rgb))
}

/// A linear head `head.NAME` on the trunk, with small initial outputs (as
/// the usual PPO heads' 0.01 gain), so early decisions are near uniform.
fn head(
    store: &mut ParamStore,
    trunk: usize,
    name: &str,
    out: usize,
    rng: &mut Rng,
) -> Result<Linear, NnError> {
    let l = Linear::new(store, &format!("head.{name}"), trunk, out, true, rng)?;
    for t in [Some(l.weight), l.bias].into_iter().flatten() {
        store
            .get_mut(t)
            .data_mut()
            .iter_mut()
            .for_each(|v| *v *= 0.01);
    }
    Ok(l)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use nn::{Grads, Workspace};

    fn small() -> NetConfig {
        NetConfig {
            map_input: 128,
            map_channels: [4, 4, 8, 8, 8, 8, 8],
            map_hidden: 16,
            rgb: true,
            rgb_input: 32,
            rgb_trainable: false,
            trunk: 16,
            init_log_std: -0.5,
            ..NetConfig::default()
        }
    }

    #[test]
    fn heads_have_the_documented_shapes_and_ranges_and_every_head_gets_a_gradient() {
        let mut store = ParamStore::new();
        let mut rng = Rng::new(1);
        let net = OptionCriticNet::new(&mut store, small(), &mut rng).unwrap();
        assert!(
            store.id("rgb.layer4.1.bn2.running_var").is_some(),
            "torchvision names under rgb."
        );
        assert!(store.id("map.0.weight").is_some() && store.id("head.value.weight").is_some());
        let b = 3;
        let maps = Tensor::new(
            &[b, 5, 128, 128],
            (0..b * 5 * 128 * 128)
                .map(|i| (i % 3 == 0) as u8 as f32)
                .collect(),
        )
        .unwrap();
        let rgb = Tensor::new(
            &[b, 3, 32, 32],
            (0..b * 3 * 32 * 32).map(|_| rng.uniform()).collect(),
        )
        .unwrap();
        let mut g = Graph::new(&store, Workspace::new());
        let rv = g.input(rgb);
        let f = net.rgb_features(&mut g, rv).unwrap();
        assert_eq!(g.shape(f), [b, 512]);
        let mv = g.input(maps);
        // Headings east, north, east; time left 1, 1, 0.2.
        let state = Tensor::new(&[b, 3], vec![1., 0., 1., 0., 1., 1., 1., 0., 0.2]).unwrap();
        let sv = g.input(state.clone());
        let out = net.forward(&mut g, mv, Some(f), Some(sv)).unwrap();
        assert_eq!(g.shape(out.values), [b, 2]);
        assert_eq!(g.shape(out.betas), [b, 2]);
        assert_eq!(g.shape(out.nav_mean), [b, 2]);
        assert_eq!(g.shape(out.nav_log_std), [b, 2]);
        assert_eq!(g.shape(out.look_mean), [b, 1]);
        assert!(g
            .value(out.betas)
            .data()
            .iter()
            .all(|&v| v > 0.0 && v < 1.0));
        assert!(g.value(out.nav_log_std).data().iter().all(|&v| v == -0.5));
        // A loss touching every head.
        let parts = [out.values, out.betas, out.nav_mean, out.nav_log_std];
        let mut total = g.sum(out.look_mean);
        let s = g.sum(out.look_log_std);
        total = g.add(total, s).unwrap();
        for p in parts {
            let s = g.sum(p);
            total = g.add(total, s).unwrap();
        }
        let mut grads = Grads::new();
        g.backward(total, &mut grads).unwrap();
        assert_gradients(
            &store,
            &grads,
            &[
                "head.value.weight",
                "head.beta.bias",
                "head.nav_log_std",
                "head.look_mean.weight",
                "trunk.weight",
                "map.0.weight",
            ],
        );
        // One map and one image, three states: the values and the angle
        // move with the heading and with the time left.
        let mut g = Graph::no_grad(&store, Workspace::new());
        let one: Vec<f32> = (0..5 * 128 * 128)
            .map(|i| (i % 3 == 0) as u8 as f32)
            .collect();
        let mv = g.input(Tensor::new(&[b, 5, 128, 128], one.repeat(b)).unwrap());
        let rv = g.input(Tensor::new(&[b, 512], vec![0.5; b * 512]).unwrap());
        let sv = g.input(state);
        let out = net.forward(&mut g, mv, Some(rv), Some(sv)).unwrap();
        let v = g.value(out.values).data().to_vec();
        let la = g.value(out.look_mean).data().to_vec();
        assert_ne!(v[0..2], v[2..4], "heading");
        assert_ne!(v[0..2], v[4..6], "time left");
        assert_ne!(la[0], la[1], "look-around angle and heading");
        // Features without an RGB branch are refused, and the other way
        // round; so is a missing or wrong-sized state.
        let mut g = Graph::no_grad(&store, Workspace::new());
        let mv = g.input(Tensor::zeros(&[1, 5, 128, 128]));
        let s3 = g.input(Tensor::zeros(&[1, 3]));
        let s2 = g.input(Tensor::zeros(&[1, 2]));
        let rv = g.input(Tensor::zeros(&[1, 512]));
        assert!(net.forward(&mut g, mv, None, Some(s3)).is_err());
        assert!(net.forward(&mut g, mv, Some(rv), None).is_err());
        assert!(net.forward(&mut g, mv, Some(rv), Some(s2)).is_err());
        assert!(net.forward(&mut g, mv, Some(rv), Some(s3)).is_ok());
        // Without state inputs the trunk is as before: no state taken.
        let mut c = small();
        c.state_inputs = false;
        let mut store2 = ParamStore::new();
        let plain = OptionCriticNet::new(&mut store2, c, &mut Rng::new(1)).unwrap();
        let mut g = Graph::no_grad(&store2, Workspace::new());
        let mv = g.input(Tensor::zeros(&[1, 5, 128, 128]));
        let rv = g.input(Tensor::zeros(&[1, 512]));
        let s3 = g.input(Tensor::zeros(&[1, 3]));
        assert!(plain.forward(&mut g, mv, Some(rv), None).is_ok());
        assert!(plain.forward(&mut g, mv, Some(rv), Some(s3)).is_err());
        assert_eq!(
            store2.get(store2.id("trunk.weight").unwrap()).shape()[1] + 3,
            store.get(store.id("trunk.weight").unwrap()).shape()[1]
        );
    }

    #[test]
    fn atomic_heads_read_the_heading_and_refuse_the_option_forward() {
        let mut store = ParamStore::new();
        let mut rng = Rng::new(2);
        let mut c = small();
        c.rgb = false;
        let net = OptionCriticNet::new_atomic(&mut store, c, &mut rng).unwrap();
        assert!(net.is_atomic());
        assert!(store.id("head.logits.weight").is_some() && store.id("head.beta.weight").is_none());
        let b = 2;
        let maps = Tensor::new(
            &[b, 5, 128, 128],
            (0..b * 5 * 128 * 128)
                .map(|i| (i % (5 * 128 * 128) % 7 == 0) as u8 as f32)
                .collect(),
        )
        .unwrap();
        // Headings east and north, the same time left.
        let heading = Tensor::new(&[b, 3], vec![1.0, 0.0, 0.5, 0.0, 1.0, 0.5]).unwrap();
        let mut g = Graph::new(&store, Workspace::new());
        let mv = g.input(maps.clone());
        let hv = g.input(heading);
        let o = net.forward_atomic(&mut g, mv, None, hv).unwrap();
        assert_eq!(g.shape(o.value), [b, 1]);
        assert_eq!(g.shape(o.logits), [b, ATOMIC_ACTIONS]);
        // Same map, different headings: different outputs.
        let l = g.value(o.logits).data().to_vec();
        assert_ne!(l[..3], l[3..]);
        let sv = g.sum(o.value);
        let sl = g.sum(o.logits);
        let total = g.add(sv, sl).unwrap();
        let mut grads = Grads::new();
        g.backward(total, &mut grads).unwrap();
        assert_gradients(
            &store,
            &grads,
            &[
                "head.value.weight",
                "head.logits.bias",
                "trunk.weight",
                "map.0.weight",
            ],
        );
        let mut g = Graph::no_grad(&store, Workspace::new());
        let mv = g.input(maps);
        assert!(
            net.forward(&mut g, mv, None, None).is_err(),
            "no option heads"
        );
    }

    /// Every parameter named has a gradient with a non-zero entry.
    fn assert_gradients(store: &ParamStore, grads: &Grads, names: &[&str]) {
        for name in names {
            let id = store.id(name).unwrap();
            let gr = grads
                .get(id)
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            assert!(
                gr.data().iter().any(|&v| v != 0.0),
                "zero gradient for {name}"
            );
        }
    }

    #[test]
    fn same_seed_same_parameters() {
        let build = || {
            let mut store = ParamStore::new();
            OptionCriticNet::new(&mut store, small(), &mut Rng::new(9)).unwrap();
            store.to_safetensors(None).unwrap()
        };
        assert_eq!(build(), build());
    }
}
