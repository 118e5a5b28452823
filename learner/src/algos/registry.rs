//! The one list of algorithms. Everything that names an algorithm — `gyro-server train`, the
//! learner service's run specs, the dashboard's picker (`GET /api/algorithms`), `compare`'s method
//! labels, `bench learner`, checkpoint loading — asks this registry, so adding an algorithm is its
//! file plus one line in [`REGISTRY`].
//!
//! Each algorithm's configuration implements [`AlgoConfig`]: how a `key=value` setting is stored
//! (validation happens once, at build), how the algorithm is built, and the few facts the system
//! needs beyond that (the settings that make a variant a different method, loop settings a preset
//! implies, a FLOP estimate of one update). Every algorithm is wrapped in the observation
//! features its `observation` setting names ([`crate::features`]).

use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;

use crate::algo::Algorithm;
use crate::error::{invalid, Result};
use crate::features::{Encoded, Observation};
use crate::rng::{seeded, RunRng};

use super::kit::{config_from_json, set_config_field};

/// The setting every algorithm accepts: which observation features its networks see (`errors`,
/// the default, or `raw`). Recorded beside the algorithm's configuration; a recorded configuration
/// without it is a raw run (runs from before the setting existed).
pub const OBSERVATION_KEY: &str = "observation";

/// What the registry needs from an algorithm's configuration.
pub trait AlgoConfig: Default + Serialize + DeserializeOwned + 'static {
    type Algo: Algorithm + 'static;
    /// Stores one setting; an unknown key or an unparsable value is an error naming the key.
    /// By default the configuration's own field names, by reflection ([`set_config_field`]).
    fn set(&mut self, key: &str, value: &str) -> Result<()> {
        set_config_field(self, key, value)
    }
    /// Checks the whole configuration (constraints between fields included).
    fn validate(&self) -> Result<()>;
    /// Builds the algorithm (initial weights from `rng`).
    fn build(self, rng: &mut RunRng) -> Result<Self::Algo>;
    /// What makes this configuration a different method in a comparison, appended to the
    /// algorithm's name (`-report`, `-external`, `-wd-gp0@0.01`); empty for the plain method.
    fn variant(&self) -> String {
        String::new()
    }
    /// Loop settings this configuration implies unless the run sets them (TD3's report preset
    /// fixes the batch and the warm-up), for `num_envs` environments.
    fn loop_defaults(&self, num_envs: usize) -> Vec<(&'static str, u64)> {
        let _ = num_envs;
        vec![]
    }
    /// Floating-point operations of one update on a batch of `batch` rows, in GFLOP, by the
    /// row-forward count of spec §8 (forward F, parameter backward 2F, input VJP F); `None` where
    /// no formula is written.
    fn update_gflop(&self, batch: usize) -> Option<f64> {
        let _ = batch;
        None
    }
    /// Critic ensemble size (None for algorithms without a critic).
    fn critics(&self) -> Option<usize> {
        None
    }
}

/// One algorithm of the registry.
pub struct Entry {
    pub name: &'static str,
    /// One line for `--help`, error messages and the dashboard's picker.
    pub summary: &'static str,
    ops: Ops,
}

/// The configuration's operations, erased to JSON in and out (configurations are small).
struct Ops {
    configure: fn(&[(String, String)]) -> Result<Value>,
    build: fn(&Value, &mut RunRng) -> Result<Box<dyn Algorithm>>,
    facts: fn(&Value, usize, usize) -> Result<Facts>,
    defaults: fn() -> Value,
}

/// What the system knows of one configuration beyond building it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Facts {
    /// See [`AlgoConfig::variant`].
    pub variant: String,
    /// See [`AlgoConfig::loop_defaults`].
    pub loop_defaults: Vec<(&'static str, u64)>,
    /// See [`AlgoConfig::update_gflop`].
    pub gflop_per_update: Option<f64>,
    pub critics: Option<usize>,
}

/// The registry entry of `C`, for [`REGISTRY`].
pub const fn entry<C: AlgoConfig>(name: &'static str, summary: &'static str) -> Entry {
    Entry {
        name,
        summary,
        ops: Ops {
            configure: configure::<C>,
            build: build_config::<C>,
            facts: facts::<C>,
            defaults: defaults::<C>,
        },
    }
}

fn configure<C: AlgoConfig>(settings: &[(String, String)]) -> Result<Value> {
    let mut config = C::default();
    for (k, v) in settings {
        config.set(k.trim(), v.trim())?;
    }
    config.validate()?;
    serde_json::to_value(&config)
        .map_err(|e| invalid(format!("serializing the configuration: {e}")))
}

fn parse<C: AlgoConfig>(config: &Value) -> Result<C> {
    let c: C = config_from_json(&config.to_string())?;
    c.validate()?;
    Ok(c)
}

