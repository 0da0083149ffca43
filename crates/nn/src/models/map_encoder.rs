//! The paper's map encoder: 7 x (3x3 conv, stride 2, padding 1, batch
//! norm, ReLU), flatten, then two fully connected layers with a ReLU
//! between. Parameter names follow a PyTorch `nn.Sequential` (`0` conv, `1`
//! BN, `2` ReLU, ..., `22` and `24` the linears).

use super::layers::{BatchNorm2d, Conv2d, Init, Linear};
use crate::{Graph, NnError, ParamStore, Rng, Var};

/// Sizes of the map encoder.
#[derive(Clone, Debug, PartialEq)]
pub struct MapEncoderConfig {
    /// Input channels (the five map layers).
    pub in_channels: usize,
    /// Output channels of the seven convolutions.
    pub channels: [usize; 7],
    /// Input side, cells (square maps).
    pub input_size: usize,
    /// Width of the two fully connected layers.
    pub hidden: usize,
}

impl Default for MapEncoderConfig {
    fn default() -> Self {
        MapEncoderConfig {
            in_channels: 5,
            channels: [32, 64, 128, 128, 256, 256, 256],
            input_size: 512,
            hidden: 256,
        }
    }
}

impl MapEncoderConfig {
    /// Side of the last feature map.
    pub fn final_side(&self) -> usize {
        (0..7).fold(self.input_size, |s, _| (s + 2 - 3) / 2 + 1)
    }
}

/// The map encoder.
#[derive(Clone, Debug)]
pub struct MapEncoder {
    convs: Vec<(Conv2d, BatchNorm2d)>,
    fc1: Linear,
    fc2: Linear,
    /// Its sizes.
    pub config: MapEncoderConfig,
}

impl MapEncoder {
    /// Adds the encoder to `store` under `prefix` (names `prefix.0.weight`,
    /// ...), PyTorch's default initialisation.
    ///
    /// # Errors
    /// A name already taken, or an input too small for seven stride-2
    /// convolutions.
    pub fn new(
        store: &mut ParamStore,
        prefix: &str,
        config: MapEncoderConfig,
        rng: &mut Rng,
    ) -> Result<MapEncoder, NnError> {
        if config.input_size < 2 {
            return Err(NnError::Param {
                name: format!("{prefix}.input_size"),
                what: format!("{} is too small", config.input_size),
            });
        }
        let p = |i: usize| {
            if prefix.is_empty() {
                i.to_string()
            } else {
                format!("{prefix}.{i}")
            }
        };
        let mut convs = Vec::new();
        let mut cin = config.in_channels;
        for (k, &cout) in config.channels.iter().enumerate() {
            let conv = Conv2d::new(
                store,
                &p(3 * k),
                cin,
                cout,
                3,
                2,
                1,
                true,
                Init::Default,
                rng,
            )?;
            let bn = BatchNorm2d::new(store, &p(3 * k + 1), cout)?;
            convs.push((conv, bn));
            cin = cout;
        }
        let side = config.final_side();
        let flat = cin * side * side;
        let fc1 = Linear::new(store, &p(22), flat, config.hidden, true, rng)?;
        let fc2 = Linear::new(store, &p(24), config.hidden, config.hidden, true, rng)?;
        Ok(MapEncoder {
            convs,
            fc1,
            fc2,
            config,
        })
    }

    /// Features `[N, hidden]` of maps `[N, in_channels, S, S]`.
    ///
    /// # Errors
    /// An input of another size.
    pub fn forward(&self, g: &mut Graph<'_>, x: Var) -> Result<Var, NnError> {
        let c = &self.config;
        let want = [c.in_channels, c.input_size, c.input_size];
        if g.shape(x).len() != 4 || g.shape(x)[1..] != want {
            return Err(NnError::shape(
                "map_encoder",
                "input must be [N, channels, size, size]",
                g.shape(x),
                &want,
            ));
        }
        let layers: Vec<_> = self
            .convs
            .iter()
            .map(|(conv, bn)| conv.with_bn(g, bn, true))
            .collect();
        let y = g.conv_bn_chain(x, &layers)?;
        let y = g.flatten(y)?;
        let y = self.fc1.forward(g, y)?;
        let y = g.relu(y);
        self.fc2.forward(g, y)
    }
}
