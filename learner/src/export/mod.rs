//! Export of a trained agent's deterministic policy: the description every algorithm gives of it
//! ([`ExportedPolicy`]), its ONNX graph ([`onnx`]), and the export of a run directory's
//! checkpoint with the file's metadata ([`run`]: what `gyro-server export` and the learner
//! service call).
//!
//! The description is plain data — layer widths, activations, f32 weights, LayerNorm γ/β, the
//! head, the observation encoding — so a writer needs no tensors and no algorithm: an algorithm
//! says what it computes ([`crate::algo::Algorithm::exported_policy`]), a writer turns that into a
//! file. Three shapes cover every algorithm of the registry:
//!
//! | [`PolicyGraph`] | a = … | algorithms |
//! |---|---|---|
//! | [`PolicyGraph::Mlp`] | head(MLP(s)), head tanh (TD3, TD3+BC), tanh of the mean half (SAC, ParPI) or clip; anchored: head(MLP(s) − MLP(s₀)) | td3, td3bc, sac, parpi |
//! | [`PolicyGraph::NoiseConditioned`] | clip(MLP([s; z]), −1, 1) | fql |
//! | [`PolicyGraph::EulerFlow`] | clip(x_K), x_{k+1} = x_k + h·v([s; x_k; τ_k]), x₀ the noise | bc, qam, trqam |
//!
//! s is the agent's feature encoding of the simulator's observation ([`Observation`]); the
//! exported graph takes the raw observation and encodes it itself. The noise of the last two
//! (z, x₀) is 0 for the deterministic policy, which is what the evaluation protocol runs.
//!
//! [`ExportedPolicy::evaluate`] computes the description in plain f32, operation for operation
//! as the ONNX graph does: the exporter checks the description against the native policy with
//! it before writing anything, and so can a reader of the file's embedded test vectors.

pub mod onnx;
pub mod run;
#[cfg(test)]
mod tests;

use gyro_sim::{ACT_DIM, OBS_DIM};
use rand::Rng;

use crate::error::{ensure, invalid, Context, Result};
use crate::features::Observation;
use crate::nn::{Activation, MlpWeights, LAYER_NORM_EPS};

pub use onnx::{to_onnx, NoiseInput, IR_VERSION, OPSET};
pub use run::{onnx_for_algorithm, onnx_for_run, ExportInfo, ExportOptions, OnnxExport};

/// The most Euler steps an exported flow may have (the graph is unrolled, one block per step).
pub const MAX_FLOW_STEPS: usize = 1000;

/// LayerNorm after a hidden layer's activation: y = (x − mean) / √(var + eps) · γ + β.
#[derive(Clone, Debug, PartialEq)]
pub struct LayerNorm {
    pub scale: Vec<f32>,
    pub bias: Vec<f32>,
}

/// One linear layer, y = x·W + b, with W `[inputs, outputs]` row-major (rows are inputs, the
/// layout of [`crate::nn`]), and for hidden layers the LayerNorm that follows the activation.
#[derive(Clone, Debug, PartialEq)]
pub struct Dense {
    pub inputs: usize,
    pub outputs: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub layer_norm: Option<LayerNorm>,
}

/// An MLP: hidden layers `linear → activation → LayerNorm (optional)`, then a linear output.
#[derive(Clone, Debug, PartialEq)]
pub struct Network {
    pub activation: Activation,
    pub layers: Vec<Dense>,
}

/// What turns an MLP's output into an action.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Head {
    /// tanh of every output (a deterministic tanh actor).
    Tanh,
    /// tanh of the first [`ACT_DIM`] outputs, the mean μ of a tanh-Gaussian whose other outputs
    /// are log σ.
    TanhOfMean,
    /// clip(·, −1, 1).
    Clip,
}

/// The computation of a deterministic policy from the encoded observation s (see the module
/// documentation's table).
#[derive(Clone, Debug, PartialEq)]
pub enum PolicyGraph {
    /// a = head(MLP(s)); with an anchor, a = head(MLP(s) − MLP(s₀)) where s₀ is s with the
    /// anchor's (feature index, value) pairs set (an equilibrium,
    /// [`crate::features::ERRORS_EQUILIBRIUM`]), so that the action there is exactly 0.
    Mlp {
        net: Network,
        head: Head,
        anchor: Option<Vec<(usize, f32)>>,
    },
    /// a = clip(MLP([s; z]), −1, 1) with the noise z (0: the deterministic policy).
    NoiseConditioned { net: Network },
    /// a = clip(x_K, −1, 1): x_{k+1} = x_k + h·v(s, x_k, τ_k), v = MLP([s; x; τ]), h = 1/K,
    /// τ_k = k·h, from the noise x₀ (0: the deterministic policy).
    EulerFlow { velocity: Network, steps: usize },
}