fn build_config<C: AlgoConfig>(config: &Value, rng: &mut RunRng) -> Result<Box<dyn Algorithm>> {
    Ok(Box::new(parse::<C>(config)?.build(rng)?))
}

fn facts<C: AlgoConfig>(config: &Value, num_envs: usize, batch: usize) -> Result<Facts> {
    let c = parse::<C>(config)?;
    Ok(Facts {
        variant: c.variant(),
        loop_defaults: c.loop_defaults(num_envs),
        gflop_per_update: c.update_gflop(batch),
        critics: c.critics(),
    })
}

fn defaults<C: AlgoConfig>() -> Value {
    serde_json::to_value(C::default()).unwrap_or(Value::Null)
}

/// Every algorithm this build has, in the order `--help` and the picker list them.
pub static REGISTRY: &[Entry] = &[
    entry::<super::bc::BcConfig>("bc", "behaviour cloning of a flow policy (spec §1)"),
    entry::<super::qam::QamConfig>("qam", "Q-learning with adjoint matching (spec §2)"),
    entry::<super::trqam::TrqamConfig>("trqam", "trust-region QAM with adaptive λ (spec §3)"),
    entry::<super::fql::FqlConfig>("fql", "flow Q-learning with a one-step policy (spec §4)"),
    entry::<super::sac::SacConfig>(
        "sac",
        "soft actor-critic with automatic temperature (spec §6)",
    ),
    entry::<super::td3::Td3Config>(
        "td3",
        "TD3; `preset=report` is the report's agent (spec §6)",
    ),
    entry::<super::parpi::ParpiConfig>("parpi", "particle-based policy improvement (spec §5)"),
    entry::<super::td3bc::Td3BcConfig>("td3bc", "TD3+BC: TD3 with a behaviour-cloning actor term"),
];

/// The names of every algorithm, comma-separated.
pub fn names() -> String {
    REGISTRY
        .iter()
        .map(|e| e.name)
        .collect::<Vec<_>>()
        .join(", ")
}

/// The entry named `name`.
pub fn lookup(name: &str) -> Result<&'static Entry> {
    let name = name.trim();
    REGISTRY.iter().find(|e| e.name == name).ok_or_else(|| {
        invalid(format!(
            "unknown algorithm `{name}` (this version has: {})",
            names()
        ))
    })
}

/// An anchored policy (`anchor=true`) fixes the features of an equilibrium, which only the
/// error encodings have ([`Observation::equilibrium`]).
fn check_anchor(algo: &str, config: &Value, observation: Observation) -> Result<()> {
    let anchored = config.get("anchor").and_then(Value::as_bool) == Some(true);
    if anchored && observation.equilibrium().is_none() {
        return Err(invalid(format!(
            "{algo}: anchor=true needs observation=errors or fine-errors (the features of a \
             state at rest on its target), not `{}`",
            observation.name()
        )));
    }
    Ok(())
}

/// The observation features a recorded configuration names (raw when it names none).
pub fn recorded_observation(config: &Value) -> Result<Observation> {
    match config.get(OBSERVATION_KEY) {
        Some(Value::String(name)) => Observation::parse(name),
        Some(other) => Err(invalid(format!(
            "`{OBSERVATION_KEY}` is {other}, not a name"
        ))),
        None => Ok(Observation::Raw),
    }
}

/// `config` without the observation key (the algorithm's own configuration).
fn own_config(config: &Value) -> Value {
    let mut own = config.clone();
    if let Some(fields) = own.as_object_mut() {
        fields.remove(OBSERVATION_KEY);
    }
    own
}

impl Entry {
    /// The configuration `settings` give (defaults for what they leave out), validated, as the
    /// JSON a run records; the observation setting is part of it.
    ///
    /// Settings that set several fields go first, whatever their order here (a run spec's
    /// settings are a map, sorted by key): `preset` (every field), then `hidden` and `lr` (both
    /// networks, every optimizer), then the rest, so that `critic_hidden=256x2` beside
    /// `hidden=64x2` gives 256-wide critics and `preset=report` keeps `hidden=64x2`.
    pub fn configure(&self, settings: &[(String, String)]) -> Result<Value> {
        let breadth = |key: &str| match key.trim() {
            "preset" => 0,
            "hidden" | "lr" => 1,
            _ => 2,
        };
        let mut settings = settings.to_vec();
        settings.sort_by_key(|(k, _)| breadth(k));
        let mut observation = Observation::default();
        let mut own = Vec::with_capacity(settings.len());
        for (k, v) in &settings {
            if k.trim() == OBSERVATION_KEY {
                observation = Observation::parse(v.trim())?;
            } else {
                own.push((k.clone(), v.clone()));
            }
        }
        let mut json =
            (self.ops.configure)(&own).map_err(|e| invalid(format!("{}: {e}", self.name)))?;
        check_anchor(self.name, &json, observation)?;
        if let Some(fields) = json.as_object_mut() {
            fields.insert(OBSERVATION_KEY.into(), observation.name().into());
        }
        Ok(json)
    }

