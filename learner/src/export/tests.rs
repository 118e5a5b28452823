//! The export checked by a runtime that is not ours (tract): every registry algorithm's ONNX
//! graph against its native policy on random and recorded observations, with given noise, in a
//! closed-loop evaluation, and the errors of bad run directories.

use std::collections::HashMap;
use std::path::Path;

use gyro_sim::eval::{evaluate, run_trials, EvalOptions};
use gyro_sim::{EnvConfig, Policy, PolicyInput, SimError, ACT_DIM, OBS_DIM};
use serde_json::Value;
use tract_onnx::prelude::*;

use super::onnx::read_metadata;
use super::*;
use crate::algo::{AlgoPolicy, Algorithm};
use crate::algos::registry::{self, REGISTRY};
use crate::flow::{FlowConfig, FlowPolicy};
use crate::nn::Activation;
use crate::params::ParamStore;
use crate::rng::{seeded, RunRng};

type Plan = Arc<TypedRunnableModel>;

fn tract(bytes: &[u8]) -> Plan {
    tract_onnx::onnx()
        .model_for_read(&mut &bytes[..])
        .and_then(|m| m.into_optimized())
        .and_then(|m| m.into_runnable())
        .expect("tract loads the exported model")
}

/// Actions from tract for N observations (and the noise input, when the graph requires one).
fn run_tract(plan: &Plan, observations: &[f32], noise: Option<&[f32]>) -> Vec<f32> {
    let n = observations.len() / OBS_DIM;
    let mut inputs: TVec<TValue> = tvec!(Tensor::from_shape(&[n, OBS_DIM], observations)
        .unwrap()
        .into());
    if let Some(z) = noise {
        inputs.push(Tensor::from_shape(&[n, ACT_DIM], z).unwrap().into());
    }
    let out = plan.run(inputs).expect("tract runs the model");
    assert_eq!(out[0].shape(), &[n, ACT_DIM]);
    out[0]
        .to_plain_array_view::<f32>()
        .unwrap()
        .iter()
        .copied()
        .collect()
}

fn native(algo: &mut dyn Algorithm, observations: &[f32]) -> Vec<f32> {
    let mut a = vec![0.0f32; observations.len() / OBS_DIM * ACT_DIM];
    algo.act(observations, &mut a, &mut seeded(0), false)
        .unwrap();
    a
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .fold(0.0, f64::max)
}

fn settings(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
    pairs
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
}

/// Every parameter file of a saved algorithm with N(0, 0.1²) added to each weight, so biases
/// and LayerNorm parameters are not their initial zeros and ones (an export that mixed them up
/// would still pass on fresh networks).
fn perturb_saved_weights(dir: &Path, rng: &mut RunRng) {
    // In name order: the draws must not depend on the directory's listing order.
    let mut paths: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    paths.sort();
    for path in paths {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if !name.ends_with(".safetensors") || name.contains("adam") {
            continue;
        }
        let bytes = std::fs::read(&path).unwrap();
        let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let mut values: Vec<(String, Vec<usize>, Vec<f32>)> = vec![];
        let mut tensors = file.tensors();
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        for (tensor, view) in tensors {
            assert_eq!(view.dtype(), safetensors::Dtype::F32, "{name}: {tensor}");
            let mut v: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            let noise = sample_noise(rng, v.len());
            for (x, z) in v.iter_mut().zip(noise) {
                *x += 0.1 * z;
            }
            values.push((tensor, view.shape().to_vec(), v));
        }
        let views = values
            .iter()
            .map(|(n, shape, v)| (n.clone(), crate::io::f32_view(v, shape.clone()).unwrap()))
            .collect();
        let metadata: HashMap<String, String> = meta.metadata().clone().unwrap_or_default();
        crate::io::write_safetensors(&path, views, metadata).unwrap();
    }
}

/// A registry algorithm with small networks and perturbed weights.
fn small_algorithm(name: &str, observation: &str, seed: u64) -> Box<dyn Algorithm> {
    small_algorithm_with(name, observation, &[], seed)
}

