//! Multilayer perceptrons (spec §0): single networks and ensembles of E members evaluated together,
//! their seeded initialization, and three ways to run them — a tracked forward pass for parameter
//! gradients, the same pass on detached weights, and a hand-written reverse pass that returns only
//! the input gradient (a vector–Jacobian product).
//!
//! # Layout
//! Layer `i` of an MLP called `p` owns `p.i.weight` `[in, out]` (rows are inputs: y = x·W + b,
//! the transpose of PyTorch's layout), `p.i.bias` `[out]` and, with LayerNorm, `p.i.ln_scale` and
//! `p.i.ln_bias` `[h]`. An ensemble of E members stacks them: `[E, in, out]`, `[E, 1, out]`,
//! `[E, 1, h]`, and runs every member with one batched matmul per layer. Hidden layers are
//! `linear → activation → LayerNorm (optional)`; the output layer is linear.
//!
//! # Initialization
//! [`Init::GlorotUniform`] (the default) is what the official QAM/FQL code uses
//! (`variance_scaling(1, "fan_avg", "uniform")`, zero biases): W ~ U(±√(6/(in+out))).
//! [`Init::TorchDefault`] is PyTorch's `nn.Linear` default: W, b ~ U(±1/√in). LayerNorm starts at
//! scale 1, bias 0. Values are drawn from the run's RNG layer by layer (weight, then bias), members
//! in order within each tensor.
//!
//! # Why a hand-written VJP
//! candle's backward of a matmul always computes *both* operand gradients, even when the weights
//! are plain (detached) tensors, so `Var::from_tensor(x)` + `backward()` on detached weights still
//! pays for the weight gradients (≈ 2F per row instead of ≈ F, spec §8). [`MlpWeights::vjp`] runs
//! the reverse pass by hand — only `g·Wᵀ` products and elementwise derivatives — and is checked
//! against candle's autograd and finite differences.
//!
//! # Why a hand-written parameter backward
//! The adjoint-matching loss (spec §2.5) is evaluated at the rollout's own states, so the policy's
//! forward values of the rollout are the loss's: [`MlpWeights::forward_taped`] keeps what the
//! reverse pass needs, [`Tape::stack`] joins the K steps' records into one K·B-row record, and
//! [`MlpWeights::backward`] returns every parameter gradient of ⟨cotangent, f(x)⟩ with one large
//! matmul per layer (xᵀ·g for weights, a ones-row product for biases) and no autograd graph.
//! [`Mlp::insert_grads`] files them under the network's variables for the optimizer.
//!
//! Every product in these passes goes through [`crate::gemm::matmul`] (an AVX-512 kernel for f32
//! on CPUs that have it, candle's matmul otherwise), so results differ from candle's in the last
//! bits of f32 rounding, and between machines with and without AVX-512; on one machine they are
//! deterministic.

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var, D};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{ensure, invalid, Context, Result};
use crate::gemm;
use crate::norm;
use crate::ops;
use crate::params::ParamStore;
use crate::rng::tensor_from_f64;

pub use crate::norm::LAYER_NORM_EPS;

/// Hidden-layer nonlinearity.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Activation {
    /// tanh-form GELU (flow networks and critics), see [`ops::gelu`].
    #[default]
    Gelu,
    /// ReLU (ParPI, TD3, SAC).
    Relu,
}

/// Weight initialization scheme (see the module documentation).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Init {
    #[default]
    GlorotUniform,
    TorchDefault,
}

/// The shape and kind of an MLP.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpConfig {
    pub input_dim: usize,
    pub hidden: Vec<usize>,
    pub output_dim: usize,
    #[serde(default)]
    pub activation: Activation,
    /// LayerNorm after each hidden activation (critics).
    #[serde(default)]
    pub layer_norm: bool,
    #[serde(default)]
    pub init: Init,
}

impl MlpConfig {
    /// GELU, no LayerNorm, Glorot-uniform initialization.
    pub fn new(input_dim: usize, hidden: &[usize], output_dim: usize) -> MlpConfig {
        MlpConfig {
            input_dim,
            hidden: hidden.to_vec(),
            output_dim,
            activation: Activation::Gelu,
            layer_norm: false,
            init: Init::GlorotUniform,
        }
    }

    pub fn with_activation(mut self, activation: Activation) -> MlpConfig {
        self.activation = activation;
        self
    }

    pub fn with_layer_norm(mut self, on: bool) -> MlpConfig {
        self.layer_norm = on;
        self
    }

    pub fn with_init(mut self, init: Init) -> MlpConfig {
        self.init = init;
        self
    }

    /// Every width from input to output.
    pub fn widths(&self) -> Vec<usize> {
        let mut w = Vec::with_capacity(self.hidden.len() + 2);
        w.push(self.input_dim);
        w.extend_from_slice(&self.hidden);
        w.push(self.output_dim);
        w
    }

    /// Forward flops per row, F ≈ 2·Σ in·out (spec §8).
    pub fn flops_per_row(&self) -> usize {
        self.widths().windows(2).map(|p| 2 * p[0] * p[1]).sum()
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.widths().iter().all(|&w| w > 0),
            "every MLP width must be positive, got {:?}",
            self.widths()
        );
        Ok(())
    }

    /// Parameters of one network (weights, biases, LayerNorm scales and biases).
    pub fn num_params(&self) -> usize {
        let widths = self.widths();
        let layers = widths.len() - 1;
        widths
            .windows(2)
            .enumerate()
            .map(|(i, p)| {
                let ln = if self.layer_norm && i + 1 < layers {
                    2 * p[1]
                } else {
                    0
                };
                p[0].saturating_mul(p[1]).saturating_add(p[1] + ln)
            })
            .fold(0usize, |a, n| a.saturating_add(n))
    }
}

/// The most parameters one MLP or ensemble may have (all members together): 2²⁶ ≈ 67 M, 256 MiB
/// in f32 — 6× the official 512×4 / 10-critic ensemble. A setting beyond it is refused before
/// anything is allocated, so one request cannot make a server allocate gigabytes.
pub const MAX_PARAMS: usize = 1 << 26;

struct LayerVars {
    w: Var,
    b: Var,
    ln: Option<(Var, Var)>,
}

/// An MLP (or an ensemble of E of them) whose parameters live in a [`ParamStore`].
pub struct Mlp {
    config: MlpConfig,
    members: Option<usize>,
    prefix: String,
    layers: Vec<LayerVars>,
}

fn param_names(prefix: &str, i: usize) -> [String; 4] {
    [
        format!("{prefix}.{i}.weight"),
        format!("{prefix}.{i}.bias"),
        format!("{prefix}.{i}.ln_scale"),
        format!("{prefix}.{i}.ln_bias"),
    ]
}

/// Parameter shapes of layer `(fan_in, fan_out)` for `members` (weight, bias, norm).
fn shapes(members: Option<usize>, fan_in: usize, fan_out: usize) -> [Vec<usize>; 3] {
    match members {
        None => [vec![fan_in, fan_out], vec![fan_out], vec![fan_out]],
        Some(e) => [
            vec![e, fan_in, fan_out],
            vec![e, 1, fan_out],
            vec![e, 1, fan_out],
        ],
    }
}