    /// The algorithm a recorded configuration describes, with initial weights from `rng`,
    /// wrapped in its observation features.
    pub fn build(&self, config: &Value, rng: &mut RunRng) -> Result<Box<dyn Algorithm>> {
        let observation = recorded_observation(config)?;
        check_anchor(self.name, config, observation)?;
        let algo = (self.ops.build)(&own_config(config), rng)
            .map_err(|e| invalid(format!("{}: {e}", self.name)))?;
        Ok(Encoded::wrap(algo, observation))
    }

    /// What the system knows of a recorded configuration, for `num_envs` environments and
    /// minibatches of `batch` rows.
    pub fn facts(&self, config: &Value, num_envs: usize, batch: usize) -> Result<Facts> {
        (self.ops.facts)(&own_config(config), num_envs, batch)
    }

    /// The method a recorded configuration is in a comparison: the name, its variant and the
    /// observation features when they are not the default. Seeds of one method share it.
    pub fn label(&self, config: &Value) -> Result<String> {
        let mut label = format!("{}{}", self.name, self.facts(config, 1, 1)?.variant);
        let features = recorded_observation(config)?;
        if features != Observation::default() {
            label.push_str(&format!(" obs={}", features.name()));
        }
        Ok(label)
    }

    /// The default configuration (every setting with its default), the observation included.
    pub fn defaults(&self) -> Value {
        let mut json = (self.ops.defaults)();
        if let Some(fields) = json.as_object_mut() {
            fields.insert(OBSERVATION_KEY.into(), Observation::default().name().into());
        }
        json
    }
}

/// The seed of a run's initial weights, apart from the loop's own draws.
const INIT_STREAM: u64 = 0xA160_0000;

/// The algorithm `name` with `settings`, its initial weights drawn from the run's `seed`, and the
/// configuration it records.
pub fn build(
    name: &str,
    settings: &[(String, String)],
    seed: u64,
) -> Result<(Box<dyn Algorithm>, Value)> {
    let entry = lookup(name)?;
    let config = entry.configure(settings)?;
    let algo = build_from_config(entry, &config, seed)?;
    Ok((algo, config))
}

/// The algorithm of a validated configuration, its initial weights drawn from the run's `seed`.
pub fn build_from_config(entry: &Entry, config: &Value, seed: u64) -> Result<Box<dyn Algorithm>> {
    entry.build(config, &mut seeded(seed ^ INIT_STREAM))
}