fn small_algorithm_with(
    name: &str,
    observation: &str,
    extra: &[(&str, &str)],
    seed: u64,
) -> Box<dyn Algorithm> {
    let entry = registry::lookup(name).unwrap();
    let mut pairs = vec![("hidden", "16x2"), ("observation", observation)];
    pairs.extend_from_slice(extra);
    if name == "fql" || name == "qam" || name == "trqam" {
        pairs.push(("critic_hidden", "8x1"));
    }
    let config = entry.configure(&settings(&pairs)).unwrap();
    let mut algo = entry.build(&config, &mut seeded(seed)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    algo.save(dir.path()).unwrap();
    perturb_saved_weights(dir.path(), &mut seeded(seed + 1));
    algo.load(dir.path()).unwrap();
    algo
}

fn export(algo: &mut dyn Algorithm, noise: NoiseInput) -> OnnxExport {
    let info = ExportInfo {
        algorithm: algo.name().into(),
        updates: 7,
        checkpoint: "step-000000007".into(),
        ..ExportInfo::default()
    };
    let options = ExportOptions {
        noise,
        ..ExportOptions::default()
    };
    onnx_for_algorithm(algo, &info, &options).unwrap()
}

/// Records every observation a policy is given.
struct Recorder<'a> {
    inner: AlgoPolicy<'a>,
    seen: Vec<f32>,
}

impl Policy for Recorder<'_> {
    fn name(&self) -> String {
        self.inner.name()
    }

    fn act(&mut self, input: &PolicyInput<'_>, actions: &mut [f32]) -> Result<(), SimError> {
        self.seen.extend_from_slice(input.observations);
        self.inner.act(input, actions)
    }
}

/// Observations the native policy meets in closed loop (8 episodes of 110 steps).
fn recorded_observations(algo: &mut dyn Algorithm) -> Vec<f32> {
    let mut recorder = Recorder {
        inner: AlgoPolicy {
            algo,
            rng: seeded(3),
            label: "native".into(),
        },
        seen: vec![],
    };
    run_trials(&mut recorder, &EnvConfig::default(), 8, 11, 1).unwrap();
    recorder.seen
}

/// The ONNX graph in tract as a controller of the simulator.
struct TractPolicy {
    plan: Plan,
}

impl Policy for TractPolicy {
    fn name(&self) -> String {
        "tract".into()
    }

    fn act(&mut self, input: &PolicyInput<'_>, actions: &mut [f32]) -> Result<(), SimError> {
        actions.copy_from_slice(&run_tract(&self.plan, input.observations, None));
        Ok(())
    }
}

const TOL: f64 = 1e-5;

/// What one algorithm's check measured (printed as the table of the notes).
struct Measured {
    random: f64,
    recorded: f64,
    noise: Option<f64>,
    /// Largest relative difference of the evaluation reports' figures (0: identical).
    eval_difference: f64,
    /// The same for the native policy against itself with actions moved by 1e-7.
    sensitivity: f64,
}

/// A policy whose actions are moved by ±1e-7 (alternating), within [−1, 1].
struct Nudged<'a>(AlgoPolicy<'a>);

impl Policy for Nudged<'_> {
    fn name(&self) -> String {
        self.0.name()
    }

    fn act(&mut self, input: &PolicyInput<'_>, actions: &mut [f32]) -> Result<(), SimError> {
        self.0.act(input, actions)?;
        for (i, a) in actions.iter_mut().enumerate() {
            let step = if i % 2 == 0 { 1e-7 } else { -1e-7 };
            *a = (*a + step).clamp(-1.0, 1.0);
        }
        Ok(())
    }
}

/// The largest relative difference between two evaluation reports' numbers, field by field (a
/// figure present in one and absent in the other is infinitely different).
///
/// Why they may differ at all: the runtimes sum each matmul in another order than candle's
/// kernel, so actions differ by ~1e-7; in closed loop those differences feed back through the
/// dynamics for 110 steps, and the figures (means over 441 samples of angles and volts) inherit
/// them, amplified where the policy drives the plant hard (the untrained networks here do).
fn report_difference(a: &gyro_sim::EvalReport, b: &gyro_sim::EvalReport) -> f64 {
    fn walk(a: &Value, b: &Value) -> f64 {
        match (a, b) {
            (Value::Number(x), Value::Number(y)) => {
                let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
                (x - y).abs() / x.abs().max(y.abs()).max(1e-12)
            }
            (Value::Object(x), Value::Object(y)) => x
                .iter()
                .map(|(k, v)| y.get(k).map_or(f64::INFINITY, |w| walk(v, w)))
                .fold(0.0, f64::max),
            (x, y) if x == y => 0.0,
            _ => f64::INFINITY,
        }
    }
    walk(
        &serde_json::to_value(a).unwrap(),
        &serde_json::to_value(b).unwrap(),
    )
}

