//! An [`ExportedPolicy`] as an ONNX model (opset [`OPSET`], IR version [`IR_VERSION`]), written
//! with the protobuf messages of the `onnx-protobuf` crate.
//!
//! # The graph
//! - Input `observation`: float `[N, 9]`, the simulator's raw observation (spec/gyroscope.md §4),
//!   N symbolic. The agent's feature encoding is the graph's first block: for `errors`, the
//!   tracking errors' cosines and sines from cos θ, sin θ, π·o₆ (and φ's), in double precision
//!   as the native encoding computes them, then rounded to float.
//! - Input `noise` (flow policies and FQL only): float `[·, 2]`, x₀ of the flow or z of FQL.
//!   With [`NoiseInput::Optional`] it is a graph input that also has an initializer of zeros
//!   `[1, 2]`, broadcast to `[N, 2]`: the ONNX way to give an input a default. onnxruntime lets a
//!   caller feed it (`[N, 2]`, or `[1, 2]` for one x₀ for every row) and uses 0 — the
//!   deterministic policy — when it is not fed. Runtimes that fold initializers into constants
//!   (tract does) always use 0; for them [`NoiseInput::Required`] makes it a plain `[N, 2]` input.
//! - Output `action`: float `[N, 2]` in [−1, 1] (volts = 10·action).
//! - An anchored MLP policy runs its network once over the 2N rows [s; s₀] (s₀: the features
//!   with the equilibrium's fixed, by a Mul and an Add) and subtracts the halves before its head.
//!
//! Only operators that onnxruntime and tract both implement at opset 17 are used: MatMul, Add,
//! Sub, Mul, Div, Relu, Tanh, Clip, Cos, Sin, Sqrt, ReduceMean, Cast, Slice, Concat, Shape,
//! Reshape and Expand. GELU is written out as the native f32 kernel computes it (the tanh form with Eigen's
//! rational tanh, [`super::gelu`], in the same grouping) so that every runtime computes the
//! function the agent was trained and evaluated with, not its own tanh — up to rounding: each of
//! the kernel's fused multiply-adds is a Mul and an Add here. LayerNorm is written out in the order of candle's
//! `layer_norm_slow` (LayerNormalization itself is opset 17's newest operator; the composition
//! needs nothing new from a runtime). The flow is unrolled, K blocks, with the velocity field's
//! first layer split by input ([`super::SplitFlow`]). Every tensor is float except the double
//! block of the encoding; weights are initializers.

use std::collections::HashMap;

use gyro_sim::{ACT_DIM, OBS_DIM};
use onnx_protobuf::attribute_proto::AttributeType;
use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::tensor_shape_proto::{dimension, Dimension};
use onnx_protobuf::{
    type_proto, AttributeProto, GraphProto, Message, ModelProto, NodeProto, OperatorSetIdProto,
    StringStringEntryProto, TensorProto, TensorShapeProto, TypeProto, ValueInfoProto,
};
use serde::{Deserialize, Serialize};

use super::{gelu_constants, Dense, ExportedPolicy, Head, Network, PolicyGraph, SplitFlow};
use crate::error::{invalid, Result};
use crate::features::{Observation, FINE_ERROR_SCALE};
use crate::nn::{Activation, LAYER_NORM_EPS};

/// The ONNX operator set: supported by onnxruntime ≥ 1.12 and by tract.
pub const OPSET: i64 = 17;
/// The IR version opset 17 came with (ONNX 1.12).
pub const IR_VERSION: i64 = 8;
/// Graph input: the raw observation `[N, 9]`.
pub const OBSERVATION_INPUT: &str = "observation";
/// Graph input of the policies with latent noise: `[N, 2]` (or `[1, 2]` with a default).
pub const NOISE_INPUT: &str = "noise";
/// Graph output: the action `[N, 2]`.
pub const ACTION_OUTPUT: &str = "action";
/// The symbolic batch dimension.
const BATCH: &str = "N";

