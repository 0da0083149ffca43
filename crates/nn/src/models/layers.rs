//! Convolution, batch norm and linear layers: parameters in a store under
//! `prefix.weight` / `prefix.bias` (and batch norm's buffers), PyTorch's
//! initialisations.

use crate::{BnInputs, ConvBn, Graph, Kind, NnError, ParamId, ParamStore, Rng, Tensor, Var};

/// Weight initialisation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Init {
    /// PyTorch's default for `Conv2d` and `Linear`: `kaiming_uniform_(a =
    /// sqrt(5))`, i.e. uniform in `+-1/sqrt(fan_in)`; bias the same.
    Default,
    /// torchvision ResNet's convolutions: `kaiming_normal_(mode =
    /// "fan_out", nonlinearity = "relu")`, std `sqrt(2 / fan_out)`.
    KaimingNormalFanOut,
}

fn uniform(rng: &mut Rng, shape: &[usize], bound: f32) -> Tensor {
    let n = shape.iter().product();
    let data: Vec<f32> = (0..n).map(|_| rng.uniform_in(-bound, bound)).collect();
    Tensor::new(shape, data).unwrap_or_default()
}

fn normal(rng: &mut Rng, shape: &[usize], std: f32) -> Tensor {
    let n = shape.iter().product();
    let data: Vec<f32> = (0..n).map(|_| rng.normal() * std).collect();
    Tensor::new(shape, data).unwrap_or_default()
}

fn join(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// A 2-d convolution layer.
#[derive(Clone, Copy, Debug)]
pub struct Conv2d {
    /// `[out, in, k, k]`.
    pub weight: ParamId,
    /// `[out]`, when the layer has a bias.
    pub bias: Option<ParamId>,
    /// Stride.
    pub stride: usize,
    /// Zero padding.
    pub pad: usize,
}

impl Conv2d {
    /// Adds a `k x k` convolution to `store` under `prefix`.
    ///
    /// # Errors
    /// A name already taken.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        store: &mut ParamStore,
        prefix: &str,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        pad: usize,
        bias: bool,
        init: Init,
        rng: &mut Rng,
    ) -> Result<Conv2d, NnError> {
        let shape = [cout, cin, k, k];
        let fan_in = (cin * k * k).max(1) as f32;
        let w = match init {
            Init::Default => uniform(rng, &shape, 1.0 / fan_in.sqrt()),
            Init::KaimingNormalFanOut => {
                normal(rng, &shape, (2.0 / (cout * k * k).max(1) as f32).sqrt())
            }
        };
        let weight = store.add(&join(prefix, "weight"), Kind::Param, w)?;
        let bias = if bias {
            let b = uniform(rng, &[cout], 1.0 / fan_in.sqrt());
            Some(store.add(&join(prefix, "bias"), Kind::Param, b)?)
        } else {
            None
        };
        Ok(Conv2d {
            weight,
            bias,
            stride,
            pad,
        })
    }

    /// Applies the layer.
    ///
    /// # Errors
    /// Shapes that do not fit.
    pub fn forward(&self, g: &mut Graph<'_>, x: Var) -> Result<Var, NnError> {
        let w = g.param(self.weight);
        let b = self.bias.map(|b| g.param(b));
        g.conv2d(x, w, b, self.stride, self.pad)
    }

    /// The layer followed by `bn` (and with `relu`, a ReLU):
    /// [`Graph::conv2d_batch_norm`], one pass over the output where
    /// nothing flows back.
    ///
    /// # Errors
    /// Shapes that do not fit.
    pub fn forward_bn(
        &self,
        g: &mut Graph<'_>,
        x: Var,
        bn: &BatchNorm2d,
        relu: bool,
    ) -> Result<Var, NnError> {
        let layer = self.with_bn(g, bn, relu);
        g.conv2d_batch_norm(x, layer)
    }

    /// The layer and `bn` (then a ReLU, with `relu`) as one [`ConvBn`]
    /// ([`Graph::conv2d_batch_norm`], a layer of [`Graph::conv_bn_chain`]),
    /// their parameters taken into `g`.
    pub fn with_bn(&self, g: &mut Graph<'_>, bn: &BatchNorm2d, relu: bool) -> ConvBn {
        ConvBn {
            weight: g.param(self.weight),
            bias: self.bias.map(|b| g.param(b)),
            stride: self.stride,
            pad: self.pad,
            bn: bn.inputs(g),
            relu,
        }
    }
}