fn check_algorithm(name: &str, observation: &str, extra: &[(&str, &str)], seed: u64) -> Measured {
    let mut algo = small_algorithm_with(name, observation, extra, seed);
    let exported = export(algo.as_mut(), NoiseInput::Optional);
    assert!(exported.max_test_deviation <= TOL, "{name}: {exported:?}");
    let plan = tract(&exported.bytes);

    // 1000 random valid observations; the optional noise is a constant 0 in tract.
    let obs = sample_observations(&mut seeded(5), 1000);
    let random = max_abs_diff(&run_tract(&plan, &obs, None), &native(algo.as_mut(), &obs));
    assert!(random <= TOL, "{name}/{observation}: random {random:e}");

    // observations of the native policy's own episodes
    let rec = recorded_observations(algo.as_mut());
    assert_eq!(rec.len(), 8 * 110 * OBS_DIM);
    let recorded = max_abs_diff(&run_tract(&plan, &rec, None), &native(algo.as_mut(), &rec));
    assert!(
        recorded <= TOL,
        "{name}/{observation}: recorded {recorded:e}"
    );

    // the noise as a required input, given explicitly
    let noise = algo.exported_policy().unwrap().graph.noise_dim().map(|d| {
        let required = tract(&export(algo.as_mut(), NoiseInput::Required).bytes);
        let z = sample_noise(&mut seeded(9), 1000 * d);
        let mut with_z = vec![0.0f32; 1000 * ACT_DIM];
        algo.act_from_noise(&obs, &z, &mut with_z).unwrap();
        // act's exploration is act_from_noise with N(0, I) drawn from its RNG …
        let mut explored = vec![0.0f32; 1000 * ACT_DIM];
        let mut rng = seeded(9);
        algo.act(&obs, &mut explored, &mut rng, true).unwrap();
        assert_eq!(explored, with_z, "{name}: exploring acts on N(0, I) noise");
        // … and the noise matters (so this check can fail).
        assert!(max_abs_diff(&with_z, &native(algo.as_mut(), &obs)) > 1e-3);
        let zero = vec![0.0f32; 1000 * d];
        let d0 = max_abs_diff(
            &run_tract(&required, &obs, Some(&zero)),
            &native(algo.as_mut(), &obs),
        );
        let dz = max_abs_diff(&run_tract(&required, &obs, Some(&z)), &with_z);
        assert!(
            d0 <= TOL && dz <= TOL,
            "{name}: noise 0 {d0:e}, random {dz:e}"
        );
        dz
    });
    if noise.is_none() {
        assert!(algo
            .act_from_noise(&obs, &obs, &mut vec![0.0; 2000])
            .is_err());
    }

    // the evaluation protocol driven by the file
    let options = EvalOptions {
        trials: 100,
        ..EvalOptions::default()
    };
    let mut native_policy = AlgoPolicy {
        algo: algo.as_mut(),
        rng: seeded(1),
        label: name.into(),
    };
    let native_report = evaluate(&mut native_policy, &options).unwrap();
    let onnx_report = evaluate(&mut TractPolicy { plan }, &options).unwrap();
    // Counts (successes, in-bounds and unsteady trials) must agree exactly; the continuous
    // figures may differ in the last digits (see `report_difference`).
    assert_eq!(native_report.trials, onnx_report.trials);
    assert_eq!(
        native_report.success_rate, onnx_report.success_rate,
        "{name}"
    );
    for (n, o) in [
        (&native_report.theta, &onnx_report.theta),
        (&native_report.phi, &onnx_report.phi),
    ] {
        assert_eq!(
            (n.in_bounds, n.unsteady),
            (o.in_bounds, o.unsteady),
            "{name}"
        );
    }
    // How sensitive this closed loop is: the native policy with its actions moved by 1e-7
    // (the size of the runtimes' rounding differences). A random policy's closed loop can be
    // chaotic (spinning gimbals); there the file may differ from the native policy as much as
    // that nudge does, and no more.
    let mut nudged = Nudged(AlgoPolicy {
        algo: algo.as_mut(),
        rng: seeded(1),
        label: name.into(),
    });
    let sensitivity = report_difference(&native_report, &evaluate(&mut nudged, &options).unwrap());
    let eval_difference = report_difference(&native_report, &onnx_report);
    assert!(
        eval_difference <= 1e-3_f64.max(10.0 * sensitivity),
        "{name}/{observation}: {eval_difference:e} (±1e-7 moves it {sensitivity:e}): \
         {native_report:?} vs {onnx_report:?}"
    );
    Measured {
        random,
        recorded,
        noise,
        eval_difference,
        sensitivity,
    }
}

