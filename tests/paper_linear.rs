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

    // Table 3 (T1): both converge (the γ1 gradient without ∂v̂/∂θ is exact up to c̃'s
    // constant derivative here), with ∂v̂/∂θ in fewer steps.
    let t3 = &j["table3"];
    assert!(f(&t3["gamma1_dvhat"]["residual"]) < 1e-12, "{t3}");
    assert!(
        t3["gamma1_dvhat"]["iters"].as_u64().unwrap() <= t3["gamma1"]["iters"].as_u64().unwrap()
    );
    // Table 4 (T2): without ∂v̂/∂θ the search direction is wrong and the residual stays large.
    let t4 = &j["table4"];
    assert!(f(&t4["gamma1_dvhat"]["residual"]) < 1e-12, "{t4}");
    assert!(f(&t4["gamma1"]["residual"]) > 1e-3, "{t4}");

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
        let it = |k: &str| r[k]["iters"].as_u64().unwrap();
        assert!(it("steepest_descent") < it("random_1"), "{t}: {r}");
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
