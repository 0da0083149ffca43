//! ResNet18 in torchvision's layout and parameter names (`conv1`, `bn1`,
//! `layer1.0.conv1`, ..., `layer2.0.downsample.0`, `fc`), so torchvision
//! weights saved as safetensors load as they are.

use super::layers::{BatchNorm2d, Conv2d, Init, Linear};
use crate::{Graph, NnError, ParamStore, Rng, Var};

#[derive(Clone, Debug)]
struct Block {
    conv1: Conv2d,
    bn1: BatchNorm2d,
    conv2: Conv2d,
    bn2: BatchNorm2d,
    downsample: Option<(Conv2d, BatchNorm2d)>,
}

impl Block {
    fn forward(&self, g: &mut Graph<'_>, x: Var) -> Result<Var, NnError> {
        let y = self.conv1.forward_bn(g, x, &self.bn1, true)?;
        let y = self.conv2.forward_bn(g, y, &self.bn2, false)?;
        let skip = match &self.downsample {
            Some((c, b)) => c.forward_bn(g, x, b, false)?,
            None => x,
        };
        let y = g.add(y, skip)?;
        Ok(g.relu(y))
    }
}

/// torchvision's `resnet18`: stem (7x7/2 conv, BN, ReLU, 3x3/2 max pool),
/// four stages of two basic blocks (64, 128, 256, 512 channels), global
/// average pool and an optional final `fc`.
#[derive(Clone, Debug)]
pub struct ResNet18 {
    conv1: Conv2d,
    bn1: BatchNorm2d,
    layers: Vec<Block>,
    /// The classifier; `None` makes the network a 512-d feature extractor.
    pub fc: Option<Linear>,
}

impl ResNet18 {
    /// Adds the network to `store` under `prefix` (empty for torchvision's
    /// own names), with `in_channels` input channels and an `fc` to
    /// `num_classes` outputs when given. Initialised as torchvision does.
    ///
    /// # Errors
    /// A name already taken.
    pub fn new(
        store: &mut ParamStore,
        prefix: &str,
        in_channels: usize,
        num_classes: Option<usize>,
        rng: &mut Rng,
    ) -> Result<ResNet18, NnError> {
        let p = |s: &str| {
            if prefix.is_empty() {
                s.to_string()
            } else {
                format!("{prefix}.{s}")
            }
        };
        let he = Init::KaimingNormalFanOut;
        let conv1 = Conv2d::new(store, &p("conv1"), in_channels, 64, 7, 2, 3, false, he, rng)?;
        let bn1 = BatchNorm2d::new(store, &p("bn1"), 64)?;
        let mut layers = Vec::new();
        let mut cin = 64;
        for (stage, cout) in [64usize, 128, 256, 512].into_iter().enumerate() {
            for b in 0..2 {
                let stride = if stage > 0 && b == 0 { 2 } else { 1 };
                let n = |s: &str| p(&format!("layer{}.{b}.{s}", stage + 1));
                let conv1 =
                    Conv2d::new(store, &n("conv1"), cin, cout, 3, stride, 1, false, he, rng)?;
                let bn1 = BatchNorm2d::new(store, &n("bn1"), cout)?;
                let conv2 = Conv2d::new(store, &n("conv2"), cout, cout, 3, 1, 1, false, he, rng)?;
                let bn2 = BatchNorm2d::new(store, &n("bn2"), cout)?;
                let downsample = if stride != 1 || cin != cout {
                    Some((
                        Conv2d::new(
                            store,
                            &n("downsample.0"),
                            cin,
                            cout,
                            1,
                            stride,
                            0,
                            false,
                            he,
                            rng,
                        )?,
                        BatchNorm2d::new(store, &n("downsample.1"), cout)?,
                    ))
                } else {
                    None
                };
                layers.push(Block {
                    conv1,
                    bn1,
                    conv2,
                    bn2,
                    downsample,
                });
                cin = cout;
            }
        }
        let fc = match num_classes {
            Some(k) => Some(Linear::new(store, &p("fc"), 512, k, true, rng)?),
            None => None,
        };
        Ok(ResNet18 {
            conv1,
            bn1,
            layers,
            fc,
        })
    }

    /// Features `[N, 512]` after the global average pool.
    ///
    /// # Errors
    /// An input that is not `[N, in_channels, H, W]` or too small.
    pub fn features(&self, g: &mut Graph<'_>, x: Var) -> Result<Var, NnError> {
        let y = self.conv1.forward_bn(g, x, &self.bn1, true)?;
        let mut y = g.max_pool2d(y, 3, 2, 1)?;
        for b in &self.layers {
            y = b.forward(g, y)?;
        }
        let y = g.adaptive_avg_pool2d(y, 1, 1)?;
        g.flatten(y)
    }

    /// The whole network: features, then `fc` when present.
    ///
    /// # Errors
    /// As [`ResNet18::features`].
    pub fn forward(&self, g: &mut Graph<'_>, x: Var) -> Result<Var, NnError> {
        let f = self.features(g, x)?;
        match &self.fc {
            Some(fc) => fc.forward(g, f),
            None => Ok(f),
        }
    }
}