/// A deterministic policy as data: the observation features it sees and its computation.
#[derive(Clone, Debug, PartialEq)]
pub struct ExportedPolicy {
    pub observation: Observation,
    pub graph: PolicyGraph,
}

fn to_vec(t: &candle_core::Tensor, what: &str) -> Result<Vec<f32>> {
    t.to_dtype(candle_core::DType::F32)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1())
        .ctx(what)
}

impl Network {
    /// The network of a single MLP's weights (not an ensemble).
    pub fn from_weights(weights: &MlpWeights) -> Result<Network> {
        ensure!(
            weights.members().is_none(),
            "an ensemble of networks is not a policy"
        );
        let mut inputs = weights.input_dim();
        let mut layers = Vec::with_capacity(weights.layers().len());
        for (i, l) in weights.layers().iter().enumerate() {
            let (rows, outputs) = l.w.dims2().with_ctx(|| format!("weight of layer {i}"))?;
            ensure!(
                rows == inputs,
                "layer {i} takes {rows} inputs after a layer of {inputs} outputs"
            );
            let layer_norm = match &l.ln {
                Some((scale, bias)) => Some(LayerNorm {
                    scale: to_vec(scale, "LayerNorm scale")?,
                    bias: to_vec(bias, "LayerNorm bias")?,
                }),
                None => None,
            };
            layers.push(Dense {
                inputs,
                outputs,
                weight: to_vec(&l.w, "weight")?,
                bias: to_vec(&l.b, "bias")?,
                layer_norm,
            });
            inputs = outputs;
        }
        let net = Network {
            activation: weights.activation(),
            layers,
        };
        net.validate()?;
        Ok(net)
    }

    pub fn input_dim(&self) -> usize {
        self.layers.first().map_or(0, |l| l.inputs)
    }

    pub fn output_dim(&self) -> usize {
        self.layers.last().map_or(0, |l| l.outputs)
    }

    /// Every width from input to output.
    pub fn widths(&self) -> Vec<usize> {
        let mut w = vec![self.input_dim()];
        w.extend(self.layers.iter().map(|l| l.outputs));
        w
    }

    /// Shapes that chain, weights of the sizes they claim, every value finite (a diverged run's
    /// NaN weights are refused here rather than written into a file).
    pub fn validate(&self) -> Result<()> {
        ensure!(!self.layers.is_empty(), "a network has at least one layer");
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            ensure!(
                l.inputs > 0 && l.outputs > 0,
                "layer {i} has no inputs or outputs"
            );
            if i > 0 {
                ensure!(
                    l.inputs == self.layers[i - 1].outputs,
                    "layer {i} takes {} inputs after a layer of {} outputs",
                    l.inputs,
                    self.layers[i - 1].outputs
                );
            }
            ensure!(
                l.weight.len() == l.inputs * l.outputs && l.bias.len() == l.outputs,
                "layer {i} ({}→{}) has {} weights and {} biases",
                l.inputs,
                l.outputs,
                l.weight.len(),
                l.bias.len()
            );
            if let Some(ln) = &l.layer_norm {
                ensure!(i < last, "the output layer has no LayerNorm");
                ensure!(
                    ln.scale.len() == l.outputs && ln.bias.len() == l.outputs,
                    "LayerNorm of layer {i} has {} scales and {} biases for {} outputs",
                    ln.scale.len(),
                    ln.bias.len(),
                    l.outputs
                );
            }
            let mut values = l.weight.iter().chain(&l.bias).chain(
                l.layer_norm
                    .iter()
                    .flat_map(|n| n.scale.iter().chain(&n.bias)),
            );
            ensure!(
                values.all(|v| v.is_finite()),
                "layer {i} has a weight that is not finite (the run diverged?)"
            );
        }
        Ok(())
    }

    fn describe(&self) -> String {
        let widths: Vec<String> = self.widths().iter().map(usize::to_string).collect();
        let act = match self.activation {
            Activation::Gelu => "GELU",
            Activation::Relu => "ReLU",
        };
        let ln = if self.layers.iter().any(|l| l.layer_norm.is_some()) {
            " + LayerNorm"
        } else {
            ""
        };
        format!("MLP {} {act}{ln}", widths.join("→"))
    }
}

