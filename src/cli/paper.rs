//! `facecal paper …`: reproductions of the paper's experiments.

use clap::{Args, Subcommand};
use facecal_tables::print_linear;

/// `facecal paper` subcommands.
#[derive(Subcommand, Debug)]
pub enum PaperCommand {
    /// Supplement Section 3: the linear examples (Tables 1-6, Figures 1-4).
    Linear(LinearArgs),
}

/// Arguments of `facecal paper linear`.
#[derive(Args, Debug)]
pub struct LinearArgs {
    /// Print JSON instead of tables.
    #[arg(long)]
    pub json: bool,
}

/// Runs a `paper` subcommand.
pub fn run(cmd: PaperCommand) -> anyhow::Result<()> {
    match cmd {
        PaperCommand::Linear(a) => {
            let rep = crate::paper::linear::run_all()?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&rep)?);
            } else {
                print_linear(&rep);
            }
            Ok(())
        }
    }
}

mod facecal_tables {
    use crate::paper::linear::LinearReport;

    fn e(x: f64) -> String {
        format!("{x:>11.3e}")
    }

    /// Prints the tables of Section 3.
    pub fn print_linear(r: &LinearReport) {
        println!("Supplement Section 3: linear examples (A, C, V, V̂ of Eq. 20-22; tracker solves Âc = v)\n");
        println!("Table 1: all four columns of C, unperturbed V, from Â = I");
        println!(
            "{:<10} {:>11} {:>11} {:>11} {:>6}",
            "", "L_D", "L_γ1+γ2+γ3", "‖Â−A‖²", "iters"
        );
        for (k, row) in &r.table1 {
            println!(
                "{:<10} {} {} {} {:>6}",
                k,
                e(row.l_d),
                e(row.l_gammas),
                e(row.a_err),
                row.iters
            );
        }
        println!("\nTable 2: perturbed V̂, from Â = I; Â₄ = direct least-squares fit");
        println!(
            "{:<10} {:>11} {:>11} {:>11} {:>11} {:>11} {:>6}",
            "", "L_D", "L_γ1", "L_γ2", "‖Â−Â₄‖²", "‖Â−A‖²", "iters"
        );
        for (k, row) in &r.table2 {
            println!(
                "{:<10} {} {} {} {} {} {:>6}",
                k,
                e(row.l_d),
                e(row.l_gamma1),
                e(row.l_gamma2),
                e(row.a_minus_a4),
                e(row.a_err),
                row.iters
            );
        }
        for (title, t) in [
            ("Table 3: T1 (Eq. 23), residual ‖V − ÂC + ÂC̃‖²", &r.table3),
            ("Table 4: T2 (Eq. 28), residual ‖V − ÂC + Â²C̃‖²", &r.table4),
        ] {
            println!("\n{title}");
            println!("{:<14} {:>11} {:>6}  stop", "", "residual", "iters");
            for (k, row) in t {
                println!(
                    "{:<14} {} {:>6}  {:?}",
                    k,
                    e(row.residual),
                    row.iters,
                    row.stop
                );
            }
        }
        for (title, t) in [
            ("Table 5: T1 with ∂v̂/∂θ estimates", &r.table5),
            ("Table 6: T2 with ∂v̂/∂θ estimates", &r.table6),
        ] {
            println!("\n{title}");
            println!(
                "{:<17} {:>6} {:>13} {:>11} {:>11}  stop",
                "", "iters", "μ(Σ‖∂v̂/∂θ‖²)", "μ(L_v̂')", "residual"
            );
            for (k, row) in t {
                println!(
                    "{:<17} {:>6} {:>13.3e} {} {}  {:?}",
                    k,
                    row.iters,
                    row.mean_dvhat_norm,
                    e(row.mean_l_vhat_prime),
                    e(row.residual),
                    row.stop
                );
            }
        }
        println!("\nSection 3.3 (∞·0 singularity), γ1 descent:");
        for k in ["scalar_start_one", "start_identity", "start_eq19"] {
            let s = &r.singularity[k];
            println!(
                "  {:<17} diverged={:<5} iters={:<6} ‖Â−A‖²={:.3e} Â={}",
                k,
                s["diverged"],
                s["iters"],
                s["A_err"].as_f64().unwrap_or(f64::NAN),
                s["A_final"]
            );
        }
        println!("\nFigure 4: L_Δ(s) (median over finite-difference sub-iterations)");
        let s = r.fd_sweep["s"].as_array().cloned().unwrap_or_default();
        let l2 = r.fd_sweep["L_delta"]
            .as_array()
            .cloned()
            .unwrap_or_default();
        let l1 = r.fd_sweep["L_delta_t1"]
            .as_array()
            .cloned()
            .unwrap_or_default();
        println!("  {:>8} {:>11} {:>11}", "s", "T1", "T2");
        for i in 0..s.len() {
            println!(
                "  {:>8.0e} {} {}",
                s[i].as_f64().unwrap_or(f64::NAN),
                e(l1.get(i).and_then(|v| v.as_f64()).unwrap_or(f64::NAN)),
                e(l2.get(i).and_then(|v| v.as_f64()).unwrap_or(f64::NAN))
            );
        }
        println!("\nStopping rules: {}", r.stopping_rules);
    }
}