#[test]
fn every_registry_algorithm_exports_and_tract_computes_its_policy() {
    /// (algorithm, observation features, extra settings)
    type Case = (
        &'static str,
        &'static str,
        &'static [(&'static str, &'static str)],
    );
    let mut cases: Vec<Case> = vec![];
    for entry in REGISTRY {
        cases.push((entry.name, "errors", &[]));
        if matches!(entry.name, "bc" | "td3" | "sac" | "fql") {
            cases.push((entry.name, "raw", &[]));
        }
    }
    // The magnified errors, in a one-step and in a flow policy
    cases.push(("sac", "fine-errors", &[]));
    cases.push(("trqam", "fine-errors", &[]));
    // LayerNorm in a flow policy's velocity network
    cases.push(("trqam", "errors", &[("flow_layer_norm", "true")]));
    // Policies anchored at rest on the target (one pass over [s; s₀] in the graph)
    cases.push(("sac", "errors", &[("anchor", "true")]));
    cases.push(("sac", "fine-errors", &[("anchor", "true")]));
    cases.push(("parpi", "errors", &[("anchor", "true")]));
    let mut table = vec![];
    for (i, (name, observation, extra)) in cases.into_iter().enumerate() {
        let m = check_algorithm(name, observation, extra, 17 + 2 * i as u64);
        let label = match extra {
            [] => name.to_string(),
            _ => {
                let set: Vec<String> = extra.iter().map(|(k, v)| format!("{k}={v}")).collect();
                format!("{name} ({})", set.join(", "))
            }
        };
        table.push(format!(
            "| {label} | {observation} | {:.1e} | {:.1e} | {} | {} | {:.1e} |",
            m.random,
            m.recorded,
            m.noise.map_or("—".into(), |d| format!("{d:.1e}")),
            if m.eval_difference == 0.0 {
                "identical".to_string()
            } else {
                format!("{:.1e}", m.eval_difference)
            },
            m.sensitivity
        ));
    }
    println!("| algorithm | features | random | recorded | given noise | EvalReport vs native (max rel. diff) | native vs native ±1e-7 |");
    println!("|---|---|---|---|---|---|---|");
    for row in table {
        println!("{row}");
    }
}

#[test]
fn the_gelu_of_the_graph_is_the_native_kernel_bit_for_bit() {
    let xs: Vec<f32> = (-2000..=2000)
        .map(|i| i as f32 * 0.005)
        .chain([-20.0, -9.0, 8.5, 30.0, 1e-7, -1e-7, 0.0])
        .collect();
    let t = candle_core::Tensor::from_slice(&xs, xs.len(), &candle_core::Device::Cpu).unwrap();
    let native: Vec<f32> = crate::ops::gelu(&t).unwrap().to_vec1().unwrap();
    for (x, n) in xs.iter().zip(native) {
        assert_eq!(gelu(*x).to_bits(), n.to_bits(), "gelu({x})");
    }
}