/// Batch norm over channels, with running statistics (momentum 0.1, eps
/// 1e-5) and `num_batches_tracked`.
#[derive(Clone, Copy, Debug)]
pub struct BatchNorm2d {
    /// Scale, `[C]`.
    pub weight: ParamId,
    /// Shift, `[C]`.
    pub bias: ParamId,
    /// Running mean buffer.
    pub running_mean: ParamId,
    /// Running variance buffer.
    pub running_var: ParamId,
    /// Batches seen in training mode.
    pub num_batches_tracked: ParamId,
}

impl BatchNorm2d {
    /// Adds a batch norm of `c` channels to `store` under `prefix` (weight
    /// 1, bias 0, running mean 0, running variance 1).
    ///
    /// # Errors
    /// A name already taken.
    pub fn new(store: &mut ParamStore, prefix: &str, c: usize) -> Result<BatchNorm2d, NnError> {
        Ok(BatchNorm2d {
            weight: store.add(
                &join(prefix, "weight"),
                Kind::Param,
                Tensor::full(&[c], 1.0),
            )?,
            bias: store.add(&join(prefix, "bias"), Kind::Param, Tensor::zeros(&[c]))?,
            running_mean: store.add(
                &join(prefix, "running_mean"),
                Kind::Buffer,
                Tensor::zeros(&[c]),
            )?,
            running_var: store.add(
                &join(prefix, "running_var"),
                Kind::Buffer,
                Tensor::full(&[c], 1.0),
            )?,
            num_batches_tracked: store.add(
                &join(prefix, "num_batches_tracked"),
                Kind::Counter,
                Tensor::zeros(&[]),
            )?,
        })
    }

    /// Applies the layer (training or evaluation mode as the graph says).
    ///
    /// # Errors
    /// Shapes that do not fit.
    pub fn forward(&self, g: &mut Graph<'_>, x: Var) -> Result<Var, NnError> {
        self.apply(g, x, false)
    }

    /// The layer followed by a ReLU ([`Graph::batch_norm_relu`]: one pass
    /// where nothing flows back).
    ///
    /// # Errors
    /// Shapes that do not fit.
    pub fn forward_relu(&self, g: &mut Graph<'_>, x: Var) -> Result<Var, NnError> {
        self.apply(g, x, true)
    }

    fn apply(&self, g: &mut Graph<'_>, x: Var, relu: bool) -> Result<Var, NnError> {
        let i = self.inputs(g);
        let (rm, rv, n) = (i.running_mean, i.running_var, i.counter);
        if relu {
            g.batch_norm_relu(x, i.weight, i.bias, rm, rv, n)
        } else {
            g.batch_norm(x, i.weight, i.bias, rm, rv, n)
        }
    }

    /// The layer's inputs in `g`.
    fn inputs(&self, g: &mut Graph<'_>) -> BnInputs {
        BnInputs {
            weight: g.param(self.weight),
            bias: g.param(self.bias),
            running_mean: self.running_mean,
            running_var: self.running_var,
            counter: Some(self.num_batches_tracked),
        }
    }
}

/// A fully connected layer.
#[derive(Clone, Copy, Debug)]
pub struct Linear {
    /// `[out, in]`.
    pub weight: ParamId,
    /// `[out]`.
    pub bias: Option<ParamId>,
}

impl Linear {
    /// Adds a `cin -> cout` layer to `store` under `prefix`, PyTorch's
    /// default initialisation.
    ///
    /// # Errors
    /// A name already taken.
    pub fn new(
        store: &mut ParamStore,
        prefix: &str,
        cin: usize,
        cout: usize,
        bias: bool,
        rng: &mut Rng,
    ) -> Result<Linear, NnError> {
        let bound = 1.0 / (cin.max(1) as f32).sqrt();
        let weight = store.add(
            &join(prefix, "weight"),
            Kind::Param,
            uniform(rng, &[cout, cin], bound),
        )?;
        let bias = if bias {
            Some(store.add(
                &join(prefix, "bias"),
                Kind::Param,
                uniform(rng, &[cout], bound),
            )?)
        } else {
            None
        };
        Ok(Linear { weight, bias })
    }

    /// Applies the layer.
    ///
    /// # Errors
    /// Shapes that do not fit.
    pub fn forward(&self, g: &mut Graph<'_>, x: Var) -> Result<Var, NnError> {
        let w = g.param(self.weight);
        let b = self.bias.map(|b| g.param(b));
        g.linear(x, w, b)
    }
}