/// How the `noise` input of the policies with latent noise is declared (see the module
/// documentation).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NoiseInput {
    /// An input with a zero initializer: optional where the runtime honours that (onnxruntime).
    #[default]
    Optional,
    /// A required `[N, 2]` input.
    Required,
}

impl NoiseInput {
    pub const NAMES: &'static str = "optional, required";

    pub fn parse(value: &str) -> Result<NoiseInput> {
        match value {
            "optional" => Ok(NoiseInput::Optional),
            "required" => Ok(NoiseInput::Required),
            other => Err(invalid(format!(
                "noise input `{other}` is not one of {}",
                NoiseInput::NAMES
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            NoiseInput::Optional => "optional",
            NoiseInput::Required => "required",
        }
    }
}

/// The ONNX model of `policy`: its graph, `metadata` as the model's `metadata_props`, and
/// `model_version` (the update count), serialized.
pub fn to_onnx(
    policy: &ExportedPolicy,
    noise: NoiseInput,
    metadata: &[(String, String)],
    model_version: i64,
    doc: &str,
) -> Result<Vec<u8>> {
    policy.validate()?;
    let mut g = Builder::default();
    let features = g.features(OBSERVATION_INPUT, policy.observation);
    let mut inputs = vec![value_info(
        OBSERVATION_INPUT,
        DataType::FLOAT,
        &[None, Some(OBS_DIM)],
    )];
    let x0 = policy.graph.noise_dim().map(|d| match noise {
        NoiseInput::Required => {
            inputs.push(value_info(NOISE_INPUT, DataType::FLOAT, &[None, Some(d)]));
            NOISE_INPUT.to_string()
        }
        NoiseInput::Optional => {
            let mut info = value_info(NOISE_INPUT, DataType::FLOAT, &[None, Some(d)]);
            // Its own symbol: the default is one row, broadcast to N.
            set_dims(&mut info, &[Err("noise_rows"), Ok(d as i64)]);
            inputs.push(info);
            g.initializers
                .push(f32_tensor(NOISE_INPUT, &[1, d as i64], &vec![0.0; d]));
            let shape = g.op("Shape", &[OBSERVATION_INPUT], vec![], "obs_shape");
            let rows = g.slice(&shape, 0, 0, 1);
            let width = g.i64s(&[d as i64]);
            let target = g.op(
                "Concat",
                &[&rows, &width],
                vec![attr_int("axis", 0)],
                "shape",
            );
            g.op("Expand", &[NOISE_INPUT, &target], vec![], "x0")
        }
    });
    let action = match &policy.graph {
        PolicyGraph::Mlp { net, head, anchor } => {
            let y = match anchor {
                None => g.network(&features, net),
                Some(anchor) => g.anchored_network(&features, net, anchor),
            };
            match head {
                Head::Tanh => g.op("Tanh", &[&y], vec![], "tanh"),
                Head::TanhOfMean => {
                    let mu = g.slice(&y, 1, 0, ACT_DIM as i64);
                    g.op("Tanh", &[&mu], vec![], "tanh")
                }
                Head::Clip => g.clip(&y),
            }
        }
        PolicyGraph::NoiseConditioned { net } => {
            let z = x0.ok_or_else(|| invalid("a noise-conditioned policy without noise"))?;
            let input = g.op("Concat", &[&features, &z], vec![attr_int("axis", 1)], "sz");
            let y = g.network(&input, net);
            g.clip(&y)
        }
        PolicyGraph::EulerFlow { velocity, steps } => {
            let x0 = x0.ok_or_else(|| invalid("a flow without noise"))?;
            g.flow(&features, &x0, velocity, *steps)
        }
    };
    g.nodes
        .push(node("Identity", &[&action], ACTION_OUTPUT, vec![]));
    let graph = GraphProto {
        name: "gyro_policy".into(),
        node: g.nodes,
        initializer: g.initializers,
        input: inputs,
        output: vec![value_info(
            ACTION_OUTPUT,
            DataType::FLOAT,
            &[None, Some(ACT_DIM)],
        )],
        doc_string: policy.graph.describe(),
        ..Default::default()
    };
    let model = ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
            ..Default::default()
        }],
        producer_name: "gyro".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        domain: "gyro".into(),
        model_version,
        doc_string: doc.into(),
        graph: Some(graph).into(),
        metadata_props: metadata
            .iter()
            .map(|(k, v)| StringStringEntryProto {
                key: k.clone(),
                value: v.clone(),
                ..Default::default()
            })
            .collect(),
        ..Default::default()
    };
    model
        .write_to_bytes()
        .map_err(|e| invalid(format!("serializing the ONNX model: {e}")))
}

