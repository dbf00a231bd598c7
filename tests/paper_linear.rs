//! `facecal paper linear --json`: the shape the issue asks for, and the findings of
//! supplement Section 3 that the numbers must show.

use serde_json::Value;
use std::process::Command;

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

#[test]
fn paper_linear_json_reproduces_section_3() {
    let out = Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(["paper", "linear", "--json"])
        .output()
        .expect("run facecal");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: Value = serde_json::from_slice(&out.stdout).expect("valid JSON");

    // Table 1: unperturbed data are consistent, so every method recovers A.
    for k in ["direct", "gamma1", "gamma2"] {
        let r = &j["table1"][k];
        assert!(
            f(&r["L_D"]) < 1e-12 && f(&r["L_gammas"]) < 1e-12 && f(&r["A_err"]) < 1e-12,
            "table1 {k}: {r}"
        );
    }
    // Table 2: over-determined → the direct fit is Â₄ and γ1 lands on it; γ2 drives Â → A.
    let t2 = &j["table2"];
    assert_eq!(f(&t2["direct"]["A_minus_A4"]), 0.0);
    assert!(
        f(&t2["direct"]["L_D"]) > 1e-5,
        "the direct method cannot reach a small residual"
    );
    assert!(f(&t2["gamma1"]["A_minus_A4"]) < 1e-6, "{}", t2["gamma1"]);
    assert!(
        f(&t2["gamma1"]["L_gamma1"]) > 1e-5,
        "γ1 is bounded from below"
    );
    assert!(f(&t2["gamma2"]["A_err"]) < 1e-12, "{}", t2["gamma2"]);
    for k in ["L_D", "L_gamma1", "L_gamma2", "A_minus_A4", "A_err"] {
        assert!(t2["gamma1"][k].is_number(), "table2 lacks {k}");
    }

    // Every run reports its steps at the paper's residual tolerance beside the tight count.
    assert_eq!(f(&j["stopping_rules"]["paper_tolerance"]), 4e-8);
    let steps = |r: &Value| -> (u64, u64) {
        let at = r["iters_paper_tol"]
            .as_u64()
            .unwrap_or_else(|| panic!("never reached the paper's tolerance: {r}"));
        let tight = r["iters"].as_u64().unwrap();
        assert!(at <= tight, "{r}");
        (at, tight)
    };
    for t in ["table1", "table2"] {
        for k in ["gamma1", "gamma2"] {
            steps(&j[t][k]);
        }
    }

    // Table 3 (T1): both converge (the γ1 gradient without ∂v̂/∂θ is exact up to c̃'s
    // constant derivative here), with ∂v̂/∂θ in fewer steps.
    let t3 = &j["table3"];
    for k in ["gamma1", "gamma1_dvhat"] {
        assert!(f(&t3[k]["residual"]) < 1e-12, "{t3}");
        assert_eq!(t3[k]["stop"], "grad_tol", "{t3}");
    }
    assert!(
        steps(&t3["gamma1_dvhat"]).0 < steps(&t3["gamma1"]).0,
        "{t3}"
    );

    // Table 4 (T2): both runs converge to the same residual; ∂v̂/∂θ makes it several times
    // faster (the goal: ≥ 3 at the paper's tolerance).
    let t4 = &j["table4"];
    for k in ["gamma1", "gamma1_dvhat"] {
        assert!(
            f(&t4[k]["residual"]) < 1e-12,
            "table4 {k} did not converge: {t4}"
        );
        assert_eq!(t4[k]["stop"], "grad_tol", "{t4}");
    }
    let (without, with) = (steps(&t4["gamma1"]), steps(&t4["gamma1_dvhat"]));
    assert!(
        without.0 as f64 >= 3.0 * with.0 as f64 && without.1 as f64 >= 3.0 * with.1 as f64,
        "∂v̂/∂θ must save at least 3× the steps: {t4}"
    );
    let q = &j["ratios"]["table4_without_over_with_dvhat"];
    assert!(
        (f(&q["paper_tol"]) - without.0 as f64 / with.0 as f64).abs() < 1e-12,
        "{q}"
    );
    // Why the γ1-only run is slow, not stuck: both runs end at the same Â, where the iteration
    // θ ← θ − lr·g(θ) is a contraction with or without ∂v̂/∂θ; the difference is the longer
    // detour through large ‖Â‖ on the way.
    let a = &j["table4_analysis"];
    assert!(f(&a["optimum_distance2"]) < 1e-12, "{a}");
    for k in ["without_dvhat", "with_dvhat"] {
        let rho = f(&a[k]["spectral_radius"]);
        assert!(rho < 1.0, "{k}: spectral radius {rho}");
        assert_eq!(a[k]["jacobian_eigenvalues"].as_array().unwrap().len(), 9);
    }
    assert!(
        f(&a["max_theta_norm"][0]) > f(&a["max_theta_norm"][1]),
        "{a}"
    );
    assert!(
        a["detour_steps"][0].as_u64().unwrap() > 3 * a["detour_steps"][1].as_u64().unwrap(),
        "{a}"
    );

    // Tables 5/6: more random directions estimate ∂v̂/∂θ better; steepest descent converges in
    // fewer steps although its estimate is the worst; autodiff has zero estimate error.
    for t in ["table5", "table6"] {
        let r = &j[t];
        for k in [
            "random_1",
            "random_10",
            "random_100",
            "autodiff",
            "steepest_descent",
        ] {
            for field in ["iters", "mean_dvhat_norm", "mean_L_vhat_prime"] {
                assert!(r[k][field].is_number(), "{t}.{k}.{field}");
            }
            assert!(
                f(&r[k]["residual"]) < 1e-12,
                "{t}.{k} did not converge: {}",
                r[k]
            );
        }
        let e = |k: &str| f(&r[k]["mean_L_vhat_prime"]);
        assert!(
            e("random_100") < e("random_10") && e("random_10") < e("random_1"),
            "{t}: {r}"
        );
        assert_eq!(e("autodiff"), 0.0);
        assert!(e("steepest_descent") > e("random_1"), "{t}: {r}");
        let sd = steps(&r["steepest_descent"]);
        for k in ["random_1", "random_10", "random_100", "autodiff"] {
            let o = steps(&r[k]);
            assert!(
                sd.0 < o.0 && sd.1 < o.1,
                "{t}: steepest descent vs {k}: {r}"
            );
        }
        let key = format!("{t}_steepest_descent_over_autodiff");
        let q = &j["ratios"][key.as_str()];
        assert!(
            f(&q["paper_tol"]) < 1.0 && f(&q["tight"]) < 1.0,
            "{key}: {q}"
        );
    }

    // Section 3.3: blow-up from Â₀ = I, success from Eq. 19.
    let s = &j["singularity"];
    assert_eq!(s["start_identity"]["diverged"], Value::Bool(true), "{s}");
    assert_eq!(s["start_eq19"]["diverged"], Value::Bool(false), "{s}");
    assert!(f(&s["start_eq19"]["A_err"]) < 1e-10, "{s}");

    // Figure 4: T1's finite differences are exact in s (v̂ is linear in θ), so L_Δ only shows
    // round-off, largest at small s; T2's v̂ is curved, so truncation error grows with s.
    let sw = &j["fd_sweep"];
    let s_grid: Vec<f64> = sw["s"].as_array().unwrap().iter().map(f).collect();
    assert_eq!(s_grid.len(), 10);
    assert!((s_grid[0] - 1e-7).abs() < 1e-20 && (s_grid[9] - 1e2).abs() < 1e-9);
    let l2: Vec<f64> = sw["L_delta"].as_array().unwrap().iter().map(f).collect();
    let l1: Vec<f64> = sw["L_delta_t1"].as_array().unwrap().iter().map(f).collect();
    assert!(l1[0] > l1[5] && l1[5] > l1[9], "T1: {l1:?}");
    assert!(l2[9] > l2[5] && l2[5] > l2[2], "T2: {l2:?}");
    assert!(
        l2[8] > 1e6 * l1[8],
        "T2 truncation must dominate T1 at large s: {l2:?} vs {l1:?}"
    );
}