/// A flow with LayerNorm and a ReLU MLP with LayerNorm (no registry policy has one by default):
/// the graph computes the native sampler, and the description's evaluator agrees with tract.
#[test]
fn layer_norm_networks_export_exactly() {
    let mut store = ParamStore::cpu_f32();
    let cfg = FlowConfig {
        hidden: vec![16, 8],
        layer_norm: true,
        steps: 4,
        ..FlowConfig::default()
    };
    let flow = FlowPolicy::new(&mut store, "v", &cfg, &mut seeded(2)).unwrap();
    // move the LayerNorm parameters off their initial ones and zeros
    for (name, var) in store.iter() {
        if name.contains("ln_") || name.contains("bias") {
            let t = crate::rng::normal(
                &mut seeded(name.len() as u64),
                var.shape(),
                candle_core::DType::F32,
                &candle_core::Device::Cpu,
            )
            .unwrap();
            var.set(&(var.as_tensor() + t).unwrap()).unwrap();
        }
    }
    let graph = flow.exported_graph().unwrap();
    let policy = ExportedPolicy::raw(graph.clone());
    let obs = sample_observations(&mut seeded(4), 300);
    let x0 = sample_noise(&mut seeded(5), 300 * ACT_DIM);
    let dev = candle_core::Device::Cpu;
    let s = candle_core::Tensor::from_slice(&obs, (300, OBS_DIM), &dev).unwrap();
    let x = candle_core::Tensor::from_slice(&x0, (300, ACT_DIM), &dev).unwrap();
    let native: Vec<f32> = flow
        .act(&s, &x)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let bytes = to_onnx(&policy, NoiseInput::Required, &[], 0, "").unwrap();
    let onnx = run_tract(&tract(&bytes), &obs, Some(&x0));
    assert!(max_abs_diff(&onnx, &native) <= TOL);
    assert!(max_abs_diff(&policy.evaluate(&obs, Some(&x0)).unwrap(), &native) <= TOL);

    let PolicyGraph::EulerFlow { velocity, .. } = graph else {
        unreachable!()
    };
    // the same layers as a ReLU tanh-Gaussian-shaped MLP on s alone
    let mut net = velocity.clone();
    net.activation = Activation::Relu;
    net.layers[0].inputs = OBS_DIM;
    net.layers[0].weight.truncate(OBS_DIM * 16);
    let last = net.layers.len() - 1;
    net.layers[last] = Dense {
        inputs: 8,
        outputs: 2 * ACT_DIM,
        weight: sample_noise(&mut seeded(6), 8 * 2 * ACT_DIM),
        bias: sample_noise(&mut seeded(7), 2 * ACT_DIM),
        layer_norm: None,
    };
    let policy = ExportedPolicy {
        observation: Observation::Errors,
        graph: PolicyGraph::Mlp {
            net,
            head: Head::TanhOfMean,
            anchor: None,
        },
    };
    let bytes = to_onnx(&policy, NoiseInput::Optional, &[], 0, "").unwrap();
    let d = max_abs_diff(
        &run_tract(&tract(&bytes), &obs, None),
        &policy.evaluate(&obs, None).unwrap(),
    );
    assert!(d <= TOL, "{d:e}");
}

#[test]
fn the_metadata_says_what_the_file_is_and_its_test_vectors_hold_in_tract() {
    let mut algo = small_algorithm("trqam", "errors", 3);
    let exported = export(algo.as_mut(), NoiseInput::Optional);
    let meta: HashMap<String, String> = read_metadata(&exported.bytes)
        .unwrap()
        .into_iter()
        .collect();
    assert_eq!(meta["gyro.algorithm"], "trqam");
    assert_eq!(meta["gyro.updates"], "7");
    assert_eq!(meta["gyro.observation_features"], "errors");
    for key in [
        "gyro.policy",
        "gyro.observation",
        "gyro.action",
        "gyro.noise",
        "gyro.run_spec",
        "gyro.evaluation",
    ] {
        assert!(meta.contains_key(key), "{key}");
    }
    assert!(meta["gyro.noise"].contains("optional"));
    let vectors: Value = serde_json::from_str(&meta["gyro.test_vectors"]).unwrap();
    let flat = |key: &str| -> Vec<f32> {
        vectors[key]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| {
                r.as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap() as f32)
            })
            .collect()
    };
    let (obs, actions) = (flat("observations"), flat("actions"));
    assert_eq!(obs.len(), 16 * OBS_DIM);
    assert!(max_abs_diff(&run_tract(&tract(&exported.bytes), &obs, None), &actions) <= TOL);
    let required = tract(&export(algo.as_mut(), NoiseInput::Required).bytes);
    let with_noise = run_tract(&required, &obs, Some(&flat("noise")));
    assert!(max_abs_diff(&with_noise, &flat("actions_with_noise")) <= TOL);

    // a policy without noise has no noise key, and a tanh policy's file is smaller than a flow's
    let mut td3 = small_algorithm("td3", "raw", 3);
    let td3_file = export(td3.as_mut(), NoiseInput::Optional);
    let meta: HashMap<String, String> = read_metadata(&td3_file.bytes)
        .unwrap()
        .into_iter()
        .collect();
    assert!(!meta.contains_key("gyro.noise"));
    assert_eq!(td3_file.noise_input, None);
    assert!(read_metadata(b"not a model").is_err());
}

