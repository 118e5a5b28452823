//! FLOP estimates of one update by spec §8's row-forward count: a tracked forward costs F per
//! row, its parameter backward 2F, an input VJP F.

/// Floating-point operations of one row through an MLP `input → hidden… → output` (2 per
/// multiply-add).
pub fn row_flops(input: usize, hidden: &[usize], output: usize) -> f64 {
    let mut widths = vec![input];
    widths.extend_from_slice(hidden);
    widths.push(output);
    widths.windows(2).map(|w| 2.0 * (w[0] * w[1]) as f64).sum()
}

/// One TD3-style update (deterministic actor, twin critics, delayed actor step), in GFLOP: target
/// actor B·F_μ and target critics 2B·F_Q, critic fit 3·2B·F_Q, and every `delay`-th update the actor
/// fit 3B·F_μ through Q_1's forward and input VJP 2B·F_Q.
pub fn td3_update_gflop(
    (obs, act): (usize, usize),
    (actor_hidden, critic_hidden): (&[usize], &[usize]),
    delay: u64,
    batch: usize,
) -> f64 {
    let fa = row_flops(obs, actor_hidden, act);
    let fq = row_flops(obs + act, critic_hidden, 1);
    let b = batch as f64;
    (b * fa + 2.0 * b * fq + 6.0 * b * fq + (3.0 * b * fa + 2.0 * b * fq) / delay.max(1) as f64)
        / 1e9
}