/// The algorithm a run recorded (`run.json`'s name and configuration), ready to load a checkpoint.
pub fn from_recorded(name: &str, config: &Value) -> Result<Box<dyn Algorithm>> {
    lookup(name)?.build(config, &mut seeded(0))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    }

    /// The broad settings go first in any order: the specific ones are never overwritten.
    #[test]
    fn specific_settings_win_over_broad_ones_in_any_order() {
        let sac = lookup("sac").unwrap();
        let td3 = lookup("td3").unwrap();
        for pairs in [
            [("critic_hidden", "256x2"), ("hidden", "64x2")],
            [("hidden", "64x2"), ("critic_hidden", "256x2")],
        ] {
            let c = sac.configure(&settings(&pairs)).unwrap();
            assert_eq!(
                c["critic_hidden"],
                serde_json::json!([256, 256]),
                "{pairs:?}"
            );
            assert_eq!(c["actor_hidden"], serde_json::json!([64, 64]), "{pairs:?}");
        }
        for pairs in [
            [("hidden", "64x2"), ("preset", "report"), ("lr", "0.002")],
            [("preset", "report"), ("lr", "0.002"), ("hidden", "64x2")],
        ] {
            let c = td3.configure(&settings(&pairs)).unwrap();
            assert_eq!(c["actor_hidden"], serde_json::json!([64, 64]), "{pairs:?}");
            assert_eq!(c["actor_lr"], serde_json::json!(0.002), "{pairs:?}");
            let report = td3.configure(&settings(&[("preset", "report")])).unwrap();
            assert_eq!(c["discount"], report["discount"], "the preset applied");
        }
        let c = sac
            .configure(&settings(&[("lr", "0.001"), ("actor_lr", "0.0001")]))
            .unwrap();
        assert_eq!(c["critic_lr"], serde_json::json!(0.001));
        assert_eq!(c["actor_lr"], serde_json::json!(0.0001));
    }

    #[test]
    fn every_algorithm_builds_from_its_defaults_and_round_trips_its_configuration() {
        for entry in REGISTRY {
            let config = entry.configure(&settings(&[("hidden", "8x1")])).unwrap();
            let mut algo = entry.build(&config, &mut seeded(0)).unwrap();
            let mut actions = [0.0f32; 2];
            algo.act(&[0.1; 9], &mut actions, &mut seeded(1), false)
                .unwrap();
            assert!(
                actions.iter().all(|a| a.is_finite() && a.abs() <= 1.0),
                "{}",
                entry.name
            );
            // The plain method's label is its name (ParPI's always names its discrepancy).
            let label = entry.label(&config).unwrap();
            assert!(label == entry.name || label == "parpi-wd-sn", "{label}");
            assert!(entry.defaults().get(OBSERVATION_KEY).is_some());
            // Names are unique.
            assert_eq!(REGISTRY.iter().filter(|e| e.name == entry.name).count(), 1);
        }
    }

    #[test]
    fn bad_names_and_settings_are_errors_naming_them() {
        let e = lookup("nope").err().unwrap().to_string();
        assert!(e.contains("nope") && e.contains("trqam"), "{e}");
        let e = build("sac", &settings(&[("frobnicate", "1")]), 0)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("frobnicate"), "{e}");
        // Validation once, at the end: a value that only becomes valid with a later key is fine…
        assert!(build("sac", &settings(&[("lr", "-1"), ("lr", "1e-3")]), 0).is_ok());
        // …and an invalid final configuration is refused before any network exists.
        let e = build("td3", &settings(&[("tau", "2")]), 0)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("tau"), "{e}");
        let e = build("td3", &settings(&[("observation", "angles")]), 0)
            .err()
            .unwrap();
        assert!(e.to_string().contains("raw, errors"), "{e}");
        // An anchored policy needs the features of an equilibrium: not the raw observation,
        // whether set or recorded.
        for algo in ["sac", "parpi"] {
            let e = build(
                algo,
                &settings(&[("anchor", "true"), ("observation", "raw")]),
                0,
            )
            .err()
            .unwrap()
            .to_string();
            assert!(e.contains("anchor=true needs observation=errors"), "{e}");
            let (_, mut json) = build(algo, &settings(&[("anchor", "true")]), 0).unwrap();
            json[OBSERVATION_KEY] = "raw".into();
            let e = from_recorded(algo, &json).err().unwrap().to_string();
            assert!(e.contains("anchor=true"), "{e}");
        }
    }

    #[test]
    fn the_observation_setting_is_recorded_and_restored() {
        let (mut built, json) = build("sac", &settings(&[("hidden", "16x2")]), 0).unwrap();
        assert_eq!(json[OBSERVATION_KEY], "errors");
        let mut restored = from_recorded("sac", &json).unwrap();
        let dir = tempfile::tempdir().unwrap();
        built.save(dir.path()).unwrap();
        restored.load(dir.path()).unwrap();
        let obs = [1.0f32, 0.0, 0.1, 0.8, 0.6, -0.2, 0.5, -0.25, 0.3];
        let act = |algo: &mut Box<dyn Algorithm>| {
            let mut a = [0.0f32; 2];
            algo.act(&obs, &mut a, &mut seeded(3), false).unwrap();
            a
        };
        assert_eq!(act(&mut built), act(&mut restored));
        // Without the key (a run from before the setting) the same weights see the raw
        // observation and act otherwise.
        let mut plain_json = json.clone();
        plain_json.as_object_mut().unwrap().remove(OBSERVATION_KEY);
        let mut plain = from_recorded("sac", &plain_json).unwrap();
        plain.load(dir.path()).unwrap();
        assert_ne!(act(&mut built), act(&mut plain));
        let mut bad = json.clone();
        bad.as_object_mut()
            .unwrap()
            .insert(OBSERVATION_KEY.into(), 3.into());
        assert!(from_recorded("sac", &bad).is_err());
        assert_eq!(
            lookup("sac")
                .unwrap()
                .label(
                    &build("sac", &settings(&[("observation", "raw")]), 0)
                        .unwrap()
                        .1
                )
                .unwrap(),
            "sac obs=raw"
        );
    }

    #[test]
    fn variants_and_presets_come_from_the_configuration() {
        let label = |name: &str, s: &[(&str, &str)]| {
            lookup(name)
                .unwrap()
                .label(&lookup(name).unwrap().configure(&settings(s)).unwrap())
                .unwrap()
        };
        assert_eq!(label("td3", &[("preset", "report")]), "td3-report");
        assert_eq!(
            label("trqam", &[("lambda_mode", "external")]),
            "trqam-external"
        );
        assert_eq!(label("trqam", &[("hidden", "32x2")]), "trqam");
        let report = lookup("td3")
            .unwrap()
            .configure(&settings(&[("preset", "report")]))
            .unwrap();
        let facts = lookup("td3").unwrap().facts(&report, 8, 256).unwrap();
        assert_eq!(
            facts.loop_defaults,
            vec![("batch_size", 150), ("warmup_steps", 2500)]
        );
    }
}
