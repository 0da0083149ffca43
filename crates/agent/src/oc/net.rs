//! The option-critic network (paper section 3.1): the map encoder over the
//! five map layers, RGB through ResNet18 as a feature extractor, features
//! concatenated into a shared trunk, and the heads: option values
//! `V(s, w)`, terminations `beta(s, w)`, the frontier-navigation goal
//! (a squashed Gaussian over the map, `[-1, 1]^2`) and the look-around
//! angle (a squashed Gaussian, scaled to at most a full turn).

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
    value: Linear,
    beta: Linear,
    nav_mean: Linear,
    nav_log_std: ParamId,
    look_mean: Linear,
    look_log_std: ParamId,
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
        let feat = config.map_hidden + if config.rgb { 512 } else { 0 };
        let trunk = Linear::new(store, "trunk", feat, config.trunk, true, rng)?;
        let head = |name: &str,
                    out: usize,
                    store: &mut ParamStore,
                    rng: &mut Rng|
         -> Result<Linear, NnError> {
            let l = Linear::new(store, &format!("head.{name}"), config.trunk, out, true, rng)?;
            // Small initial outputs (as the usual PPO heads' 0.01 gain).
            for t in [Some(l.weight), l.bias].into_iter().flatten() {
                store
                    .get_mut(t)
                    .data_mut()
                    .iter_mut()
                    .for_each(|v| *v *= 0.01);
            }
            Ok(l)
        };
        let value = head("value", 2, store, rng)?;
        let beta = head("beta", 2, store, rng)?;
        let nav_mean = head("nav_mean", 2, store, rng)?;
        let look_mean = head("look_mean", 1, store, rng)?;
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
            value,
            beta,
            nav_mean,
            nav_log_std,
            look_mean,
            look_log_std,
        })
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

    /// The heads over maps `[B, 5, S, S]` and, when the network has an RGB
    /// branch, RGB features `[B, 512]` (from [`OptionCriticNet::rgb_features`]).
    ///
    /// # Errors
    /// Shapes that do not fit, or RGB features missing or unexpected.
    pub fn forward(
        &self,
        g: &mut Graph<'_>,
        maps: Var,
        rgb_features: Option<Var>,
    ) -> Result<NetOut, NnError> {
        let m = self.map.forward(g, maps)?;
        let b = g.shape(m)[0];
        let feat = match (rgb_features, self.rgb.is_some()) {
            (Some(r), true) => g.concat(&[m, r])?,
            (None, false) => m,
            _ => {
                return Err(NnError::Graph(
                    "RGB features must be given exactly when the network has an RGB branch".into(),
                ))
            }
        };
        let t = self.trunk.forward(g, feat)?;
        let t = g.relu(t);
        let values = self.value.forward(g, t)?;
        let bl = self.beta.forward(g, t)?;
        let betas = g.sigmoid(bl);
        let nav_mean = self.nav_mean.forward(g, t)?;
        let look_mean = self.look_mean.forward(g, t)?;
        let ns = g.param(self.nav_log_std);
        let nav_log_std = g.broadcast_rows(ns, b)?;
        let ls = g.param(self.look_log_std);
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

    /// Whether the RGB branch's parameters are trained.
    pub fn trains_rgb(&self) -> bool {
        self.rgb.is_some() && self.config.rgb_trainable
    }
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
        let out = net.forward(&mut g, mv, Some(f)).unwrap();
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
        for name in [
            "head.value.weight",
            "head.beta.bias",
            "head.nav_log_std",
            "head.look_mean.weight",
            "trunk.weight",
            "map.0.weight",
        ] {
            let id = store.id(name).unwrap();
            let gr = grads
                .get(id)
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            assert!(
                gr.data().iter().any(|&v| v != 0.0),
                "zero gradient for {name}"
            );
        }
        // Features without an RGB branch are refused, and the other way round.
        let mut g = Graph::no_grad(&store, Workspace::new());
        let mv = g.input(Tensor::zeros(&[1, 5, 128, 128]));
        assert!(net.forward(&mut g, mv, None).is_err());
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