impl PolicyGraph {
    /// Width of the noise input (z, x₀), for the graphs that have one.
    pub fn noise_dim(&self) -> Option<usize> {
        match self {
            PolicyGraph::Mlp { .. } => None,
            PolicyGraph::NoiseConditioned { .. } | PolicyGraph::EulerFlow { .. } => Some(ACT_DIM),
        }
    }

    /// One line for a person: the computation and the network.
    pub fn describe(&self) -> String {
        match self {
            PolicyGraph::Mlp { net, head, anchor } => {
                let head = match head {
                    Head::Tanh => "tanh",
                    Head::TanhOfMean => "tanh of the mean (tanh-Gaussian)",
                    Head::Clip => "clip",
                };
                let anchored = match anchor {
                    Some(_) => ", anchored at rest on the target",
                    None => "",
                };
                format!("{head} of an {}{anchored}", net.describe())
            }
            PolicyGraph::NoiseConditioned { net } => {
                format!(
                    "one-step noise-conditioned policy, clip of an {}",
                    net.describe()
                )
            }
            PolicyGraph::EulerFlow { velocity, steps } => format!(
                "flow policy, {steps} Euler steps of the velocity {}",
                velocity.describe()
            ),
        }
    }
}

impl ExportedPolicy {
    /// A policy on the simulator's observation as it is (algorithms describe themselves so; the
    /// [`crate::features::Encoded`] wrapper sets its encoding).
    pub fn raw(graph: PolicyGraph) -> ExportedPolicy {
        ExportedPolicy {
            observation: Observation::Raw,
            graph,
        }
    }

    /// The shapes a policy of the gyroscope must have: s of [`OBS_DIM`] features, [`ACT_DIM`]
    /// actions, and a sane step count.
    pub fn validate(&self) -> Result<()> {
        let check_io = |net: &Network, inputs: usize, what: &str| -> Result<()> {
            net.validate()?;
            ensure!(
                net.input_dim() == inputs,
                "{what} takes {} inputs, expected {inputs}",
                net.input_dim()
            );
            Ok(())
        };
        match &self.graph {
            PolicyGraph::Mlp { net, head, anchor } => {
                check_io(net, OBS_DIM, "the policy network")?;
                if let Some(anchor) = anchor {
                    crate::features::check_anchor(OBS_DIM, anchor)?;
                }
                let expected = match head {
                    Head::TanhOfMean => 2 * ACT_DIM,
                    Head::Tanh | Head::Clip => ACT_DIM,
                };
                ensure!(
                    net.output_dim() == expected,
                    "the policy network has {} outputs, its head needs {expected}",
                    net.output_dim()
                );
            }
            PolicyGraph::NoiseConditioned { net } => {
                check_io(net, OBS_DIM + ACT_DIM, "the one-step policy")?;
                ensure!(
                    net.output_dim() == ACT_DIM,
                    "the one-step policy has {} outputs, expected {ACT_DIM}",
                    net.output_dim()
                );
            }
            PolicyGraph::EulerFlow { velocity, steps } => {
                check_io(velocity, OBS_DIM + ACT_DIM + 1, "the velocity field")?;
                ensure!(
                    velocity.output_dim() == ACT_DIM,
                    "the velocity field has {} outputs, expected {ACT_DIM}",
                    velocity.output_dim()
                );
                ensure!(
                    (1..=MAX_FLOW_STEPS).contains(steps),
                    "a flow of {steps} steps (1..={MAX_FLOW_STEPS} can be exported)"
                );
            }
        }
        Ok(())
    }