impl Mlp {
    /// Creates a single MLP, registering its parameters in `store` under `prefix`.
    pub fn new<R: Rng + ?Sized>(
        store: &mut ParamStore,
        prefix: &str,
        config: &MlpConfig,
        rng: &mut R,
    ) -> Result<Mlp> {
        Self::build(store, prefix, config, None, rng)
    }

    /// Creates an ensemble of `members` independently initialized MLPs with stacked parameters.
    pub fn new_ensemble<R: Rng + ?Sized>(
        store: &mut ParamStore,
        prefix: &str,
        config: &MlpConfig,
        members: usize,
        rng: &mut R,
    ) -> Result<Mlp> {
        ensure!(members >= 1, "an ensemble needs at least one member");
        Self::build(store, prefix, config, Some(members), rng)
    }

    fn build<R: Rng + ?Sized>(
        store: &mut ParamStore,
        prefix: &str,
        config: &MlpConfig,
        members: Option<usize>,
        rng: &mut R,
    ) -> Result<Mlp> {
        config.validate()?;
        let total = config.num_params().saturating_mul(members.unwrap_or(1));
        ensure!(
            total <= MAX_PARAMS,
            "`{prefix}` would have {total} parameters ({} member(s) of widths {:?}); at most {MAX_PARAMS} are allowed",
            members.unwrap_or(1),
            config.widths()
        );
        let (dtype, device) = (store.dtype(), store.device().clone());
        let widths = config.widths();
        let n_layers = widths.len() - 1;
        let mut layers = Vec::with_capacity(n_layers);
        for (i, pair) in widths.windows(2).enumerate() {
            let (fan_in, fan_out) = (pair[0], pair[1]);
            let [wn, bn, sn, bln] = param_names(prefix, i);
            let [ws, bs, ns] = shapes(members, fan_in, fan_out);
            let (w_bound, b_bound) = match config.init {
                Init::GlorotUniform => ((6.0 / (fan_in + fan_out) as f64).sqrt(), 0.0),
                Init::TorchDefault => {
                    let b = 1.0 / (fan_in as f64).sqrt();
                    (b, b)
                }
            };
            let draw = |rng: &mut R, n: usize, bound: f64| -> Vec<f64> {
                (0..n)
                    .map(|_| bound * (2.0 * rng.random::<f64>() - 1.0))
                    .collect()
            };
            let n_w: usize = ws.iter().product();
            let n_b: usize = bs.iter().product();
            let w = tensor_from_f64(draw(rng, n_w, w_bound), ws, dtype, &device)?;
            let b = if b_bound > 0.0 {
                tensor_from_f64(draw(rng, n_b, b_bound), bs, dtype, &device)?
            } else {
                Tensor::zeros(bs, dtype, &device).ctx("zero bias")?
            };
            let w = store.insert(&wn, &w)?;
            let b = store.insert(&bn, &b)?;
            let ln = if config.layer_norm && i + 1 < n_layers {
                let s = Tensor::ones(ns.clone(), dtype, &device).ctx("layer norm scale")?;
                let z = Tensor::zeros(ns, dtype, &device).ctx("layer norm bias")?;
                Some((store.insert(&sn, &s)?, store.insert(&bln, &z)?))
            } else {
                None
            };
            layers.push(LayerVars { w, b, ln });
        }
        Ok(Mlp {
            config: config.clone(),
            members,
            prefix: prefix.to_string(),
            layers,
        })
    }

    /// The same network bound to the same-named parameters of another store (a target network
    /// made with [`ParamStore::deep_copy`], or a store restored from a checkpoint).
    pub fn bind(&self, store: &ParamStore) -> Result<Mlp> {
        let widths = self.config.widths();
        let mut layers = Vec::with_capacity(self.layers.len());
        for (i, (pair, old)) in widths.windows(2).zip(&self.layers).enumerate() {
            let [wn, bn, sn, bln] = param_names(&self.prefix, i);
            let [ws, bs, ns] = shapes(self.members, pair[0], pair[1]);
            let ln = match old.ln {
                Some(_) => Some((store.require(&sn, &ns)?, store.require(&bln, &ns)?)),
                None => None,
            };
            layers.push(LayerVars {
                w: store.require(&wn, &ws)?,
                b: store.require(&bn, &bs)?,
                ln,
            });
        }
        Ok(Mlp {
            config: self.config.clone(),
            members: self.members,
            prefix: self.prefix.clone(),
            layers,
        })
    }

    pub fn config(&self) -> &MlpConfig {
        &self.config
    }

    /// `Some(E)` for an ensemble.
    pub fn members(&self) -> Option<usize> {
        self.members
    }

    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    fn collect(&self, detach: bool) -> MlpWeights {
        let t = |v: &Var| {
            if detach {
                v.as_tensor().detach()
            } else {
                v.as_tensor().clone()
            }
        };
        MlpWeights {
            input_dim: self.config.input_dim,
            activation: self.config.activation,
            members: self.members,
            layers: self
                .layers
                .iter()
                .map(|l| LayerWeights {
                    w: t(&l.w),
                    b: t(&l.b),
                    ln: l.ln.as_ref().map(|(s, b)| (t(s), t(b))),
                })
                .collect(),
        }
    }

    /// The weights as tracked tensors: a loss built from them has parameter gradients.
    pub fn weights(&self) -> MlpWeights {
        self.collect(false)
    }

    /// The weights as plain tensors that share the variables' storage (no copy) but are not
    /// tracked: nothing computed from them has a parameter gradient. Because the storage is shared
    /// they follow later optimizer steps; use [`MlpWeights::deep_copy`] to freeze them.
    pub fn detached(&self) -> MlpWeights {
        self.collect(true)
    }

    /// Tracked forward pass: `[B, in]` → `[B, out]`; an ensemble maps `[B, in]` (shared by all
    /// members) or `[E, B, in]` to `[E, B, out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.weights().forward(x)
    }

    /// Tracked forward pass on inputs concatenated along the last axis.
    pub fn forward_cat(&self, inputs: &[&Tensor]) -> Result<Tensor> {
        self.weights().forward_cat(inputs)
    }

    /// Files the gradients of [`MlpWeights::backward`] (computed on this network's weights) in
    /// `grads` under this network's variables, adding to what is already there.
    pub fn insert_grads(&self, grads: &mut GradStore, layer_grads: Vec<LayerGrads>) -> Result<()> {
        ensure!(
            layer_grads.len() == self.layers.len(),
            "{} layer gradients for an MLP of {} layers",
            layer_grads.len(),
            self.layers.len()
        );
        let mut put = |var: &Var, g: Tensor| -> Result<()> {
            ensure!(
                g.dims() == var.dims(),
                "gradient of shape {:?} for a parameter of shape {:?}",
                g.dims(),
                var.dims()
            );
            let g = match grads.remove(var.as_tensor()) {
                Some(old) => (old.detach() + g).ctx("accumulating a gradient")?,
                None => g,
            };
            grads.insert(var.as_tensor(), g);
            Ok(())
        };
        for (l, g) in self.layers.iter().zip(layer_grads) {
            put(&l.w, g.w)?;
            put(&l.b, g.b)?;
            match (&l.ln, g.ln) {
                (Some((s, b)), Some((gs, gb))) => {
                    put(s, gs)?;
                    put(b, gb)?;
                }
                (None, None) => {}
                _ => return Err(invalid("layer-norm gradients do not match the network")),
            }
        }
        Ok(())
    }
}

