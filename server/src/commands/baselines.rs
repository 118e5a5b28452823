//! `baselines`: every classical controller of the registry ([`gyro_sim::classical`]: fl, pid,
//! fl-i) on the evaluation protocol under the nominal model, `report` and `original-code`
//! randomization, and beyond them a varying disk speed, heavier gimbals and a noisy actuator
//! ([`classical::reported_conditions`]) — the anchors the learned controllers are held
//! against — as one table or JSON;
//! with `--tune`, the reproducible gain search that chose the defaults.

use clap::Args;
use gyro_sim::classical::{self, Family, TUNING_GRID, TUNING_SEED};
use gyro_sim::eval::{EvalReport, DEFAULT_EVAL_SEED, DEFAULT_TRIALS};
use serde::Serialize;

#[derive(Args, Debug)]
pub struct BaselinesArgs {
    /// Trials per controller and condition, each from its own seeded initial condition.
    #[arg(long, default_value_t = DEFAULT_TRIALS)]
    pub trials: usize,
    /// Evaluation seed (with `--tune`: the tuning seed, default the tuning seed, not this one).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Threads for stepping the trials (0: all cores).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Print JSON: {"trials","seed","results":[{"controller","condition","report"}]} (with
    /// `--tune`: {"trials","seed","grid","families":[{"family","chosen","best":[…]}]}).
    #[arg(long)]
    pub json: bool,
    /// Rerun the gain search of the PID and FL-I defaults (grid σ_θ × σ_φ = 1 … 12 s⁻¹, mean
    /// success over the three conditions on the tuning seed) instead of evaluating.
    #[arg(long)]
    pub tune: bool,
}

/// One controller under one condition.
#[derive(Serialize)]
struct Row {
    controller: &'static str,
    condition: &'static str,
    report: EvalReport,
}

#[derive(Serialize)]
struct Baselines {
    trials: usize,
    seed: u64,
    results: Vec<Row>,
}

pub fn run(args: BaselinesArgs) -> anyhow::Result<()> {
    if args.tune {
        return tune(&args);
    }
    let seed = args.seed.unwrap_or(DEFAULT_EVAL_SEED);
    let mut results = Vec::new();
    for condition in classical::reported_conditions() {
        for r in classical::evaluate_all(&condition.env, args.trials, seed, args.threads)? {
            results.push(Row {
                controller: r.controller,
                condition: condition.name,
                report: r.report,
            });
        }
    }
    let baselines = Baselines {
        trials: args.trials,
        seed,
        results,
    };
    if args.json {
        println!("{}", serde_json::to_string(&baselines)?);
    } else {
        print!("{}", table(&baselines));
    }
    Ok(())
}

fn table(b: &Baselines) -> String {
    let opt = |v: Option<f64>, digits: usize| v.map_or("—".into(), |x| format!("{x:.digits$}"));
    let mut out = format!(
        "classical baselines — {} trials per row, seed {:#X}, bound ±0.05 rad, control variation per control step\n\n\
         | controller | condition | success [%] | MSSE θ / φ [rad] | settling θ / φ [s] | control variation θ / φ [V/step] | MAE θ / φ [rad] |\n\
         |---|---|---:|---:|---:|---:|---:|\n",
        b.trials, b.seed
    );
    for row in &b.results {
        let r = &row.report;
        out.push_str(&format!(
            "| {} | {} | {:.1} | {} / {} | {} / {} | {:.3} / {:.3} | {:.4} / {:.4} |\n",
            row.controller,
            row.condition,
            100.0 * r.success_rate,
            opt(r.theta.msse, 4),
            opt(r.phi.msse, 4),
            opt(r.theta.settling_time, 2),
            opt(r.phi.settling_time, 2),
            r.theta.u_variation,
            r.phi.u_variation,
            r.theta.mae,
            r.phi.mae,
        ));
    }
    out
}

#[derive(Serialize)]
struct FamilyTuning {
    family: &'static str,
    /// The defaults this build ships.
    chosen: [f64; 2],
    /// The best candidates, best first.
    best: Vec<classical::Candidate>,
}

fn tune(args: &BaselinesArgs) -> anyhow::Result<()> {
    let seed = args.seed.unwrap_or(TUNING_SEED);
    let mut families = Vec::new();
    for (family, chosen) in [
        (Family::Pid, classical::PID_SIGMA),
        (Family::FlIntegral, classical::FL_I_SIGMA),
    ] {
        let mut ranked = classical::tune(family, &TUNING_GRID, args.trials, seed, args.threads)?;
        ranked.truncate(10);
        families.push(FamilyTuning {
            family: family.name(),
            chosen,
            best: ranked,
        });
    }
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "trials": args.trials,
                "seed": seed,
                "grid": TUNING_GRID,
                "families": families,
            })
        );
        return Ok(());
    }
    let names: Vec<&str> = classical::conditions().iter().map(|c| c.name).collect();
    println!(
        "tuning — {} trials per condition, seed {seed:#x}, grid σ ∈ {{{}}} per axis, objective: mean success over {}, ties by mean MAE\n",
        args.trials,
        TUNING_GRID.map(|s| s.to_string()).join(", "),
        names.join(", ")
    );
    for f in &families {
        println!(
            "{} (this build's defaults: σ = {:?}; best first)\n\n| σ_θ | σ_φ | mean success [%] | {} [%] | mean MAE [rad] |\n|{}",
            f.family,
            f.chosen,
            names.join(" [%] | "),
            "---:|".repeat(names.len() + 4)
        );
        for c in &f.best {
            let per: Vec<String> = c
                .success
                .iter()
                .map(|s| format!("{:.1}", 100.0 * s))
                .collect();
            println!(
                "| {} | {} | {:.2} | {} | {:.4} |",
                c.sigma[0],
                c.sigma[1],
                100.0 * c.mean_success,
                per.join(" | "),
                c.mean_mae
            );
        }
        let winner = f.best[0].sigma;
        println!(
            "\n{}: the search picks σ = {winner:?}{}\n",
            f.family,
            if winner == f.chosen {
                ", the defaults"
            } else {
                " — NOT this build's defaults"
            }
        );
    }
    Ok(())
}
