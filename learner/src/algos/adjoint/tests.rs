use super::*;
use crate::algos::kit::testkit::am::*;
use crate::rng::{seeded, uniform};

fn vec_f64(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn t64(v: Vec<f64>, shape: &[usize]) -> Tensor {
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn close(a: &[f64], b: &[f64], tol: f64, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let scale = 1.0f64.max(x.abs()).max(y.abs());
        assert!((x - y).abs() <= tol * scale, "{what}[{i}]: {x} vs {y}");
    }
}

/// An f64 flow on [s; x; τ] with `hidden` widths (empty: linear, v = x·W_x + s·W_s + τ·w + b).
fn flow64(obs: usize, hidden: &[usize], ln: bool, seed: u64) -> (ParamStore, FlowPolicy) {
    let mut store = ParamStore::new(DType::F64, &Device::Cpu).unwrap();
    let cfg = FlowConfig {
        obs_dim: obs,
        act_dim: 2,
        hidden: hidden.to_vec(),
        layer_norm: ln,
        steps: 4,
        ..FlowConfig::default()
    };
    let p = FlowPolicy::new(&mut store, "v", &cfg, &mut seeded(seed)).unwrap();
    (store, p)
}

/// Sets a linear flow's weight [obs + 3, 2] and bias so that v(s, x, τ) = A x + w τ + b
/// (column form; the layer computes x·W, so W_x = Aᵀ) and s has no effect.
fn set_linear(store: &ParamStore, obs: usize, a: &M2, w: [f64; 2], b: [f64; 2]) {
    let mut wt = vec![0.0; (obs + 3) * 2];
    for i in 0..2 {
        for j in 0..2 {
            // row obs + i (input x_i), column j (output v_j): A[j][i]
            wt[(obs + i) * 2 + j] = a[j][i];
        }
    }
    wt[(obs + 2) * 2] = w[0];
    wt[(obs + 2) * 2 + 1] = w[1];
    store
        .get("v.0.weight")
        .unwrap()
        .set(&t64(wt, &[obs + 3, 2]))
        .unwrap();
    store
        .get("v.0.bias")
        .unwrap()
        .set(&t64(b.to_vec(), &[2]))
        .unwrap();
}

fn mm(a: &M2, b: &M2) -> M2 {
    let mut o = [[0.0; 2]; 2];
    for i in 0..2 {
        for j in 0..2 {
            o[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j];
        }
    }
    o
}

fn tr(a: &M2) -> M2 {
    [[a[0][0], a[1][0]], [a[0][1], a[1][1]]]
}

/// Spec §7: for v_0(x, τ) = A x + c the lean adjoint has a closed form. J_k = 2A − I/(τ_k + h)
/// for every x, so ã_k = Π_{j=k}^{K−1}(I + hJ_jᵀ)ã_K, and with A = V·diag(α)·V⁻¹ (not
/// symmetric, so a transposition error shows) I + hJ_jᵀ = V⁻ᵀ·diag(j/(j+1) + 2hα)·Vᵀ, giving
/// ã_k = V⁻ᵀ·diag(Π_j (j/(j+1) + 2hα_i))·Vᵀ·ã_K.
#[test]
fn lean_adjoint_matches_the_closed_form_for_a_linear_reference() {
    let v: M2 = [[1.0, 0.5], [-0.3, 1.0]];
    let alpha = [0.7, -1.3];
    let a = mm(&mm(&v, &[[alpha[0], 0.0], [0.0, alpha[1]]]), &inv(&v));
    assert!((a[0][1] - a[1][0]).abs() > 0.1, "A must not be symmetric");
    let (store, p) = flow64(3, &[], false, 1);
    set_linear(&store, 3, &a, [0.4, -0.2], [0.1, 0.3]);
    let steps = 8;
    let h = 1.0 / steps as f64;
    let b = 5;
    let mut rng = seeded(2);
    let s = normal(&mut rng, (b, 3), DType::F64, &Device::Cpu).unwrap();
    // the states do not matter for a linear field; random ones prove it
    let xs: Vec<Tensor> = (0..steps)
        .map(|_| normal(&mut rng, (b, 2), DType::F64, &Device::Cpu).unwrap())
        .collect();
    let a_k = normal(&mut rng, (b, 2), DType::F64, &Device::Cpu).unwrap();
    let adj = lean_adjoint(&p.net().detached(), &s, &xs, &a_k).unwrap();
    assert_eq!(adj.len(), steps);
    let terminal = vec_f64(&a_k);
    let closed = |k: usize, mat: &M2| -> Vec<f64> {
        // V⁻ᵀ diag(Π) Vᵀ for the eigen-decomposition of `mat`'s transpose partner
        let _ = mat;
        let prod: Vec<f64> = (0..2)
            .map(|i| {
                (k..steps)
                    .map(|j| j as f64 / (j + 1) as f64 + 2.0 * h * alpha[i])
                    .product()
            })
            .collect();
        let m = mm(
            &mm(&tr(&inv(&v)), &[[prod[0], 0.0], [0.0, prod[1]]]),
            &tr(&v),
        );
        (0..b)
            .flat_map(|r| mv(&m, [terminal[2 * r], terminal[2 * r + 1]]))
            .collect()
    };
    for (k, ak) in adj.iter().enumerate() {
        close(&vec_f64(ak), &closed(k, &a), 1e-12, &format!("ã_{k}"));
    }
    // The check can fail: the product with A in place of Aᵀ is far off.
    let prod: Vec<f64> = (0..2)
        .map(|i| {
            (0..steps)
                .map(|j| j as f64 / (j + 1) as f64 + 2.0 * h * alpha[i])
                .product()
        })
        .collect();
    let wrong = mm(&mm(&v, &[[prod[0], 0.0], [0.0, prod[1]]]), &inv(&v));
    let w: Vec<f64> = (0..b)
        .flat_map(|r| mv(&wrong, [terminal[2 * r], terminal[2 * r + 1]]))
        .collect();
    let err = vec_f64(&adj[0])
        .iter()
        .zip(&w)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    assert!(err > 1e-3, "A vs Aᵀ must be distinguishable, diff {err}");
}

/// ⟨c, f(x)⟩ central differences in x for f: [B, 2] → [B, 2] or [B].
fn fd<F: Fn(&Tensor) -> Tensor>(f: F, x: &Tensor, c: Option<&Tensor>) -> Vec<f64> {
    let xv = vec_f64(x);
    let eps = 1e-6;
    let obj = |v: Vec<f64>| -> f64 {
        let y = f(&t64(v, x.dims()));
        let y = match c {
            Some(c) => y.mul(c).unwrap(),
            None => y,
        };
        y.sum_all().unwrap().to_scalar::<f64>().unwrap()
    };
    (0..xv.len())
        .map(|i| {
            let mut p = xv.clone();
            p[i] += eps;
            let mut m = xv.clone();
            m[i] -= eps;
            (obj(p) - obj(m)) / (2.0 * eps)
        })
        .collect()
}

/// Spec §7 gradients: the adjoint's VJP through v_0, the whole K-step adjoint along a base
/// trajectory, and ∇_a mean_e Q̄_e(s, clip a), each against central differences in f64.
#[test]
fn vjps_match_finite_differences() {
    let dev = Device::Cpu;
    for ln in [false, true] {
        let (store, p) = flow64(3, &[16, 16], ln, 3);
        let mut rng = seeded(4);
        for (name, var) in store.iter() {
            if name.contains("ln_") {
                let n = normal(&mut rng, var.dims(), DType::F64, &dev).unwrap();
                var.set(&(var.as_tensor() + (n * 0.3).unwrap()).unwrap())
                    .unwrap();
            }
        }
        let w = p.net().detached();
        let b = 4;
        let s = normal(&mut rng, (b, 3), DType::F64, &dev).unwrap();
        let x = normal(&mut rng, (b, 2), DType::F64, &dev).unwrap();
        let a = normal(&mut rng, (b, 2), DType::F64, &dev).unwrap();
        let t = 0.35;
        let got = vec_f64(&adjoint_vjp(&w, &s, &x, t, &a).unwrap());
        let f = |xx: &Tensor| {
            let col = time_column(t, b, DType::F64, &dev).unwrap();
            (velocity(&w, &s, xx, &col).unwrap() * 2.0)
                .unwrap()
                .sub(&(xx / t).unwrap())
                .unwrap()
        };
        close(
            &got,
            &fd(f, &x, Some(&a)),
            1e-7,
            &format!("J(x)ᵀa (ln {ln})"),
        );

        // Along the base map Φ_k(x) = x + h(2v_0(x, τ_k + h) − x/(τ_k + h)) the lean adjoint
        // is the exact gradient of ⟨ã_K, Φ_{K−1}∘…∘Φ_0(x_0)⟩.
        let steps = 5;
        let h = 1.0 / steps as f64;
        let phi = |k: usize, xx: &Tensor| -> Tensor {
            let tk = k as f64 * h + h;
            let col = time_column(tk, b, DType::F64, &dev).unwrap();
            let drift = (velocity(&w, &s, xx, &col).unwrap() * 2.0)
                .unwrap()
                .sub(&(xx / tk).unwrap())
                .unwrap();
            (xx + (drift * h).unwrap()).unwrap()
        };
        let mut xs = vec![x.clone()];
        for k in 0..steps - 1 {
            let next = phi(k, xs.last().unwrap());
            xs.push(next);
        }
        let adj = lean_adjoint(&w, &s, &xs, &a).unwrap();
        let chain = |x0: &Tensor| {
            let mut y = x0.clone();
            for k in 0..steps {
                y = phi(k, &y);
            }
            y
        };
        close(
            &vec_f64(&adj[0]),
            &fd(chain, &x, Some(&a)),
            1e-7,
            &format!("ã_0 along the base map (ln {ln})"),
        );
    }

    // The critic's action gradient, an ensemble of 3 with LayerNorm; the clip zeroes the
    // gradient of out-of-range components.
    let mut store = ParamStore::new(DType::F64, &dev).unwrap();
    let mut rng = seeded(5);
    let q = Mlp::new_ensemble(
        &mut store,
        "q",
        &MlpConfig::new(5, &[16, 16], 1).with_layer_norm(true),
        3,
        &mut rng,
    )
    .unwrap();
    let s = normal(&mut rng, (4, 3), DType::F64, &dev).unwrap();
    let x = t64(vec![0.3, -0.5, 1.3, 0.2, -0.9, -1.7, 0.05, 0.95], &[4, 2]);
    let w = q.detached();
    let (g, value) = critic_action_grad(&w, &s, &x).unwrap();
    let f = |xx: &Tensor| {
        let a = xx.clamp(-1.0, 1.0).unwrap();
        w.forward_cat(&[&s, &a]).unwrap().mean(0).unwrap()
    };
    let expect = fd(f, &x, None);
    close(&vec_f64(&g), &expect, 1e-7, "∇_a mean_e Q_e(s, clip a)");
    let gv = vec_f64(&g);
    assert!(
        gv[2] == 0.0 && gv[5] == 0.0 && gv[0] != 0.0,
        "clip mask: {gv:?}"
    );
    close(
        &vec_f64(&value),
        &vec_f64(&f(&x).squeeze(1).unwrap()),
        1e-12,
        "mean Q",
    );
}

/// Spec §7 KL, per sample: D̂ equals Σ_k KL(N(m_θ, g_k²hI) ‖ N(m_0, g_k²hI)) of the
/// discretized transitions out of the visited X_k (means computed in full, x/(τ+h) terms
/// included), averaged over the batch; L_AM equals its definition row by row.
#[test]
fn kl_estimate_is_the_gaussian_transition_kl() {
    let dev = Device::Cpu;
    let (_s1, theta) = flow64(1, &[16], false, 6);
    let (_s2, v0) = flow64(1, &[16], false, 7);
    let (tw, vw) = (theta.net().detached(), v0.net().detached());
    let steps = 6;
    let b = 7;
    let h = 1.0 / steps as f64;
    let mut rng = seeded(8);
    let s = normal(&mut rng, (b, 1), DType::F64, &dev).unwrap();
    let x0 = normal(&mut rng, (b, 2), DType::F64, &dev).unwrap();
    let noise = normal(&mut rng, (steps - 1, b, 2), DType::F64, &dev).unwrap();
    let roll = controlled_rollout(&tw, &vw, &s, &x0, &noise, steps).unwrap();
    let adj: Vec<Tensor> = (0..steps)
        .map(|_| normal(&mut rng, (b, 2), DType::F64, &dev).unwrap())
        .collect();
    let sigma_scale = 0.7;
    let terms = adjoint_matching(&tw, &vw, &s, &roll.xs, &adj, sigma_scale, 0.0).unwrap();
    let (mut kl, mut am) = (0.0, 0.0);
    for (k, (x, a_k)) in roll.xs.iter().zip(&adj).enumerate() {
        let tau = k as f64 * h;
        let col = time_column(tau, b, DType::F64, &dev).unwrap();
        let mean = |w: &MlpWeights| {
            let v = velocity(w, &s, x, &col).unwrap();
            let drift = (v * 2.0).unwrap().sub(&(x / (tau + h)).unwrap()).unwrap();
            vec_f64(&(x + (drift * h).unwrap()).unwrap())
        };
        let (mt, m0) = (mean(&tw), mean(&vw));
        let g2h = memoryless_g(k, steps).powi(2) * h;
        let vt = vec_f64(&velocity(&tw, &s, x, &col).unwrap());
        let vb = vec_f64(&velocity(&vw, &s, x, &col).unwrap());
        let ak = vec_f64(a_k);
        let sig = memoryless_g(k, steps) * sigma_scale;
        for i in 0..2 * b {
            kl += (mt[i] - m0[i]).powi(2) / (2.0 * g2h) / b as f64;
            am += (2.0 * (vt[i] - vb[i]) / sig + sig * ak[i]).powi(2) / b as f64;
        }
    }
    assert!(kl > 1e-3, "the two fields must differ");
    assert!(
        (terms.kl - kl).abs() <= 1e-10 * kl,
        "D̂ {} vs Gaussian KL {kl}",
        terms.kl
    );
    assert!(
        (terms.am_loss - am).abs() <= 1e-10 * am,
        "L_AM {} vs {am}",
        terms.am_loss
    );
    // with the penalty the loss is L_AM + λ·D̂
    let pen = adjoint_matching(&tw, &vw, &s, &roll.xs, &adj, sigma_scale, 2.5).unwrap();
    let l = pen.loss.to_scalar::<f64>().unwrap();
    assert!((l - (am + 2.5 * kl)).abs() <= 1e-10 * l);
}

/// Spec §7 KL, in expectation: with affine v_θ and v_0 every X_k of the controlled rollout is
/// Gaussian with a mean and covariance propagated exactly
/// (m_{k+1} = M_k m_k + 2h(w_θτ_k + b_θ), C_{k+1} = M_k C_k M_kᵀ + g_k²h I,
/// M_k = k/(k+1)·I + 2hA_θ), so E[D̂] = Σ_k (2h/g_k²)(‖D m_k + e_k‖² + tr(D C_k Dᵀ)) with
/// D = A_θ − A_0, e_k = (w_θ − w_0)τ_k + b_θ − b_0. The batch mean of D̂, the covariance of
/// X_{K−1} (the noise scale) and the mean of X_K (the deterministic base step) match it.
#[test]
fn rollout_and_kl_match_the_gaussian_propagation_for_affine_fields() {
    let dev = Device::Cpu;
    let (st, theta) = flow64(1, &[], false, 9);
    let (s0, v0) = flow64(1, &[], false, 10);
    let at: M2 = [[-0.4, 0.3], [0.1, 0.2]];
    let a0: M2 = [[-0.1, 0.0], [0.2, -0.3]];
    let (wt, bt) = ([0.5, -0.3], [0.2, 0.1]);
    let (w0, b0) = ([0.1, 0.2], [-0.1, 0.3]);
    set_linear(&st, 1, &at, wt, bt);
    set_linear(&s0, 1, &a0, w0, b0);
    let steps = 5;
    let h = 1.0 / steps as f64;
    let b = 40_000;
    let mut rng = seeded(11);
    let s = uniform(&mut rng, -1.0, 1.0, (b, 1), DType::F64, &dev).unwrap();
    let x0 = normal(&mut rng, (b, 2), DType::F64, &dev).unwrap();
    let noise = normal(&mut rng, (steps - 1, b, 2), DType::F64, &dev).unwrap();
    let (tw, vw) = (theta.net().detached(), v0.net().detached());
    let roll = controlled_rollout(&tw, &vw, &s, &x0, &noise, steps).unwrap();
    let zeros: Vec<Tensor> = roll.xs.iter().map(|x| x.zeros_like().unwrap()).collect();
    let kl_mc = adjoint_matching(&tw, &vw, &s, &roll.xs, &zeros, 1.0, 0.0)
        .unwrap()
        .kl;
    let d = add(&at, &a0, -1.0);
    let (mut m, mut c) = ([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]]);
    let mut kl = 0.0;
    for k in 0..steps {
        let tau = k as f64 * h;
        let g2 = memoryless_g(k, steps).powi(2);
        let e = [
            (wt[0] - w0[0]) * tau + bt[0] - b0[0],
            (wt[1] - w0[1]) * tau + bt[1] - b0[1],
        ];
        let dm = mv(&d, m);
        let r = [dm[0] + e[0], dm[1] + e[1]];
        let dcd = mm(&mm(&d, &c), &tr(&d));
        kl += 2.0 * h / g2 * (r[0] * r[0] + r[1] * r[1] + dcd[0][0] + dcd[1][1]);
        if k + 1 < steps {
            let mk = add(
                &[
                    [k as f64 / (k + 1) as f64, 0.0],
                    [0.0, k as f64 / (k + 1) as f64],
                ],
                &at,
                2.0 * h,
            );
            let mm_ = mv(&mk, m);
            m = [
                mm_[0] + 2.0 * h * (wt[0] * tau + bt[0]),
                mm_[1] + 2.0 * h * (wt[1] * tau + bt[1]),
            ];
            c = add(
                &mm(&mm(&mk, &c), &tr(&mk)),
                &[[1.0, 0.0], [0.0, 1.0]],
                g2 * h,
            );
        }
    }
    assert!(
        (kl_mc / kl - 1.0).abs() < 0.02,
        "MC D̂ {kl_mc} vs closed form {kl}"
    );
    let (mx, cx) = moments(&roll.xs[steps - 1]);
    for i in 0..2 {
        assert!(
            (mx[i] - m[i]).abs() < 0.02,
            "mean of X_(K−1) {mx:?} vs {m:?}"
        );
        for j in 0..2 {
            assert!(
                (cx[i][j] - c[i][j]).abs() < 0.03 * c[i][i].max(c[j][j]),
                "cov {cx:?} vs {c:?}"
            );
        }
    }
    let tau = (steps - 1) as f64 * h;
    let mk = add(&[[1.0, 0.0], [0.0, 1.0]], &a0, h);
    let mt = mv(&mk, m);
    let mt = [
        mt[0] + h * (w0[0] * tau + b0[0]),
        mt[1] + h * (w0[1] * tau + b0[1]),
    ];
    let (mterm, _) = moments(&roll.terminal);
    for i in 0..2 {
        assert!(
            (mterm[i] - mt[i]).abs() < 0.02,
            "mean of X_K {mterm:?} vs {mt:?}"
        );
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(default)]
struct Outer {
    #[serde(flatten)]
    am: AmConfig,
    extra: f64,
}

#[test]
fn key_value_configuration() {
    let mut c = Outer::default();
    set_config_field(&mut c, "lr", "1e-3").unwrap();
    set_config_field(&mut c, "hidden", "64x2").unwrap();
    set_config_field(&mut c, "critic_hidden", "32,16").unwrap();
    set_config_field(&mut c, "aggregate", "min").unwrap();
    set_config_field(&mut c, "critic_layer_norm", "false").unwrap();
    set_config_field(&mut c, "flow_steps", "4").unwrap();
    set_config_field(&mut c, "extra", "2").unwrap();
    apply_assignments(&mut c, ["rho = 0.25", "activation=relu"]).unwrap();
    assert_eq!(c.am.lr, 1e-3);
    assert_eq!(c.am.hidden, vec![64, 64]);
    assert_eq!(c.am.critic_hidden, vec![32, 16]);
    assert_eq!(c.am.aggregate, Aggregate::Min);
    assert!(!c.am.critic_layer_norm);
    assert_eq!((c.am.flow_steps, c.extra, c.am.rho), (4, 2.0, 0.25));
    assert_eq!(c.am.activation, Activation::Relu);
    let e = set_config_field(&mut c, "lrr", "1")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("unknown configuration key `lrr`") && e.contains("lr,"),
        "{e}"
    );
    for (k, v) in [
        ("lr", "fast"),
        ("flow_steps", "2.5"),
        ("flow_steps", "-1"),
        ("aggregate", "max"),
        ("critic_layer_norm", "yes"),
        ("hidden", "64xq"),
        ("lr", "nan"),
    ] {
        let before = c.clone();
        let e = set_config_field(&mut c, k, v).unwrap_err().to_string();
        assert!(e.contains(k) && e.contains(v), "{k}={v}: {e}");
        assert_eq!(
            c, before,
            "a failed assignment leaves the configuration alone"
        );
    }
    assert!(apply_assignments(&mut c, ["lr"]).is_err());
    let j = serde_json::to_string(&c).unwrap();
    assert_eq!(config_from_json::<Outer>(&j).unwrap(), c);
    assert!(config_from_json::<Outer>(r#"{"lr": 0.1, "bogus": 1}"#).is_err());
    assert_eq!(
        config_from_json::<Outer>(r#"{"lr": 0.5}"#).unwrap().am.lr,
        0.5
    );
}

/// The hand-written TD gradient equals candle's autograd of [`td_loss`] for an ensemble
/// with LayerNorm under every aggregation; the values agree too.
#[test]
fn hand_written_td_gradient_equals_autograd() {
    let dev = Device::Cpu;
    let mut rng = seeded(31);
    let mut store = ParamStore::new(DType::F64, &dev).unwrap();
    let cfg = MlpConfig::new(5, &[12, 10], 1).with_layer_norm(true);
    let critic = Mlp::new_ensemble(&mut store, "q", &cfg, 3, &mut rng).unwrap();
    let target_store = store.deep_copy().unwrap();
    let target = critic.bind(&target_store).unwrap();
    for (_, v) in target_store.iter() {
        let n = normal(&mut rng, v.dims(), DType::F64, &dev).unwrap();
        v.set(&(v.as_tensor() + (n * 0.1).unwrap()).unwrap())
            .unwrap();
    }
    let b = 7;
    let t =
        |shape: &[usize], rng: &mut RunRng| normal(rng, shape.to_vec(), DType::F64, &dev).unwrap();
    let (s, a, r, s2, a2) = (
        t(&[b, 3], &mut rng),
        t(&[b, 2], &mut rng),
        t(&[b], &mut rng),
        t(&[b, 3], &mut rng),
        t(&[b, 2], &mut rng),
    );
    let done = t64(vec![0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0], &[b]);
    for how in [Aggregate::MeanStd, Aggregate::Min, Aggregate::Mean] {
        let inputs = || TdInputs {
            s: &s,
            a: &a,
            r: &r,
            done: &done,
            s2: &s2,
            a2: &a2,
        };
        let (loss, q_ref) = td_loss(&critic, &target, inputs(), how, 0.5, 0.9).unwrap();
        let auto = loss.backward().unwrap();
        let (value, q_mean, lg) = td_loss_grads(&critic, &target, inputs(), how, 0.5, 0.9).unwrap();
        let reference = scalar(&loss).unwrap();
        assert!(
            (value - reference).abs() <= 1e-12 * reference,
            "{how:?}: L_Q"
        );
        assert!((q_mean - q_ref).abs() <= 1e-12 * q_ref.abs().max(1.0));
        let mut grads = GradStore::default();
        critic.insert_grads(&mut grads, lg).unwrap();
        for (name, var) in store.iter() {
            let x = vec_f64(auto.get(var.as_tensor()).unwrap());
            let o = vec_f64(grads.get(var.as_tensor()).unwrap());
            assert!(x.iter().any(|g| g.abs() > 1e-8), "{name}: zero gradient");
            close(&o, &x, 1e-10, &format!("{how:?}: ∂L_Q/∂{name}"));
        }
    }
}

/// The hand-written adjoint-matching gradient (rollout passes reused, v_θ's parameter
/// backward by hand) equals candle's autograd of the reference [`adjoint_matching`] loss,
/// with and without the external-λ penalty and with LayerNorm; the values agree too.
#[test]
fn hand_written_adjoint_matching_gradient_equals_autograd() {
    let dev = Device::Cpu;
    for (ln, penalty) in [(false, 0.0), (false, 2.5), (true, 0.0), (true, 1.5)] {
        let (theta_store, theta) = flow64(3, &[16, 12], ln, 21);
        let (_s2, v0) = flow64(3, &[16, 12], ln, 22);
        let (tw, vw) = (theta.net().detached(), v0.net().detached());
        let (steps, b) = (5, 6);
        let mut rng = seeded(23);
        let s = normal(&mut rng, (b, 3), DType::F64, &dev).unwrap();
        let x0 = normal(&mut rng, (b, 2), DType::F64, &dev).unwrap();
        let noise = normal(&mut rng, (steps - 1, b, 2), DType::F64, &dev).unwrap();
        let roll = controlled_rollout(&tw, &vw, &s, &x0, &noise, steps).unwrap();
        let adj: Vec<Tensor> = (0..steps)
            .map(|_| normal(&mut rng, (b, 2), DType::F64, &dev).unwrap())
            .collect();
        let reference = adjoint_matching(
            &theta.net().weights(),
            &vw,
            &s,
            &roll.xs,
            &adj,
            0.8,
            penalty,
        )
        .unwrap();
        let auto = reference.loss.backward().unwrap();
        let vb = reference_velocities(&vw, &s, &roll.xs).unwrap();
        let ours = adjoint_matching_grads(&tw, &vb, &s, &roll, &adj, 0.8, penalty).unwrap();
        assert!((ours.am_loss - reference.am_loss).abs() <= 1e-12 * reference.am_loss);
        assert!((ours.kl - reference.kl).abs() <= 1e-12 * reference.kl.max(1e-300));
        let mut grads = GradStore::default();
        theta.net().insert_grads(&mut grads, ours.grads).unwrap();
        for (name, var) in theta_store.iter() {
            let a = vec_f64(auto.get(var.as_tensor()).unwrap());
            let o = vec_f64(grads.get(var.as_tensor()).unwrap());
            assert!(a.iter().any(|g| g.abs() > 1e-6), "{name}: gradient is zero");
            close(&o, &a, 1e-10, &format!("∂L/∂{name} (ln {ln}, λ {penalty})"));
        }
    }
}

/// Two lanes of rows, merged with their row weights, give the whole batch's gradients and
/// telemetry (up to f32 rounding: the sums run in another order), with uneven halves.
#[test]
fn two_lanes_give_the_whole_batchs_gradients_and_telemetry() {
    let mut rng = seeded(5);
    let config = AmConfig {
        hidden: vec![32, 32],
        critic_hidden: vec![32, 32],
        ..AmConfig::default()
    };
    let core = AmCore::new(&config, &mut rng).unwrap();
    let rows = 71;
    assert_eq!(row_lanes(rows), vec![(0, 36), (36, 35)]);
    let batch = random_batch(&mut rng, rows).unwrap();
    let (d, dev) = (2, Device::Cpu);
    let x0 = normal(&mut rng, (rows, d), DType::F32, &dev).unwrap();
    let draws = UpdateDraws {
        bc_x0: normal(&mut rng, (rows, d), DType::F32, &dev).unwrap(),
        bc_t: uniform(&mut rng, 0.0, 1.0, (rows, 1), DType::F32, &dev).unwrap(),
        x0: normal(&mut rng, (rows, d), DType::F32, &dev).unwrap(),
        noise: normal(&mut rng, (9, rows, d), DType::F32, &dev).unwrap(),
    };
    let scales = AmScales {
        adjoint: 1.0,
        sigma: 0.7,
        kl_penalty: 0.3,
    };
    let whole = core
        .lane(&batch, Some(&x0), &draws, scales, None, true)
        .unwrap();
    let split: Vec<(usize, Lane)> = row_lanes(rows)
        .into_iter()
        .map(|(start, n)| {
            let lane = core
                .lane(
                    &batch.rows(start, n).unwrap(),
                    Some(&x0.narrow(0, start, n).unwrap()),
                    &draws.rows(start, n).unwrap(),
                    scales,
                    None,
                    false,
                )
                .unwrap();
            (n, lane)
        })
        .collect();
    let stores = [&core.critic_store, &core.bc_store, &core.policy_store];
    let merged = merge_lane_grads(split.iter().map(|(n, l)| (*n, &l.grads)), &stores).unwrap();
    for store in stores {
        for (name, var) in store.iter() {
            let want = vec_f64(whole.grads.get(var.as_tensor()).unwrap());
            let got = vec_f64(merged.get(var.as_tensor()).unwrap());
            let size = want.iter().fold(0f64, |m, g| m.max(g.abs()));
            assert!(size > 1e-6, "{name}: gradient is zero");
            let scaled = |v: &[f64]| v.iter().map(|g| g / size).collect::<Vec<_>>();
            close(&scaled(&got), &scaled(&want), 1e-4, name);
        }
    }
    let mean = |f: &dyn Fn(&Lane) -> f64| {
        split
            .iter()
            .map(|(n, lane)| *n as f64 / rows as f64 * f(lane))
            .sum::<f64>()
    };
    let telemetry = |l: &Lane| {
        let (q, p) = (l.critic.unwrap(), &l.policy);
        [q.0, q.1, p.bc_value, p.am_loss, p.kl, p.adjoint_norm]
    };
    let want = telemetry(&whole);
    let got: Vec<f64> = (0..want.len())
        .map(|i| mean(&|l: &Lane| telemetry(l)[i]))
        .collect();
    close(
        &got,
        &want,
        1e-5,
        "telemetry (L_Q, mean Q, L_BC, L_AM, D̂, |ã_K|)",
    );
}

/// Where an update's time goes, phase by phase, at the default 256×3 / E = 2 / B = 256 / K = 10
/// or at `GYRO_PROFILE_HIDDEN` (e.g. `64x2`, every network) and `GYRO_PROFILE_BATCH` (run with `RAYON_NUM_THREADS=1 cargo
/// test --release -p gyro-learner phase_profile -- --ignored --nocapture`; the halves overlap
/// inside `update`, so its line is less than their sum).
#[test]
#[ignore]
fn phase_profile() {
    use std::time::Instant;
    let mut rng = seeded(3);
    let mut config = AmConfig::default();
    if let Ok(hidden) = std::env::var("GYRO_PROFILE_HIDDEN") {
        let widths: Vec<usize> = hidden.split('x').map(|w| w.parse().unwrap()).collect();
        let widths = match widths[..] {
            [width, depth] => vec![width; depth],
            _ => panic!("GYRO_PROFILE_HIDDEN is WIDTHxDEPTH, got {hidden}"),
        };
        config.hidden = widths.clone();
        config.critic_hidden = widths;
    }
    let mut core = AmCore::new(&config, &mut rng).unwrap();
    let rows = std::env::var("GYRO_PROFILE_BATCH").map_or(256, |b| b.parse().unwrap());
    let batch = random_batch(&mut rng, rows).unwrap();
    let scales = AmScales {
        adjoint: 1.0,
        sigma: 1.0,
        kl_penalty: 0.0,
    };
    let reps = 40;
    let mut totals: Vec<(&'static str, f64)> = Vec::new();
    fn add(totals: &mut Vec<(&'static str, f64)>, name: &'static str, t: Instant) {
        let ms = t.elapsed().as_secs_f64() * 1e3;
        match totals.iter_mut().find(|(n, _)| *n == name) {
            Some((_, v)) => *v += ms,
            None => totals.push((name, ms)),
        }
    }
    for rep in 0..reps + 2 {
        let (b, d) = (rows, 2);
        let dev = Device::Cpu;
        let x0c = normal(&mut rng, (b, d), DType::F32, &dev).unwrap();
        let draws = UpdateDraws {
            bc_x0: normal(&mut rng, (b, d), DType::F32, &dev).unwrap(),
            bc_t: uniform(&mut rng, 0.0, 1.0, (b, 1), DType::F32, &dev).unwrap(),
            x0: normal(&mut rng, (b, d), DType::F32, &dev).unwrap(),
            noise: normal(&mut rng, (9, b, d), DType::F32, &dev).unwrap(),
        };
        let t = Instant::now();
        let (_, _, gc) = core.critic_loss(&batch, &x0c).unwrap();
        add(&mut totals, "critic: target sampling + TD + backward", t);
        let s = core.tensor(&batch.observations).unwrap();
        let (theta_d, v0_d) = (core.policy.net().detached(), core.v0.net().detached());
        let t = Instant::now();
        let roll = controlled_rollout(&theta_d, &v0_d, &s, &draws.x0, &draws.noise, 10).unwrap();
        add(&mut totals, "policy: controlled rollout (taped)", t);
        let t = Instant::now();
        let grad = critic_action_grad(&core.critic_target.detached(), &s, &roll.terminal)
            .unwrap()
            .0;
        add(&mut totals, "policy: critic action gradient", t);
        let t = Instant::now();
        let adjoints = lean_adjoint(&v0_d, &s, &roll.xs, &(grad * -1.0).unwrap()).unwrap();
        add(&mut totals, "policy: lean adjoint (K VJPs)", t);
        let t = Instant::now();
        let vb = reference_velocities(&v0_d, &s, &roll.xs).unwrap();
        adjoint_matching_grads(&theta_d, &vb, &s, &roll, &adjoints, 1.0, 0.0).unwrap();
        add(&mut totals, "policy: adjoint matching + hand backward", t);
        let t = Instant::now();
        let mut half = core
            .policy_half(&batch, &draws, scales, None, true)
            .unwrap();
        add(&mut totals, "policy half (all of the above + BC)", t);
        let t = Instant::now();
        half.grads.extend(gc).unwrap();
        core.step(half.grads, true).unwrap();
        polyak_update(&core.critic_target_store, &core.critic_store, 0.005).unwrap();
        polyak_update(&core.v0_store, &core.bc_store, 0.005).unwrap();
        add(&mut totals, "clip + Adam (3 groups) + Polyak", t);
        let half = batch.rows(0, rows / 2).unwrap();
        let half_draws = draws.rows(0, rows / 2).unwrap();
        let half_x0 = x0c.narrow(0, 0, rows / 2).unwrap();
        let t = Instant::now();
        core.lane(&half, Some(&half_x0), &half_draws, scales, None, false)
            .unwrap();
        add(&mut totals, "one lane of half the rows, alone", t);
        let t = Instant::now();
        core.update(&batch, &mut rng, scales, None).unwrap();
        add(&mut totals, "whole update (lanes concurrent)", t);
        if rep < 2 {
            totals.clear();
        }
    }
    for (n, v) in &totals {
        eprintln!("{n:<44} {:8.2} ms", v / reps as f64);
    }
}