/// One layer's weights as tensors (see the module documentation for shapes).
#[derive(Clone, Debug)]
pub struct LayerWeights {
    pub w: Tensor,
    pub b: Tensor,
    pub ln: Option<(Tensor, Tensor)>,
}

/// An MLP's weights as tensors, tracked or detached: the thing forward passes run on.
#[derive(Clone, Debug)]
pub struct MlpWeights {
    input_dim: usize,
    activation: Activation,
    members: Option<usize>,
    layers: Vec<LayerWeights>,
}

/// What the hand-written reverse pass keeps of one hidden layer.
struct HiddenTape {
    /// The activation's derivative at the pre-activations (what the reverse pass multiplies by).
    slope: Tensor,
    /// (normalized activations, 1/√(var + eps)) when the layer has a LayerNorm.
    ln: Option<(Tensor, Tensor)>,
}

/// What [`MlpWeights::forward_taped`] keeps for the parameter backward: the input of every layer
/// and the hidden layers' pre-activations (and LayerNorm statistics).
pub struct Tape {
    inputs: Vec<Tensor>,
    hidden: Vec<HiddenTape>,
}

impl Tape {
    /// Rows of the forward pass (per member for an ensemble).
    pub fn rows(&self) -> usize {
        let d = self.inputs[0].dims();
        d[d.len() - 2]
    }