/// The `metadata_props` of an ONNX file, in order (for readers and tests).
pub fn read_metadata(bytes: &[u8]) -> Result<Vec<(String, String)>> {
    let model = ModelProto::parse_from_bytes(bytes)
        .map_err(|e| invalid(format!("not an ONNX model: {e}")))?;
    Ok(model
        .metadata_props
        .into_iter()
        .map(|p| (p.key, p.value))
        .collect())
}

fn value_info(name: &str, dtype: DataType, dims: &[Option<usize>]) -> ValueInfoProto {
    let mut info = ValueInfoProto {
        name: name.into(),
        ..Default::default()
    };
    info.type_ = Some(TypeProto {
        value: Some(type_proto::Value::TensorType(type_proto::Tensor {
            elem_type: dtype as i32,
            ..Default::default()
        })),
        ..Default::default()
    })
    .into();
    let dims: Vec<std::result::Result<i64, &str>> = dims
        .iter()
        .map(|d| d.map(|d| d as i64).ok_or(BATCH))
        .collect();
    set_dims(&mut info, &dims);
    info
}

/// Sets a tensor value's shape: `Ok(n)` a fixed size, `Err(symbol)` a symbolic one.
fn set_dims(info: &mut ValueInfoProto, dims: &[std::result::Result<i64, &str>]) {
    let shape = TensorShapeProto {
        dim: dims
            .iter()
            .map(|d| Dimension {
                value: Some(match d {
                    Ok(n) => dimension::Value::DimValue(*n),
                    Err(symbol) => dimension::Value::DimParam(symbol.to_string()),
                }),
                ..Default::default()
            })
            .collect(),
        ..Default::default()
    };
    if let Some(TypeProto {
        value: Some(type_proto::Value::TensorType(t)),
        ..
    }) = info.type_.as_mut()
    {
        t.shape = Some(shape).into();
    }
}

fn f32_tensor(name: &str, dims: &[i64], values: &[f32]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.to_vec(),
        data_type: DataType::FLOAT as i32,
        raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    }
}

fn node(op: &str, inputs: &[&str], output: &str, attribute: Vec<AttributeProto>) -> NodeProto {
    NodeProto {
        op_type: op.into(),
        name: format!("{output}_{op}"),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        attribute,
        ..Default::default()
    }
}

fn attr_int(name: &str, value: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::INT.into(),
        i: value,
        ..Default::default()
    }
}

fn attr_ints(name: &str, values: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::INTS.into(),
        ints: values.to_vec(),
        ..Default::default()
    }
}

/// Nodes and initializers, with fresh value names and one initializer per distinct constant.
#[derive(Default)]
struct Builder {
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    next: usize,
    constants: HashMap<(i32, Vec<i64>, Vec<u8>), String>,
}

impl Builder {
    fn fresh(&mut self, hint: &str) -> String {
        self.next += 1;
        format!("{hint}_{}", self.next)
    }

