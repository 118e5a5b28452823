//! The fuzz targets' decode-and-validate path (`gyro_server::request_check`, see `fuzz/`) on
//! stable Rust: thousands of seeded random and mutated byte strings, each of which must be
//! answered — an error is fine, a panic or a broken protocol invariant fails the test. The seed
//! is fixed, so a failure reproduces; `GYRO_FUZZ_ITERS` raises the count for a longer soak.

use gyro_server::request_check::{self, Outcome};
use rand::{Rng, RngCore, SeedableRng};

fn iterations(default: usize) -> usize {
    std::env::var("GYRO_FUZZ_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// One libFuzzer-style mutation: flip bits, overwrite, insert, delete, duplicate or truncate.
fn mutate(rng: &mut impl Rng, input: &mut Vec<u8>, pool: &[Vec<u8>]) {
    let n = rng.random_range(1..=4);
    for _ in 0..n {
        let len = input.len();
        match rng.random_range(0..7) {
            0 if len > 0 => {
                let i = rng.random_range(0..len);
                input[i] ^= 1 << rng.random_range(0..8);
            }
            1 if len > 0 => {
                let i = rng.random_range(0..len);
                input[i] = [0, 1, 0x7f, 0x80, 0xff][rng.random_range(0..5)];
            }
            2 => {
                let i = rng.random_range(0..=len);
                input.insert(i, rng.random());
            }
            3 if len > 1 => {
                let i = rng.random_range(1..len);
                input.remove(i);
            }
            4 if len > 1 => {
                let a = rng.random_range(1..len);
                let b = rng.random_range(a..=len.min(a + 16));
                let chunk = input[a..b].to_vec();
                let at = rng.random_range(1..=len);
                input.splice(at..at, chunk);
            }
            5 if len > 1 => input.truncate(rng.random_range(1..len)),
            _ => {
                // Splice in a piece of another seed (cross-over).
                let other = &pool[rng.random_range(0..pool.len())];
                if other.len() > 1 {
                    let a = rng.random_range(1..other.len());
                    let b = rng.random_range(a..=other.len());
                    let at = rng.random_range(0..=len).max(1.min(len));
                    input.splice(at..at, other[a..b].iter().copied());
                }
            }
        }
    }
}

fn add(total: &mut Outcome, o: Outcome) {
    total.undecodable += o.undecodable;
    total.accepted += o.accepted;
    total.rejected += o.rejected;
}

/// Seeds as they are, then random bytes, then mutations of the seeds.
fn soak(seeds: Vec<Vec<u8>>, iters: usize, seed: u64, f: fn(&[u8]) -> Outcome) -> Outcome {
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut total = Outcome::default();
    for s in &seeds {
        add(&mut total, f(s));
    }
    for i in 0..iters {
        let input = if i % 4 == 0 {
            let mut v = vec![0u8; rng.random_range(0..200)];
            rng.fill_bytes(&mut v);
            v
        } else {
            let mut v = seeds[rng.random_range(0..seeds.len())].clone();
            mutate(&mut rng, &mut v, &seeds);
            v
        };
        add(&mut total, f(&input));
    }
    total
}

#[test]
fn sim_seeds_are_answered_as_the_protocol_says() {
    let seeds = request_check::sim_seeds();
    let first = request_check::sim_input(&seeds[0]);
    // create, reset, step: accepted; wrong shape, NaN, step after close: rejected; close: accepted.
    assert_eq!(
        first,
        Outcome {
            undecodable: 0,
            accepted: 4,
            rejected: 3
        }
    );
    let third = request_check::sim_input(&seeds[2]);
    assert_eq!(
        (third.accepted, third.rejected),
        (2, 1),
        "the instance limit"
    );
    assert_eq!(
        request_check::sim_input(&[0, 3, 0, 0xff, 0xff, 0xff]).undecodable,
        1
    );
}

#[test]
fn learner_seeds_are_planned_or_refused() {
    let seeds = request_check::learner_seeds();
    let outcomes: Vec<Outcome> = seeds
        .iter()
        .map(|s| request_check::learner_input(s))
        .collect();
    assert_eq!(outcomes[0].accepted, 1, "a tiny BC run is accepted");
    assert_eq!(outcomes[2].rejected, 1, "num_envs over the limit");
    assert_eq!(outcomes[3].rejected, 1, "a path as the dataset");
    assert_eq!(outcomes[4].accepted, 1, "JSON spec");
    assert_eq!(outcomes[6].undecodable, 1, "a list as a setting value");
}

#[test]
fn random_and_mutated_sim_requests_never_panic() {
    let iters = iterations(20_000);
    let total = soak(
        request_check::sim_seeds(),
        iters,
        0x51_u64,
        request_check::sim_input,
    );
    eprintln!("sim: {iters} inputs: {total:?}");
    // The mutations must reach the handler, not only the decoder.
    assert!(total.accepted > iters / 10, "{total:?}");
    assert!(total.rejected > iters / 20, "{total:?}");
    assert!(total.undecodable > 0, "{total:?}");
}

#[test]
fn random_and_mutated_learner_requests_never_panic() {
    let iters = iterations(10_000);
    let total = soak(
        request_check::learner_seeds(),
        iters,
        0x1e_u64,
        request_check::learner_input,
    );
    eprintln!("learner: {iters} inputs: {total:?}");
    assert!(total.accepted > 20, "{total:?}");
    assert!(total.rejected > 20, "{total:?}");
    assert!(total.undecodable > 0, "{total:?}");
}

/// Every seed reaches the handlers (none is rejected by the decoder). With
/// `GYRO_FUZZ_CORPUS=DIR`, the seeds are also written as cargo-fuzz's starting corpus:
/// `DIR/sim_request/seed-N` and `DIR/learner_request/seed-N` (see fuzz/README.md).
#[test]
fn seeds_decode_and_can_seed_cargo_fuzz() {
    let sets = [
        (
            "sim_request",
            request_check::sim_seeds(),
            request_check::sim_input as fn(&[u8]) -> Outcome,
        ),
        (
            "learner_request",
            request_check::learner_seeds(),
            request_check::learner_input,
        ),
    ];
    for (name, seeds, f) in &sets {
        for (i, s) in seeds.iter().enumerate() {
            let o = f(s);
            assert_eq!(
                o.undecodable,
                usize::from(*name == "learner_request" && i == 6),
                "{name} seed {i}: {o:?}"
            );
            assert!(
                o.accepted + o.rejected + o.undecodable > 0,
                "{name} seed {i}"
            );
        }
        if let Some(dir) = std::env::var_os("GYRO_FUZZ_CORPUS") {
            let dir = std::path::Path::new(&dir).join(name);
            std::fs::create_dir_all(&dir).unwrap();
            for (i, s) in seeds.iter().enumerate() {
                std::fs::write(dir.join(format!("seed-{i}")), s).unwrap();
            }
        }
    }
}