    /// Actions (N × 2) for raw observations (N × 9), computed from the description in plain f32
    /// with the operations of the ONNX graph in its order ([`onnx`]); `noise` (N × 2) is z or x₀,
    /// 0 when absent.
    pub fn evaluate(&self, observations: &[f32], noise: Option<&[f32]>) -> Result<Vec<f32>> {
        self.validate()?;
        ensure!(
            observations.len().is_multiple_of(OBS_DIM),
            "{} observation values are not rows of {OBS_DIM}",
            observations.len()
        );
        let n = observations.len() / OBS_DIM;
        let mut s = observations.to_vec();
        self.observation.encode_in_place(&mut s)?;
        let noise = match (noise, self.graph.noise_dim()) {
            (Some(z), Some(d)) => {
                ensure!(z.len() == n * d, "{} noise values for {n} rows", z.len());
                z.to_vec()
            }
            (None, Some(d)) => vec![0.0; n * d],
            (Some(_), None) => return Err(invalid("this policy has no noise input")),
            (None, None) => vec![],
        };
        Ok(match &self.graph {
            PolicyGraph::Mlp { net, head, anchor } => {
                let mut out = net.forward(&s, n);
                if let Some(anchor) = anchor {
                    let (keep, fixed) = crate::features::anchor_masks(OBS_DIM, anchor);
                    let mut s0 = s.clone();
                    for row in s0.chunks_exact_mut(OBS_DIM) {
                        for ((x, k), f) in row.iter_mut().zip(&keep).zip(&fixed) {
                            *x = *x * k + f;
                        }
                    }
                    for (y, y0) in out.iter_mut().zip(net.forward(&s0, n)) {
                        *y -= y0;
                    }
                }
                let width = net.output_dim();
                out.chunks_exact(width)
                    .flat_map(|row| {
                        row[..ACT_DIM].iter().map(move |&y| match head {
                            Head::Tanh | Head::TanhOfMean => y.tanh(),
                            Head::Clip => y.clamp(-1.0, 1.0),
                        })
                    })
                    .collect()
            }
            PolicyGraph::NoiseConditioned { net } => {
                let input: Vec<f32> = s
                    .chunks_exact(OBS_DIM)
                    .zip(noise.chunks_exact(ACT_DIM))
                    .flat_map(|(s, z)| s.iter().chain(z).copied())
                    .collect();
                net.forward(&input, n)
                    .into_iter()
                    .map(|y| y.clamp(-1.0, 1.0))
                    .collect()
            }
            PolicyGraph::EulerFlow { velocity, steps } => {
                let flow = SplitFlow::new(velocity, *steps);
                let sw = matmul(&s, n, &flow.w_s, OBS_DIM, flow.hidden);
                let mut x = noise;
                for bias in &flow.step_biases {
                    let xw = matmul(&x, n, &flow.w_x, ACT_DIM, flow.hidden);
                    let z: Vec<f32> = sw
                        .iter()
                        .zip(&xw)
                        .enumerate()
                        .map(|(i, (a, b))| (a + b) + bias[i % flow.hidden])
                        .collect();
                    let h = velocity.hidden_and_output(z, n, 0);
                    for (x, v) in x.iter_mut().zip(&h) {
                        *x += v * flow.h;
                    }
                }
                x.into_iter().map(|x| x.clamp(-1.0, 1.0)).collect()
            }
        })
    }
}

/// x `[rows, inputs]` · w `[inputs, outputs]`, accumulated in input order.
fn matmul(x: &[f32], rows: usize, w: &[f32], inputs: usize, outputs: usize) -> Vec<f32> {
    let mut y = vec![0.0f32; rows * outputs];
    for r in 0..rows {
        let xr = &x[r * inputs..(r + 1) * inputs];
        let yr = &mut y[r * outputs..(r + 1) * outputs];
        for (i, &xi) in xr.iter().enumerate() {
            for (yj, wij) in yr.iter_mut().zip(&w[i * outputs..(i + 1) * outputs]) {
                *yj += xi * wij;
            }
        }
    }
    y
}

impl Network {
    /// The network on `rows` inputs.
    fn forward(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let first = &self.layers[0];
        let mut z = matmul(x, rows, &first.weight, first.inputs, first.outputs);
        for (i, v) in z.iter_mut().enumerate() {
            *v += first.bias[i % first.outputs];
        }
        self.hidden_and_output(z, rows, 0)
    }