#[test]
fn what_cannot_be_exported_is_refused_with_a_reason() {
    struct Opaque;
    impl Algorithm for Opaque {
        fn name(&self) -> &'static str {
            "opaque"
        }
        fn update(
            &mut self,
            _: &crate::replay::Batch,
            _: &mut RunRng,
        ) -> crate::Result<Vec<crate::algo::Metric>> {
            Ok(vec![])
        }
        fn act(&mut self, _: &[f32], _: &mut [f32], _: &mut RunRng, _: bool) -> crate::Result<()> {
            Ok(())
        }
        fn save(&self, _: &Path) -> crate::Result<()> {
            Ok(())
        }
        fn load(&mut self, _: &Path) -> crate::Result<()> {
            Ok(())
        }
    }
    let e = onnx_for_algorithm(
        &mut Opaque,
        &ExportInfo::default(),
        &ExportOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("opaque cannot be exported"), "{e}");

    // a diverged network
    let mut algo = small_algorithm("td3", "raw", 1);
    let mut policy = algo.exported_policy().unwrap();
    if let PolicyGraph::Mlp { net, .. } = &mut policy.graph {
        net.layers[1].bias[0] = f32::NAN;
    }
    let e = to_onnx(&policy, NoiseInput::Optional, &[], 0, "")
        .unwrap_err()
        .to_string();
    assert!(e.contains("not finite"), "{e}");
    // a policy of another task's shapes
    let mut wide = algo.exported_policy().unwrap();
    if let PolicyGraph::Mlp { net, .. } = &mut wide.graph {
        net.layers[0].inputs = 4;
    }
    assert!(wide.validate().is_err());
    let e = onnx_for_algorithm(
        algo.as_mut(),
        &ExportInfo::default(),
        &ExportOptions {
            test_vectors: 0,
            ..ExportOptions::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("test vector"), "{e}");
}

/// A tiny BC run trained into `dir` (40 offline updates, evaluations every 20).
fn train_tiny(dir: &Path) {
    use crate::run::{execute, local_env, plan, RunDir, RunHooks, RunSpec};
    let spec = RunSpec {
        algo: "bc".into(),
        dataset: Some("fl-noisy".into()),
        offline_steps: Some(40),
        settings: [
            ("hidden", "16x2"),
            ("batch_size", "16"),
            ("dataset_episodes", "4"),
            ("eval_every", "20"),
            ("checkpoint_every", "20"),
            ("eval_trials", "2"),
            ("final_eval_trials", "2"),
        ]
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect(),
        ..RunSpec::default()
    };
    let plan = plan(&spec, &|name| Err(format!("no file {name}"))).unwrap();
    let run_dir = RunDir::open(dir).unwrap();
    let mut sink = crate::train::JsonlSink::create(&run_dir.metrics_path()).unwrap();
    let hooks = RunHooks {
        sink: &mut sink,
        progress: &mut |_, _| true,
        actors: None,
        env: &local_env,
        title_prefix: String::new(),
    };
    execute(&plan, &run_dir, hooks).unwrap();
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let path = entry.unwrap().path();
        let target = to.join(path.file_name().unwrap());
        if path.is_dir() {
            copy_dir(&path, &target);
        } else {
            std::fs::copy(&path, &target).unwrap();
        }
    }
}