    /// One node with one output; returns the output's name.
    fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>, hint: &str) -> String {
        let out = self.fresh(hint);
        self.nodes.push(node(op, inputs, &out, attrs));
        out
    }

    fn constant(&mut self, dtype: DataType, dims: &[i64], raw: Vec<u8>, hint: &str) -> String {
        let key = (dtype as i32, dims.to_vec(), raw);
        if let Some(name) = self.constants.get(&key) {
            return name.clone();
        }
        let name = self.fresh(hint);
        self.initializers.push(TensorProto {
            name: name.clone(),
            dims: dims.to_vec(),
            data_type: dtype as i32,
            raw_data: key.2.clone(),
            ..Default::default()
        });
        self.constants.insert(key, name.clone());
        name
    }

    fn f32s(&mut self, dims: &[i64], values: &[f32], hint: &str) -> String {
        let raw = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.constant(DataType::FLOAT, dims, raw, hint)
    }

    fn scalar(&mut self, value: f32) -> String {
        self.f32s(&[], &[value], "c")
    }

    fn scalar_f64(&mut self, value: f64) -> String {
        self.constant(DataType::DOUBLE, &[], value.to_le_bytes().to_vec(), "c64")
    }

    fn i64s(&mut self, values: &[i64]) -> String {
        let raw = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.constant(DataType::INT64, &[values.len() as i64], raw, "i")
    }

    /// `x[…, start..end, …]` along `axis`.
    fn slice(&mut self, x: &str, axis: i64, start: i64, end: i64) -> String {
        let (s, e, a) = (self.i64s(&[start]), self.i64s(&[end]), self.i64s(&[axis]));
        self.op("Slice", &[x, &s, &e, &a], vec![], "slice")
    }

    fn clip(&mut self, x: &str) -> String {
        let (lo, hi) = (self.scalar(-1.0), self.scalar(1.0));
        self.op("Clip", &[x, &lo, &hi], vec![], "clip")
    }

    fn mul(&mut self, a: &str, b: &str) -> String {
        self.op("Mul", &[a, b], vec![], "mul")
    }

    fn add(&mut self, a: &str, b: &str) -> String {
        self.op("Add", &[a, b], vec![], "add")
    }

    /// The features the networks see, from the raw observation (see [`Observation`]).
    fn features(&mut self, obs: &str, observation: Observation) -> String {
        match observation {
            Observation::Raw => obs.to_string(),
            Observation::Errors | Observation::FineErrors => {
                let fine = observation == Observation::FineErrors;
                let to_double = vec![attr_int("to", DataType::DOUBLE as i64)];
                let o = self.op("Cast", &[obs], to_double, "obs64");
                let col = |g: &mut Builder, i: i64| g.slice(&o, 1, i, i + 1);
                let (cos_t, sin_t) = (col(self, 0), col(self, 1));
                let (cos_p, sin_p) = (col(self, 3), col(self, 4));
                let pi = self.scalar_f64(std::f64::consts::PI);
                let errors = |g: &mut Builder, cos_x: &str, sin_x: &str, reference: i64| {
                    let r = col(g, reference);
                    let angle = g.mul(&r, &pi);
                    let cos_r = g.op("Cos", &[&angle], vec![], "cos");
                    let sin_r = g.op("Sin", &[&angle], vec![], "sin");
                    // cos(x − r) = cos x cos r + sin x sin r;  sin(x − r) = sin x cos r − cos x sin r.
                    let (a, b) = (g.mul(cos_x, &cos_r), g.mul(sin_x, &sin_r));
                    let cos_e = g.add(&a, &b);
                    let (c, d) = (g.mul(sin_x, &cos_r), g.mul(cos_x, &sin_r));
                    let sin_e = g.op("Sub", &[&c, &d], vec![], "sub");
                    let pair = g.op("Concat", &[&cos_e, &sin_e], vec![attr_int("axis", 1)], "e");
                    let to_float = vec![attr_int("to", DataType::FLOAT as i64)];
                    let pair = g.op("Cast", &[&pair], to_float, "e32");
                    if !fine {
                        return pair;
                    }
                    // g(s) = (s + tanh(s / scale)) / 2 in float: every runtime has float Tanh.
                    let cos_e = g.slice(&pair, 1, 0, 1);
                    let sin_e = g.slice(&pair, 1, 1, 2);
                    let scale = g.scalar(FINE_ERROR_SCALE as f32);
                    let scaled = g.op("Div", &[&sin_e, &scale], vec![], "div");
                    let tanh = g.op("Tanh", &[&scaled], vec![], "tanh");
                    let sum = g.add(&sin_e, &tanh);
                    let half = g.scalar(0.5);
                    let fine_sin = g.mul(&sum, &half);
                    g.op(
                        "Concat",
                        &[&cos_e, &fine_sin],
                        vec![attr_int("axis", 1)],
                        "fine",
                    )
                };
                let e_theta = errors(self, &cos_t, &sin_t, 6);
                let e_phi = errors(self, &cos_p, &sin_p, 7);
                let middle = self.slice(obs, 1, 2, 6);
                let omega = self.slice(obs, 1, 8, 9);
                self.op(
                    "Concat",
                    &[&e_theta, &middle, &e_phi, &omega],
                    vec![attr_int("axis", 1)],
                    "features",
                )
            }
        }
    }

    fn linear(&mut self, x: &str, layer: &Dense) -> String {
        let w = self.f32s(
            &[layer.inputs as i64, layer.outputs as i64],
            &layer.weight,
            "weight",
        );
        let b = self.f32s(&[layer.outputs as i64], &layer.bias, "bias");
        let y = self.op("MatMul", &[x, &w], vec![], "matmul");
        self.add(&y, &b)
    }

    /// Activation and LayerNorm of a hidden layer from its pre-activation `z`.
    fn hidden(&mut self, z: &str, layer: &Dense, activation: Activation) -> String {
        let a = match activation {
            Activation::Relu => self.op("Relu", &[z], vec![], "relu"),
            Activation::Gelu => self.gelu(z),
        };
        match &layer.layer_norm {
            None => a,
            Some(ln) => {
                let mean = |g: &mut Builder, x: &str| {
                    let attrs = vec![attr_ints("axes", &[-1]), attr_int("keepdims", 1)];
                    g.op("ReduceMean", &[x], attrs, "mean")
                };
                let m = mean(self, &a);
                let xc = self.op("Sub", &[&a, &m], vec![], "centered");
                let sq = self.mul(&xc, &xc);
                let var = mean(self, &sq);
                let eps = self.scalar(LAYER_NORM_EPS);
                let var_eps = self.add(&var, &eps);
                let std = self.op("Sqrt", &[&var_eps], vec![], "std");
                let xhat = self.op("Div", &[&xc, &std], vec![], "normed");
                let n = ln.scale.len() as i64;
                let scale = self.f32s(&[n], &ln.scale, "ln_scale");
                let bias = self.f32s(&[n], &ln.bias, "ln_bias");
                let y = self.mul(&xhat, &scale);
                self.add(&y, &bias)
            }
        }
    }

    /// 0.5·x·(1 + tanh_r(c·x·(1 + a·x²))) in the native kernel's operations and grouping
    /// (Estrin's scheme for tanh_r's polynomials), each of its fused multiply-adds a Mul and an
    /// Add here (opset 17 has no FMA): the runtimes round twice where the native kernel rounds
    /// once, ≈ 1 ulp per step.
    fn gelu(&mut self, x: &str) -> String {
        use gelu_constants::{A, C, CLAMP, P, Q};
        let (c, a, one, half) = (
            self.scalar(C),
            self.scalar(A),
            self.scalar(1.0),
            self.scalar(0.5),
        );
        let fma = |g: &mut Builder, x: &str, y: &str, z: &str| {
            let prod = g.mul(x, y);
            g.add(&prod, z)
        };
        let cx = self.mul(&c, x);
        let xx = self.mul(x, x);
        let inner = fma(self, &a, &xx, &one);
        let u = self.mul(&cx, &inner);
        // tanh_r(u) = u'·p(u'²)/q(u'²), u' = clip(u, ±CLAMP)
        let (lo, hi) = (self.scalar(-CLAMP), self.scalar(CLAMP));
        let u = self.op("Clip", &[&u, &lo, &hi], vec![], "clamp");
        let u2 = self.mul(&u, &u);
        let u4 = self.mul(&u2, &u2);
        let u8 = self.mul(&u4, &u4);
        // k1·u² + k0
        let pair = |g: &mut Builder, k1: f32, k0: f32| {
            let (k1, k0) = (g.scalar(k1), g.scalar(k0));
            fma(g, &k1, &u2, &k0)
        };
        let (p01, p23, p45) = (
            pair(self, P[1], P[0]),
            pair(self, P[3], P[2]),
            pair(self, P[5], P[4]),
        );
        let p03 = fma(self, &p23, &u4, &p01);
        let p6 = self.scalar(P[6]);
        let p46 = fma(self, &p6, &u4, &p45);
        let p = fma(self, &p46, &u8, &p03);
        let (q01, q23) = (pair(self, Q[1], Q[0]), pair(self, Q[3], Q[2]));
        let q = fma(self, &q23, &u4, &q01);
        let up = self.mul(&u, &p);
        let t = self.op("Div", &[&up, &q], vec![], "tanh");
        let hx = self.mul(&half, x);
        fma(self, &hx, &t, &hx)
    }

    /// The MLP on `x`.
    fn network(&mut self, x: &str, net: &Network) -> String {
        let z = self.linear(x, &net.layers[0]);
        self.rest(z, net)
    }

    /// MLP(s) − MLP(s₀), s₀ = s ⊙ keep + fixed with the anchor's features fixed: one pass of
    /// the network over the 2N rows [s; s₀], then the halves' difference.
    fn anchored_network(&mut self, s: &str, net: &Network, anchor: &[(usize, f32)]) -> String {
        let (keep, fixed) = crate::features::anchor_masks(OBS_DIM, anchor);
        let keep = self.f32s(&[1, OBS_DIM as i64], &keep, "anchor_keep");
        let fixed = self.f32s(&[1, OBS_DIM as i64], &fixed, "anchor_fixed");
        let kept = self.mul(s, &keep);
        let s0 = self.add(&kept, &fixed);
        let both = self.op("Concat", &[s, &s0], vec![attr_int("axis", 0)], "s_s0");
        let y = self.network(&both, net);
        let width = net.output_dim() as i64;
        let pair_shape = self.i64s(&[2, -1, width]);
        let pair = self.op("Reshape", &[&y, &pair_shape], vec![], "pair");
        let (first, second) = (self.slice(&pair, 0, 0, 1), self.slice(&pair, 0, 1, 2));
        let difference = self.op("Sub", &[&first, &second], vec![], "anchored");
        let rows_shape = self.i64s(&[-1, width]);
        self.op("Reshape", &[&difference, &rows_shape], vec![], "rows")
    }

    /// The MLP from its first layer's pre-activation.
    fn rest(&mut self, mut z: String, net: &Network) -> String {
        for i in 1..net.layers.len() {
            let h = self.hidden(&z, &net.layers[i - 1], net.activation);
            z = self.linear(&h, &net.layers[i]);
        }
        z
    }

    /// K Euler steps of the velocity field from x₀, then the clip.
    fn flow(&mut self, s: &str, x0: &str, velocity: &Network, steps: usize) -> String {
        let split = SplitFlow::new(velocity, steps);
        let hidden = split.hidden as i64;
        let w_s = self.f32s(&[OBS_DIM as i64, hidden], &split.w_s, "weight_s");
        let w_x = self.f32s(&[ACT_DIM as i64, hidden], &split.w_x, "weight_x");
        let sw = self.op("MatMul", &[s, &w_s], vec![], "sw");
        let h = self.scalar(split.h);
        let mut x = x0.to_string();
        for bias in &split.step_biases {
            let xw = self.op("MatMul", &[&x, &w_x], vec![], "xw");
            let sum = self.add(&sw, &xw);
            let b = self.f32s(&[hidden], bias, "step_bias");
            let z = self.add(&sum, &b);
            let v = self.rest(z, velocity);
            let step = self.mul(&v, &h);
            x = self.add(&x, &step);
        }
        self.clip(&x)
    }
}