    /// The rest of the network from layer `from`'s pre-activation `z` (bias included).
    fn hidden_and_output(&self, mut z: Vec<f32>, rows: usize, from: usize) -> Vec<f32> {
        for i in from..self.layers.len() - 1 {
            let l = &self.layers[i];
            for v in z.iter_mut() {
                *v = match self.activation {
                    Activation::Gelu => gelu(*v),
                    Activation::Relu => v.max(0.0),
                };
            }
            if let Some(ln) = &l.layer_norm {
                for row in z.chunks_exact_mut(l.outputs) {
                    layer_norm(row, ln);
                }
            }
            let next = &self.layers[i + 1];
            let mut y = matmul(&z, rows, &next.weight, next.inputs, next.outputs);
            for (j, v) in y.iter_mut().enumerate() {
                *v += next.bias[j % next.outputs];
            }
            z = y;
        }
        z
    }
}

/// The velocity field's first layer split by input (exact in real arithmetic):
/// [s; x; τ]·W + b = s·W_s + x·W_x + (τ·w_τ + b), so s·W_s is computed once per action and τ
/// becomes one bias per step.
pub(crate) struct SplitFlow {
    pub w_s: Vec<f32>,
    pub w_x: Vec<f32>,
    pub step_biases: Vec<Vec<f32>>,
    pub hidden: usize,
    /// The step h = 1/K in f32, as the native sampler multiplies by it.
    pub h: f32,
}

impl SplitFlow {
    pub fn new(velocity: &Network, steps: usize) -> SplitFlow {
        let first = &velocity.layers[0];
        let hidden = first.outputs;
        let rows = |from: usize, to: usize| first.weight[from * hidden..to * hidden].to_vec();
        let w_tau = rows(OBS_DIM + ACT_DIM, OBS_DIM + ACT_DIM + 1);
        let h = 1.0 / steps as f64;
        let step_biases = (0..steps)
            .map(|k| {
                // The native sampler's τ column holds k·h rounded to f32.
                let tau = (k as f64 * h) as f32;
                w_tau
                    .iter()
                    .zip(&first.bias)
                    .map(|(w, b)| tau * w + b)
                    .collect()
            })
            .collect();
        SplitFlow {
            w_s: rows(0, OBS_DIM),
            w_x: rows(OBS_DIM, OBS_DIM + ACT_DIM),
            step_biases,
            hidden,
            h: h as f32,
        }
    }
}

// The evaluator's GELU is `ops`' f32 GELU (its constants are the graph's); a test holds it to
// `ops::gelu` bit for bit.
pub(crate) use crate::ops::{gelu_constants, gelu_f32 as gelu};

/// LayerNorm in the order of `candle_nn::ops::layer_norm_slow` (and of the graph).
fn layer_norm(row: &mut [f32], ln: &LayerNorm) {
    // candle divides by the width as a multiplication by its f32 reciprocal.
    let inv_h = (1.0 / row.len() as f64) as f32;
    let mean = row.iter().sum::<f32>() * inv_h;
    for v in row.iter_mut() {
        *v -= mean;
    }
    let var = row.iter().map(|v| v * v).sum::<f32>() * inv_h;
    let std = (var + LAYER_NORM_EPS).sqrt();
    for ((v, g), b) in row.iter_mut().zip(&ln.scale).zip(&ln.bias) {
        *v = *v / std * g + b;
    }
}

/// `n` valid observations of the simulator (spec/gyroscope.md §4), row-major N × 9: every
/// cos/sin pair on the unit circle, the other entries uniform in [−1, 1].
pub fn sample_observations<R: Rng + ?Sized>(rng: &mut R, n: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(n * OBS_DIM);
    let pi = std::f64::consts::PI;
    let u = |rng: &mut R| 2.0 * rng.random::<f64>() - 1.0;
    for _ in 0..n {
        let (st, ct) = (pi * u(rng)).sin_cos();
        let theta_dot = u(rng);
        let (sp, cp) = (pi * u(rng)).sin_cos();
        let rest = [u(rng), u(rng), u(rng), u(rng)];
        out.extend(
            [
                ct, st, theta_dot, cp, sp, rest[0], rest[1], rest[2], rest[3],
            ]
            .map(|v| v as f32),
        );
    }
    out
}

/// `n` standard normal values (noise inputs: x₀, z), as f32.
pub fn sample_noise<R: Rng + ?Sized>(rng: &mut R, n: usize) -> Vec<f32> {
    (0..n)
        .map(|_| rng.sample::<f64, _>(rand_distr::StandardNormal) as f32)
        .collect()
}