fn edit_run_json(dir: &Path, edit: impl FnOnce(&mut Value)) {
    let path = dir.join("run.json");
    let mut run: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut run);
    std::fs::write(&path, run.to_string()).unwrap();
}

#[test]
fn a_run_directory_exports_its_checkpoints_and_bad_ones_are_clear_errors() {
    use crate::run::Which;
    let options = ExportOptions::default();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    train_tiny(&dir);
    let (mut native_algo, _, _) = crate::run::load_trained(&dir).unwrap();

    let latest = onnx_for_run(&dir, Which::Latest, &options).unwrap();
    assert_eq!(
        (
            latest.algorithm.as_str(),
            latest.updates,
            latest.checkpoint.as_str()
        ),
        ("bc", 40, "step-000000040")
    );
    assert_eq!(latest.size, latest.bytes.len());
    let obs = sample_observations(&mut seeded(8), 200);
    let d = max_abs_diff(
        &run_tract(&tract(&latest.bytes), &obs, None),
        &native(native_algo.as_mut(), &obs),
    );
    assert!(d <= TOL, "{d:e}");
    // the final checkpoint carries the final evaluation
    let meta: HashMap<String, String> = read_metadata(&latest.bytes).unwrap().into_iter().collect();
    let evaluation: Value = serde_json::from_str(&meta["gyro.evaluation"]).unwrap();
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(evaluation["report"], report);
    assert_eq!(
        evaluation["metrics"]["eval/success_rate"],
        report["success_rate"]
    );
    assert_eq!(meta["gyro.checkpoint"], "step-000000040");
    let spec: Value = serde_json::from_str(&meta["gyro.run_spec"]).unwrap();
    assert_eq!(spec["algo"], "bc");
    let best = onnx_for_run(&dir, Which::Best, &options).unwrap();
    assert_eq!(best.checkpoint, "best");

    let err = |dir: &Path| {
        onnx_for_run(dir, Which::Latest, &options)
            .unwrap_err()
            .to_string()
    };
    // a damaged checkpoint file
    let damaged = tmp.path().join("damaged");
    copy_dir(&dir, &damaged);
    let weights = damaged.join("checkpoints/step-000000040/bc.safetensors");
    let bytes = std::fs::read(&weights).unwrap();
    std::fs::write(&weights, &bytes[..bytes.len() / 2]).unwrap();
    let e = err(&damaged);
    assert!(e.contains("bc.safetensors"), "{e}");

    // run.json of another version: a configuration key this version does not know …
    let other = tmp.path().join("other");
    copy_dir(&dir, &other);
    edit_run_json(&other, |r| r["algo_config"]["frobnicate"] = 1.into());
    let e = err(&other);
    assert!(
        e.contains("frobnicate") && e.contains("another version"),
        "{e}"
    );
    // … networks of other shapes than the checkpoint's …
    edit_run_json(&other, |r| {
        r["algo_config"]
            .as_object_mut()
            .unwrap()
            .remove("frobnicate");
        r["algo_config"]["flow"]["hidden"] = serde_json::json!([12, 12]);
    });
    let e = err(&other);
    assert!(e.contains("shape"), "{e}");
    // … or an algorithm it does not have
    edit_run_json(&other, |r| r["algo"] = "ppo".into());
    let e = err(&other);
    assert!(e.contains("ppo") && e.contains("another version"), "{e}");

    // a run with no checkpoint yet, and a directory that is no run
    let fresh = tmp.path().join("fresh");
    std::fs::create_dir_all(fresh.join("checkpoints")).unwrap();
    std::fs::copy(dir.join("run.json"), fresh.join("run.json")).unwrap();
    for which in [Which::Best, Which::Latest] {
        let e = onnx_for_run(&fresh, which, &options)
            .unwrap_err()
            .to_string();
        assert!(e.contains("no checkpoint yet"), "{e}");
    }
    let e = err(tmp.path());
    assert!(e.contains("run.json"), "{e}");
}