    /// The records of several forward passes (same network) as one over their stacked rows, in
    /// order: the backward of the stacked record with stacked cotangents sums the passes' gradients.
    pub fn stack(tapes: &[&Tape]) -> Result<Tape> {
        ensure!(!tapes.is_empty(), "nothing to stack");
        let layers = tapes[0].inputs.len();
        ensure!(
            tapes
                .iter()
                .all(|t| t.inputs.len() == layers && t.hidden.len() == tapes[0].hidden.len()),
            "tapes of different networks"
        );
        let cat = |pick: &dyn Fn(&Tape) -> &Tensor| -> Result<Tensor> {
            let parts: Vec<&Tensor> = tapes.iter().map(|t| pick(t)).collect();
            let axis = parts[0].rank() - 2;
            Tensor::cat(&parts, axis).ctx("stacking tapes")
        };
        let inputs = (0..layers)
            .map(|i| cat(&|t: &Tape| &t.inputs[i]))
            .collect::<Result<Vec<_>>>()?;
        let hidden = (0..tapes[0].hidden.len())
            .map(|i| {
                Ok(HiddenTape {
                    slope: cat(&|t: &Tape| &t.hidden[i].slope)?,
                    ln: match &tapes[0].hidden[i].ln {
                        Some(_) => {
                            let ok = tapes.iter().all(|t| t.hidden[i].ln.is_some());
                            ensure!(ok, "tapes of different networks");
                            let xh = cat(&|t: &Tape| &t.hidden[i].ln.as_ref().unwrap().0)?;
                            let inv = cat(&|t: &Tape| &t.hidden[i].ln.as_ref().unwrap().1)?;
                            Some((xh, inv))
                        }
                        None => None,
                    },
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Tape { inputs, hidden })
    }
}

/// The gradients of one layer's parameters (shapes as the parameters).
#[derive(Clone, Debug)]
pub struct LayerGrads {
    pub w: Tensor,
    pub b: Tensor,
    pub ln: Option<(Tensor, Tensor)>,
}

/// Σ over rows (the bias gradient; [`gemm::column_sums`]).
fn column_sums(g: &Tensor) -> Result<Tensor> {
    gemm::column_sums(g).ctx("column sums")
}

/// Concatenates tensors along the last axis.
pub fn concat_inputs(inputs: &[&Tensor]) -> Result<Tensor> {
    ensure!(!inputs.is_empty(), "nothing to concatenate");
    if inputs.len() == 1 {
        return Ok(inputs[0].clone());
    }
    Tensor::cat(inputs, D::Minus1).with_ctx(|| {
        let shapes: Vec<_> = inputs.iter().map(|t| t.dims().to_vec()).collect();
        format!("concatenating inputs of shapes {shapes:?}")
    })
}

fn linear(x: &Tensor, w: &Tensor, b: &Tensor, layer: usize) -> Result<Tensor> {
    gemm::linear(x, w, b).with_ctx(|| {
        format!(
            "linear layer {layer}: input {:?}, weight {:?}",
            x.dims(),
            w.dims()
        )
    })
}

fn activate(z: &Tensor, act: Activation) -> Result<Tensor> {
    match act {
        Activation::Gelu => ops::gelu(z),
        Activation::Relu => ops::relu(z),
    }
}

/// The activation and its derivative at `z` (GELU's from one tanh per element), for the taped
/// passes.
fn activate_taped(z: &Tensor, act: Activation) -> Result<(Tensor, Tensor)> {
    match act {
        Activation::Gelu => ops::gelu_with_slope(z),
        Activation::Relu => Ok((ops::relu(z)?, ops::relu_slope(z)?)),
    }
}

/// `grad ⊙ slope`: the same bits as `ops::gelu_backward(z, grad)` (or `relu_backward`).
fn activate_backward(slope: &Tensor, grad: &Tensor) -> Result<Tensor> {
    grad.mul(slope).ctx("reverse pass through the activation")
}

impl MlpWeights {
    pub fn members(&self) -> Option<usize> {
        self.members
    }

    pub fn input_dim(&self) -> usize {
        self.input_dim
    }

    pub fn activation(&self) -> Activation {
        self.activation
    }

    pub fn layers(&self) -> &[LayerWeights] {
        &self.layers
    }

    pub fn dtype(&self) -> DType {
        self.layers[0].w.dtype()
    }

    /// Copies of the weights in new storage (frozen: later optimizer steps do not change them).
    pub fn deep_copy(&self) -> Result<MlpWeights> {
        let c = |t: &Tensor| t.detach().copy().ctx("copying weights");
        let layers = self
            .layers
            .iter()
            .map(|l| {
                Ok(LayerWeights {
                    w: c(&l.w)?,
                    b: c(&l.b)?,
                    ln: match &l.ln {
                        Some((s, b)) => Some((c(s)?, c(b)?)),
                        None => None,
                    },
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(MlpWeights {
            layers,
            ..self.clone()
        })
    }

    /// Member `e` of an ensemble as a single network (views, no copy).
    pub fn member(&self, e: usize) -> Result<MlpWeights> {
        let n = self
            .members
            .ok_or_else(|| invalid("member(): these weights are not an ensemble"))?;
        ensure!(e < n, "member {e} of an ensemble of {n}");
        let pick = |t: &Tensor, squeeze: bool| -> Result<Tensor> {
            let m = t.get(e).ctx("selecting an ensemble member")?;
            if squeeze {
                m.squeeze(0).ctx("selecting an ensemble member")
            } else {
                Ok(m)
            }
        };
        let layers = self
            .layers
            .iter()
            .map(|l| {
                Ok(LayerWeights {
                    w: pick(&l.w, false)?,
                    b: pick(&l.b, true)?,
                    ln: match &l.ln {
                        Some((s, b)) => Some((pick(s, true)?, pick(b, true)?)),
                        None => None,
                    },
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(MlpWeights {
            input_dim: self.input_dim,
            activation: self.activation,
            members: None,
            layers,
        })
    }

    /// Checks the input and, for an ensemble with a shared `[B, in]` input, broadcasts it to
    /// `[E, B, in]`. Returns the prepared input and whether it was broadcast.
    fn prepare_input(&self, x: &Tensor) -> Result<(Tensor, bool)> {
        ensure!(
            x.dtype() == self.dtype(),
            "MLP input has dtype {:?}, the weights {:?}",
            x.dtype(),
            self.dtype()
        );
        let dims = x.dims();
        ensure!(
            dims.last() == Some(&self.input_dim),
            "MLP input has shape {dims:?}, expected last axis {}",
            self.input_dim
        );
        match (self.members, dims.len()) {
            (None, 2) => Ok((x.clone(), false)),
            (Some(e), 2) => {
                let xb = x
                    .unsqueeze(0)
                    .and_then(|t| t.broadcast_as((e, dims[0], dims[1])))
                    .and_then(|t| t.contiguous())
                    .ctx("broadcasting the ensemble input")?;
                Ok((xb, true))
            }
            (Some(e), 3) if dims[0] == e => Ok((x.clone(), false)),
            (None, _) => Err(invalid(format!(
                "MLP input must be [B, {}], got {dims:?}",
                self.input_dim
            ))),
            (Some(e), _) => Err(invalid(format!(
                "ensemble input must be [B, {0}] or [{e}, B, {0}], got {dims:?}",
                self.input_dim
            ))),
        }
    }

    /// Forward pass (tracked if the weights are; see [`Mlp::forward`] for shapes).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (mut h, _) = self.prepare_input(x)?;
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            let z = linear(&h, &l.w, &l.b, i)?;
            if i == last {
                return Ok(z);
            }
            let a = activate(&z, self.activation)?;
            h = match &l.ln {
                Some((s, b)) => {
                    norm::layer_norm(&a, s, b).with_ctx(|| format!("layer norm {i}"))?
                }
                None => a,
            };
        }
        Err(invalid("an MLP has at least one layer"))
    }

    /// Forward pass on inputs concatenated along the last axis.
    pub fn forward_cat(&self, inputs: &[&Tensor]) -> Result<Tensor> {
        self.forward(&concat_inputs(inputs)?)
    }

    /// Output and input gradient of ⟨cotangent, f(x)⟩ by a hand-written reverse pass: computes no
    /// weight gradient and builds no autograd graph (use detached weights; tracked ones would make
    /// the results carry a graph for no purpose). For an ensemble with a shared `[B, in]` input the
    /// gradient is summed over members (`[B, in]`); the cotangent has the output's shape.
    pub fn vjp(&self, x: &Tensor, cotangent: &Tensor) -> Result<(Tensor, Tensor)> {
        let (x, broadcast) = self.prepare_input(x)?;
        let last = self.layers.len() - 1;
        let mut tape: Vec<HiddenTape> = Vec::with_capacity(last);
        let mut h = x;
        let mut y = None;
        for (i, l) in self.layers.iter().enumerate() {
            let z = linear(&h, &l.w, &l.b, i)?;
            if i == last {
                y = Some(z);
                break;
            }
            let (a, slope) = activate_taped(&z, self.activation)?;
            match &l.ln {
                Some((s, b)) => {
                    let (out, xhat, inv) =
                        norm::layer_norm_taped(&a, s, b).with_ctx(|| format!("layer norm {i}"))?;
                    tape.push(HiddenTape {
                        slope,
                        ln: Some((xhat, inv)),
                    });
                    h = out;
                }
                None => {
                    tape.push(HiddenTape { slope, ln: None });
                    h = a;
                }
            }
        }
        let y = y.ok_or_else(|| invalid("an MLP has at least one layer"))?;
        ensure!(
            cotangent.dims() == y.dims(),
            "cotangent has shape {:?}, the output {:?}",
            cotangent.dims(),
            y.dims()
        );
        let wt = |i: usize| self.layers[i].w.t().ctx("transposing a weight");
        let mut g =
            gemm::matmul(cotangent, &wt(last)?).ctx("reverse pass through the output layer")?;
        for i in (0..last).rev() {
            if let (Some((xhat, inv)), Some((s, _))) = (&tape[i].ln, &self.layers[i].ln) {
                g = norm::layer_norm_backward(&g, xhat, inv, s)
                    .with_ctx(|| format!("reverse pass through layer norm {i}"))?;
            }
            g = activate_backward(&tape[i].slope, &g)?;
            g = gemm::matmul(&g, &wt(i)?).with_ctx(|| format!("reverse pass through layer {i}"))?;
        }
        if broadcast {
            g = g.sum(0).ctx("summing the input gradient over members")?;
        }
        Ok((y, g))
    }
}

impl MlpWeights {
    /// Forward pass (use detached weights) that also returns the record [`MlpWeights::backward`]
    /// needs; shapes as [`MlpWeights::forward`].
    pub fn forward_taped(&self, x: &Tensor) -> Result<(Tensor, Tape)> {
        let (x, _) = self.prepare_input(x)?;
        let last = self.layers.len() - 1;
        let mut inputs = Vec::with_capacity(last + 1);
        let mut hidden = Vec::with_capacity(last);
        let mut h = x;
        for (i, l) in self.layers.iter().enumerate() {
            let z = linear(&h, &l.w, &l.b, i)?;
            inputs.push(h);
            if i == last {
                return Ok((z, Tape { inputs, hidden }));
            }
            let (a, slope) = activate_taped(&z, self.activation)?;
            h = match &l.ln {
                Some((s, b)) => {
                    let (out, xhat, inv) =
                        norm::layer_norm_taped(&a, s, b).with_ctx(|| format!("layer norm {i}"))?;
                    hidden.push(HiddenTape {
                        slope,
                        ln: Some((xhat, inv)),
                    });
                    out
                }
                None => {
                    hidden.push(HiddenTape { slope, ln: None });
                    a
                }
            };
        }
        Err(invalid("an MLP has at least one layer"))
    }

    /// Every parameter gradient of ⟨cotangent, f(x)⟩ for the pass recorded in `tape`, layer by
    /// layer (no input gradient, no autograd graph).
    pub fn backward(&self, tape: &Tape, cotangent: &Tensor) -> Result<Vec<LayerGrads>> {
        let last = self.layers.len() - 1;
        ensure!(
            tape.inputs.len() == self.layers.len() && tape.hidden.len() == last,
            "a tape of {} layers for an MLP of {}",
            tape.inputs.len(),
            self.layers.len()
        );
        let out = *self.layers[last].w.dims().last().unwrap_or(&0);
        let expected: Vec<usize> = match self.members {
            None => vec![tape.rows(), out],
            Some(e) => vec![e, tape.rows(), out],
        };
        ensure!(
            cotangent.dims() == expected.as_slice(),
            "cotangent has shape {:?}, the output {expected:?}",
            cotangent.dims()
        );
        let weight_grad = |i: usize, g: &Tensor| -> Result<Tensor> {
            tape.inputs[i]
                .t()
                .and_then(|x| gemm::matmul(&x, g))
                .with_ctx(|| format!("weight gradient of layer {i}"))
        };
        let mut grads: Vec<LayerGrads> = Vec::with_capacity(self.layers.len());
        let mut g = cotangent.clone();
        for i in (0..=last).rev() {
            let mut ln = None;
            if i < last {
                // g is the gradient at this hidden layer's output
                if let (Some((xhat, inv)), Some((s, _))) = (&tape.hidden[i].ln, &self.layers[i].ln)
                {
                    let gs = column_sums(&(&g * xhat).ctx("layer-norm scale gradient")?)?;
                    let gb = column_sums(&g)?;
                    ln = Some((gs, gb));
                    g = norm::layer_norm_backward(&g, xhat, inv, s)
                        .with_ctx(|| format!("reverse pass through layer norm {i}"))?;
                }
                g = activate_backward(&tape.hidden[i].slope, &g)?;
            }
            let gw = weight_grad(i, &g)?;
            let gb = column_sums(&g)?;
            if i > 0 {
                g = gemm::matmul(&g, &self.layers[i].w.t().ctx("transposing a weight")?)
                    .with_ctx(|| format!("reverse pass through layer {i}"))?;
            }
            grads.push(LayerGrads { w: gw, b: gb, ln });
        }
        grads.reverse();
        Ok(grads)
    }
}

/// Input gradient of ⟨cotangent, f(x)⟩ by candle's autograd (`Var::from_tensor` on the input).
/// Correct with tracked or detached weights, but candle still computes the weight gradients, so
/// prefer [`MlpWeights::vjp`]; this is the reference the hand-written pass is tested against.
pub fn input_grad_autograd(weights: &MlpWeights, x: &Tensor, cotangent: &Tensor) -> Result<Tensor> {
    let xv = Var::from_tensor(&x.detach()).ctx("input variable")?;
    let y = weights.forward(xv.as_tensor())?;
    let grads = y
        .mul(cotangent)
        .and_then(|p| p.sum_all())
        .and_then(|s| s.backward())
        .ctx("autograd input gradient")?;
    grads
        .get(xv.as_tensor())
        .cloned()
        .ok_or_else(|| invalid("the output does not depend on the input"))
}

/// How an ensemble's members are combined into one value (spec §0).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Aggregate {
    /// mean_e Q_e − ρ·std_e Q_e (population standard deviation, as `jnp.std`).
    #[default]
    MeanStd,
    /// min_e Q_e (TD3-style).
    Min,
    /// mean_e Q_e.
    Mean,
}

impl std::str::FromStr for Aggregate {
    type Err = crate::error::LearnerError;

    fn from_str(s: &str) -> Result<Aggregate> {
        match s {
            "mean-std" => Ok(Aggregate::MeanStd),
            "min" => Ok(Aggregate::Min),
            "mean" => Ok(Aggregate::Mean),
            other => Err(invalid(format!(
                "unknown aggregate `{other}` (mean-std, min, mean)"
            ))),
        }
    }
}

/// Combines member values `[E, …]` over the first axis into `[…]`. `rho` is used by `MeanStd`
/// only. The standard deviation's gradient is infinite where all members agree: use this for
/// target values, and plain means for gradients (as the spec does).
pub fn aggregate(q: &Tensor, how: Aggregate, rho: f64) -> Result<Tensor> {
    ensure!(
        q.rank() >= 1,
        "aggregate: values need a member axis, got a scalar"
    );
    let r = match how {
        Aggregate::Mean => q.mean(0),
        Aggregate::Min => q.min(0),
        Aggregate::MeanStd => {
            let mean = q.mean_keepdim(0).ctx("ensemble mean")?;
            let var = q
                .broadcast_sub(&mean)
                .and_then(|d| d.sqr())
                .and_then(|d| d.mean(0))
                .ctx("ensemble variance")?;
            mean.squeeze(0).and_then(|m| m - (var.sqrt()? * rho)?)
        }
    };
    r.ctx("aggregating ensemble values")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{normal, seeded};
    use candle_core::Device;

    fn cfg(ln: bool, act: Activation) -> MlpConfig {
        MlpConfig::new(5, &[7, 6], 3)
            .with_layer_norm(ln)
            .with_activation(act)
    }

    fn vec_f64(t: &Tensor) -> Vec<f64> {
        t.to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    fn close(a: &[f64], b: &[f64], tol: f64, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            let scale = 1.0f64.max(x.abs()).max(y.abs());
            assert!((x - y).abs() <= tol * scale, "{what}[{i}]: {x} vs {y}");
        }
    }

    /// ⟨c, f(x)⟩ evaluated in f64.
    fn objective(w: &MlpWeights, x: &Tensor, c: &Tensor) -> f64 {
        w.forward(x)
            .unwrap()
            .mul(c)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    /// Central finite differences of ⟨c, f(x)⟩ with respect to the input.
    fn fd_input(w: &MlpWeights, x: &Tensor, c: &Tensor) -> Vec<f64> {
        let xv = vec_f64(x);
        let eps = 1e-6;
        (0..xv.len())
            .map(|i| {
                let mut p = xv.clone();
                p[i] += eps;
                let mut m = xv.clone();
                m[i] -= eps;
                let tp = Tensor::from_vec(p, x.dims(), x.device()).unwrap();
                let tm = Tensor::from_vec(m, x.dims(), x.device()).unwrap();
                (objective(w, &tp, c) - objective(w, &tm, c)) / (2.0 * eps)
            })
            .collect()
    }

    fn setup(
        ln: bool,
        act: Activation,
        members: Option<usize>,
        seed: u64,
    ) -> (ParamStore, Mlp, Tensor, Tensor) {
        let dev = Device::Cpu;
        let mut rng = seeded(seed);
        let mut store = ParamStore::new(DType::F64, &dev).unwrap();
        let c = cfg(ln, act);
        let mlp = match members {
            None => Mlp::new(&mut store, "f", &c, &mut rng).unwrap(),
            Some(e) => Mlp::new_ensemble(&mut store, "f", &c, e, &mut rng).unwrap(),
        };
        // Move LayerNorm parameters off their trivial start so their gradients are exercised.
        for (name, v) in store.iter() {
            if name.contains("ln_") {
                let n = normal(&mut rng, v.dims(), DType::F64, &dev).unwrap();
                v.set(&(v.as_tensor() + (n * 0.3).unwrap()).unwrap())
                    .unwrap();
            }
        }
        let x = normal(&mut rng, (4, 5), DType::F64, &dev).unwrap();
        let out = match members {
            None => vec![4, 3],
            Some(e) => vec![e, 4, 3],
        };
        let c = normal(&mut rng, out, DType::F64, &dev).unwrap();
        (store, mlp, x, c)
    }

    #[test]
    fn input_gradient_matches_finite_differences() {
        for (ln, act) in [
            (false, Activation::Gelu),
            (true, Activation::Gelu),
            (true, Activation::Relu),
        ] {
            let (_s, mlp, x, c) = setup(ln, act, None, 3);
            let fd = fd_input(&mlp.detached(), &x, &c);
            let auto = vec_f64(&input_grad_autograd(&mlp.weights(), &x, &c).unwrap());
            let (_, manual) = mlp.detached().vjp(&x, &c).unwrap();
            close(
                &auto,
                &fd,
                1e-7,
                &format!("autograd vs fd (ln {ln}, {act:?})"),
            );
            close(
                &vec_f64(&manual),
                &fd,
                1e-7,
                &format!("manual vjp vs fd (ln {ln}, {act:?})"),
            );
        }
    }

    /// Central differences of [`objective`] with respect to every element of `var`.
    fn fd_param_grad(var: &Var, mlp: &Mlp, x: &Tensor, c: &Tensor, eps: f64) -> Vec<f64> {
        let base = vec_f64(var.as_tensor());
        let mut fd = Vec::with_capacity(base.len());
        for i in 0..base.len() {
            let at = |delta: f64| {
                let mut p = base.clone();
                p[i] += delta;
                var.set(&Tensor::from_vec(p, var.dims(), &Device::Cpu).unwrap())
                    .unwrap();
                objective(&mlp.detached(), x, c)
            };
            fd.push((at(eps) - at(-eps)) / (2.0 * eps));
        }
        var.set(&Tensor::from_vec(base, var.dims(), &Device::Cpu).unwrap())
            .unwrap();
        fd
    }

    #[test]
    fn parameter_gradients_match_finite_differences() {
        for (ln, act) in [(false, Activation::Gelu), (true, Activation::Gelu)] {
            let (store, mlp, x, c) = setup(ln, act, None, 5);
            let loss = mlp.forward(&x).unwrap().mul(&c).unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            let eps = 1e-6;
            for (name, var) in store.iter() {
                let g = vec_f64(grads.get(var.as_tensor()).unwrap());
                let fd = fd_param_grad(var, &mlp, &x, &c, eps);
                close(&g, &fd, 1e-7, &format!("d/d{name} (ln {ln})"));
            }
        }
    }

    /// The hand-written parameter backward against finite differences (and so against the
    /// autograd gradients above), for both nonlinearities with and without LayerNorm; a stacked
    /// tape of two passes gives the sum of their gradients.
    #[test]
    fn hand_written_parameter_backward_matches_finite_differences() {
        for (ln, act) in [
            (false, Activation::Gelu),
            (true, Activation::Gelu),
            (false, Activation::Relu),
            (true, Activation::Relu),
        ] {
            let (store, mlp, x, c) = setup(ln, act, None, 11);
            let (y, tape) = mlp.detached().forward_taped(&x).unwrap();
            close(
                &vec_f64(&y),
                &vec_f64(&mlp.detached().forward(&x).unwrap()),
                0.0,
                "taped forward = forward",
            );
            let mut grads = GradStore::default();
            let layer_grads = mlp.detached().backward(&tape, &c).unwrap();
            mlp.insert_grads(&mut grads, layer_grads).unwrap();
            let eps = 1e-6;
            for (name, var) in store.iter() {
                let g = vec_f64(grads.get(var.as_tensor()).unwrap());
                let fd = fd_param_grad(var, &mlp, &x, &c, eps);
                close(&g, &fd, 1e-7, &format!("d/d{name} (ln {ln}, {act:?})"));
            }
            // two passes stacked = the sum of the two passes' gradients
            let x2 = (&x * 0.5).unwrap();
            let (_, tape2) = mlp.detached().forward_taped(&x2).unwrap();
            let stacked = Tape::stack(&[&tape, &tape2]).unwrap();
            let c2 = Tensor::cat(&[&c, &c], 0).unwrap();
            let both = mlp.detached().backward(&stacked, &c2).unwrap();
            let one = mlp.detached().backward(&tape, &c).unwrap();
            let two = mlp.detached().backward(&tape2, &c).unwrap();
            for ((b, o), t) in both.iter().zip(&one).zip(&two) {
                let sum = (&o.w + &t.w).unwrap();
                close(
                    &vec_f64(&b.w),
                    &vec_f64(&sum),
                    1e-12,
                    "stacked weight grads",
                );
                let sum = (&o.b + &t.b).unwrap();
                close(&vec_f64(&b.b), &vec_f64(&sum), 1e-12, "stacked bias grads");
            }
        }
        // ensembles (shared input, LayerNorm): the same gradients as candle's autograd
        for ln in [false, true] {
            let (store, ens, x, c) = setup(ln, Activation::Gelu, Some(3), 12);
            let auto = ens
                .forward(&x)
                .unwrap()
                .mul(&c)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let (_, tape) = ens.detached().forward_taped(&x).unwrap();
            let mut grads = GradStore::default();
            let layer_grads = ens.detached().backward(&tape, &c).unwrap();
            ens.insert_grads(&mut grads, layer_grads).unwrap();
            for (name, var) in store.iter() {
                let a = vec_f64(auto.get(var.as_tensor()).unwrap());
                let o = vec_f64(grads.get(var.as_tensor()).unwrap());
                close(&o, &a, 1e-12, &format!("ensemble d/d{name} (ln {ln})"));
            }
        }
        // wrong cotangents are errors
        let (_, mlp, x, c) = setup(false, Activation::Gelu, None, 1);
        let (_, tape) = mlp.detached().forward_taped(&x).unwrap();
        assert!(mlp.detached().backward(&tape, &c.t().unwrap()).is_err());
    }

    #[test]
    fn layer_norm_slow_gradient_matches_finite_differences() {
        let dev = Device::Cpu;
        let mut rng = seeded(11);
        let x = normal(&mut rng, (3, 6), DType::F64, &dev).unwrap();
        let s = normal(&mut rng, 6, DType::F64, &dev).unwrap();
        let b = normal(&mut rng, 6, DType::F64, &dev).unwrap();
        let c = normal(&mut rng, (3, 6), DType::F64, &dev).unwrap();
        let f = |x: &Tensor| -> f64 {
            candle_nn::ops::layer_norm_slow(x, &s, &b, LAYER_NORM_EPS)
                .unwrap()
                .mul(&c)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar()
                .unwrap()
        };
        let xv = Var::from_tensor(&x).unwrap();
        let y = candle_nn::ops::layer_norm_slow(xv.as_tensor(), &s, &b, LAYER_NORM_EPS).unwrap();
        let g = vec_f64(
            y.mul(&c)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap()
                .get(xv.as_tensor())
                .unwrap(),
        );
        let base = vec_f64(&x);
        let eps = 1e-6;
        let fd: Vec<f64> = (0..base.len())
            .map(|i| {
                let mut p = base.clone();
                p[i] += eps;
                let mut m = base.clone();
                m[i] -= eps;
                (f(&Tensor::from_vec(p, (3, 6), &dev).unwrap())
                    - f(&Tensor::from_vec(m, (3, 6), &dev).unwrap()))
                    / (2.0 * eps)
            })
            .collect();
        close(&g, &fd, 1e-7, "layer_norm_slow autograd vs fd");
        // The hand-written backward agrees too, and its forward is bitwise the same.
        let (yt, xhat, inv) = norm::layer_norm_taped(&x, &s, &b).unwrap();
        assert_eq!(
            vec_f64(&yt),
            vec_f64(&candle_nn::ops::layer_norm_slow(&x, &s, &b, LAYER_NORM_EPS).unwrap())
        );
        let gm = vec_f64(&norm::layer_norm_backward(&c, &xhat, &inv, &s).unwrap());
        close(&gm, &fd, 1e-7, "layer norm manual backward vs fd");
    }

    #[test]
    fn detached_vjp_equals_tracked_autograd_and_computes_no_weight_gradients() {
        let dev = Device::Cpu;
        let mut rng = seeded(17);
        let mut store = ParamStore::cpu_f32();
        let mlp = Mlp::new(
            &mut store,
            "q",
            &MlpConfig::new(11, &[32, 32], 1).with_layer_norm(true),
            &mut rng,
        )
        .unwrap();
        let x = normal(&mut rng, (64, 11), DType::F32, &dev).unwrap();
        let c = normal(&mut rng, (64, 1), DType::F32, &dev).unwrap();
        let tracked = input_grad_autograd(&mlp.weights(), &x, &c).unwrap();
        let (y, manual) = mlp.detached().vjp(&x, &c).unwrap();
        close(
            &vec_f64(&manual),
            &vec_f64(&tracked),
            1e-5,
            "manual (detached) vs autograd (tracked)",
        );
        assert_eq!(
            vec_f64(&y),
            vec_f64(&mlp.forward(&x).unwrap()),
            "vjp's forward values"
        );
        // Nothing computed from detached weights reaches a parameter.
        let loss = mlp.detached().forward(&x).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        for (name, v) in store.iter() {
            assert!(grads.get(v.as_tensor()).is_none(), "{name} got a gradient");
        }
        let grads = manual.sum_all().unwrap().backward().unwrap();
        for (name, v) in store.iter() {
            assert!(
                grads.get(v.as_tensor()).is_none(),
                "{name} reached from the manual vjp"
            );
        }
    }

    #[test]
    fn ensemble_members_match_single_networks_and_shared_input_grads_sum() {
        let (store, mlp, x, c) = setup(true, Activation::Gelu, Some(3), 23);
        assert_eq!(store.get("f.0.weight").unwrap().dims(), &[3, 5, 7]);
        let w = mlp.detached();
        let y = w.forward(&x).unwrap();
        assert_eq!(y.dims(), &[3, 4, 3]);
        let mut grad_sum = vec![0.0; 20];
        for e in 0..3 {
            let m = w.member(e).unwrap();
            let ye = m.forward(&x).unwrap();
            close(
                &vec_f64(&y.get(e).unwrap()),
                &vec_f64(&ye),
                1e-12,
                "member forward",
            );
            let (_, ge) = m.vjp(&x, &c.get(e).unwrap()).unwrap();
            for (s, g) in grad_sum.iter_mut().zip(vec_f64(&ge)) {
                *s += g;
            }
        }
        let (_, g) = w.vjp(&x, &c).unwrap();
        assert_eq!(g.dims(), &[4, 5]);
        close(
            &vec_f64(&g),
            &grad_sum,
            1e-12,
            "ensemble input grad = sum of members",
        );
        close(
            &vec_f64(&g),
            &fd_input(&w, &x, &c),
            1e-7,
            "ensemble input grad vs fd",
        );
        // A per-member input [E, B, in] is accepted too.
        let xe = Tensor::stack(&[&x, &x, &x], 0).unwrap();
        close(
            &vec_f64(&w.forward(&xe).unwrap()),
            &vec_f64(&y),
            1e-12,
            "per-member input",
        );
        assert!(w
            .forward(&Tensor::zeros((2, 4, 5), DType::F64, &Device::Cpu).unwrap())
            .is_err());
    }

    #[test]
    fn init_is_seeded_and_follows_the_scheme() {
        let c = MlpConfig::new(100, &[300], 1);
        let mk = |seed, init| {
            let mut s = ParamStore::cpu_f32();
            Mlp::new(&mut s, "n", &c.clone().with_init(init), &mut seeded(seed)).unwrap();
            s
        };
        let a = mk(1, Init::GlorotUniform);
        let b = mk(1, Init::GlorotUniform);
        let d = mk(2, Init::GlorotUniform);
        let wa = vec_f64(a.get("n.0.weight").unwrap().as_tensor());
        assert_eq!(wa, vec_f64(b.get("n.0.weight").unwrap().as_tensor()));
        assert_ne!(wa, vec_f64(d.get("n.0.weight").unwrap().as_tensor()));
        let bound = (6.0f64 / 400.0).sqrt();
        let max = wa.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(
            max <= bound && max > 0.95 * bound,
            "glorot bound {bound}, max {max}"
        );
        let var = wa.iter().map(|v| v * v).sum::<f64>() / wa.len() as f64;
        assert!(
            (var / (bound * bound / 3.0) - 1.0).abs() < 0.05,
            "uniform variance"
        );
        assert!(vec_f64(a.get("n.0.bias").unwrap().as_tensor())
            .iter()
            .all(|&v| v == 0.0));
        let t = mk(1, Init::TorchDefault);
        let bt = vec_f64(t.get("n.0.bias").unwrap().as_tensor());
        assert!(bt.iter().all(|v| v.abs() <= 0.1) && bt.iter().any(|&v| v != 0.0));
    }

    #[test]
    fn bind_follows_another_store() {
        let mut store = ParamStore::cpu_f32();
        let mlp = Mlp::new(&mut store, "v", &MlpConfig::new(3, &[8], 2), &mut seeded(4)).unwrap();
        let target = store.deep_copy().unwrap();
        let tmlp = mlp.bind(&target).unwrap();
        let x = Tensor::ones((2, 3), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(
            vec_f64(&mlp.forward(&x).unwrap()),
            vec_f64(&tmlp.forward(&x).unwrap())
        );
        let w = store.get("v.1.bias").unwrap();
        w.set(&(w.as_tensor() + 1.0).unwrap()).unwrap();
        assert_ne!(
            vec_f64(&mlp.forward(&x).unwrap()),
            vec_f64(&tmlp.forward(&x).unwrap())
        );
        assert!(mlp.bind(&ParamStore::cpu_f32()).is_err());
    }

    #[test]
    fn bad_inputs_are_errors() {
        let mut store = ParamStore::cpu_f32();
        let mlp = Mlp::new(&mut store, "v", &MlpConfig::new(3, &[8], 2), &mut seeded(4)).unwrap();
        let dev = Device::Cpu;
        assert!(mlp
            .forward(&Tensor::zeros((2, 4), DType::F32, &dev).unwrap())
            .is_err());
        assert!(mlp
            .forward(&Tensor::zeros((2, 3), DType::F64, &dev).unwrap())
            .is_err());
        assert!(mlp
            .forward(&Tensor::zeros(3, DType::F32, &dev).unwrap())
            .is_err());
        let x = Tensor::zeros((2, 3), DType::F32, &dev).unwrap();
        assert!(mlp
            .detached()
            .vjp(&x, &Tensor::zeros((2, 3), DType::F32, &dev).unwrap())
            .is_err());
        assert!(Mlp::new(&mut store, "w", &MlpConfig::new(3, &[0], 2), &mut seeded(4)).is_err());
        assert!(Mlp::new(&mut store, "v", &MlpConfig::new(3, &[8], 2), &mut seeded(4)).is_err());
        assert!(mlp.detached().member(0).is_err());
        // a size beyond the parameter budget is refused before anything is allocated
        let huge = MlpConfig::new(11, &[8192; 16], 1);
        assert!(huge.num_params() > MAX_PARAMS);
        match Mlp::new_ensemble(&mut store, "q", &huge, 64, &mut seeded(4)) {
            Err(e) => assert!(e.to_string().contains("at most"), "{e}"),
            Ok(_) => panic!("a 64 × 8192×16 ensemble was built"),
        }
        assert!(Mlp::new_ensemble(
            &mut store,
            "q",
            &MlpConfig::new(11, &[4096; 4], 1),
            10,
            &mut seeded(4)
        )
        .is_err());
    }

    #[test]
    fn parameter_count_matches_the_store() {
        for ln in [false, true] {
            let cfg = MlpConfig::new(12, &[32, 16], 2).with_layer_norm(ln);
            let mut store = ParamStore::cpu_f32();
            Mlp::new_ensemble(&mut store, "q", &cfg, 3, &mut seeded(1)).unwrap();
            assert_eq!(store.num_elements(), 3 * cfg.num_params(), "ln {ln}");
        }
    }

    #[test]
    fn aggregate_modes() {
        let q = Tensor::new(&[[1.0f64, 4.0], [3.0, 0.0]], &Device::Cpu).unwrap();
        assert_eq!(
            vec_f64(&aggregate(&q, Aggregate::Mean, 0.5).unwrap()),
            vec![2.0, 2.0]
        );
        assert_eq!(
            vec_f64(&aggregate(&q, Aggregate::Min, 0.5).unwrap()),
            vec![1.0, 0.0]
        );
        // population std: 1 and 2
        assert_eq!(
            vec_f64(&aggregate(&q, Aggregate::MeanStd, 0.5).unwrap()),
            vec![1.5, 1.0]
        );
        assert_eq!(
            vec_f64(&aggregate(&q, Aggregate::MeanStd, 0.0).unwrap()),
            vec![2.0, 2.0]
        );
        assert_eq!("mean-std".parse::<Aggregate>().unwrap(), Aggregate::MeanStd);
        assert!("max".parse::<Aggregate>().is_err());
        let s: Aggregate = serde_json::from_str("\"min\"").unwrap();
        assert_eq!(s, Aggregate::Min);
    }

    #[test]
    fn flops_count() {
        assert_eq!(
            MlpConfig::new(12, &[256, 256, 256], 2).flops_per_row(),
            2 * (12 * 256 + 2 * 256 * 256 + 256 * 2)
        );
    }
}

#[cfg(test)]
mod bench {
    use super::*;
    use crate::rng::{normal, seeded};
    use candle_core::Device;
    use std::time::Instant;

    fn time<F: FnMut()>(label: &str, reps: usize, mut f: F) -> f64 {
        f();
        let t = Instant::now();
        for _ in 0..reps {
            f();
        }
        let ms = t.elapsed().as_secs_f64() * 1e3 / reps as f64;
        eprintln!("{label:<48} {ms:8.2} ms");
        ms
    }

    /// Cost of the pieces of spec §8 at K·B = 2560 rows, 256×3 (run with `--ignored --nocapture`).
    #[test]
    #[ignore]
    fn bench_mlp_passes() {
        let dev = Device::Cpu;
        let mut rng = seeded(1);
        let mut store = ParamStore::cpu_f32();
        let cfg = MlpConfig::new(12, &[256, 256, 256], 2);
        let mlp = Mlp::new(&mut store, "v", &cfg, &mut rng).unwrap();
        let rows = 2560;
        let x = normal(&mut rng, (rows, 12), DType::F32, &dev).unwrap();
        let c = normal(&mut rng, (rows, 2), DType::F32, &dev).unwrap();
        let f = cfg.flops_per_row() as f64 * rows as f64;
        let fwd = time("forward (detached)", 10, || {
            mlp.detached().forward(&x).unwrap();
        });
        eprintln!("  → {:.1} GFLOP/s", f / fwd / 1e6);
        time("forward + param backward (tracked)", 5, || {
            mlp.forward(&x)
                .unwrap()
                .mul(&c)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
        });
        time("input grad, autograd on detached weights", 5, || {
            input_grad_autograd(&mlp.detached(), &x, &c).unwrap();
        });
        time("input grad, hand-written vjp", 5, || {
            mlp.detached().vjp(&x, &c).unwrap();
        });
        let z = normal(&mut rng, (rows, 256), DType::F32, &dev).unwrap();
        time("gelu (fused, ours)", 20, || {
            ops::gelu(&z).unwrap();
        });
        time("gelu backward (fused, ours)", 20, || {
            ops::gelu_backward(&z, &z).unwrap();
        });
        time("candle gelu forward+backward", 10, || {
            let v = Var::from_tensor(&z).unwrap();
            v.as_tensor()
                .gelu()
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
        });
        time("ours gelu forward+backward", 10, || {
            let v = Var::from_tensor(&z).unwrap();
            ops::gelu(v.as_tensor())
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
        });
        let w = normal(&mut rng, (256, 256), DType::F32, &dev).unwrap();
        let mm = time("matmul 2560×256·256×256", 20, || {
            z.matmul(&w).unwrap();
        });
        eprintln!("  → {:.1} GFLOP/s", 2.0 * 2560.0 * 256.0 * 256.0 / mm / 1e6);
    }
}
