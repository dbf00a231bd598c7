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
    /// Print JSON instead of tables (and no progress bar).
    #[arg(long)]
    pub json: bool,
    /// Write a report section with Figures 1-4 (PNG) into this folder.
    #[arg(long, value_name = "DIR")]
    pub report: Option<std::path::PathBuf>,
}

/// Runs a `paper` subcommand.
pub fn run(cmd: PaperCommand) -> anyhow::Result<()> {
    match cmd {
        PaperCommand::Linear(a) => {
            if let Some(dir) = &a.report {
                // A bad folder is an error now, not after the runs.
                crate::report::Report::create(dir)?;
            }
            let t0 = std::time::Instant::now();
            let bar = crate::cli::progress_bar(
                crate::paper::linear::run_count() as u64,
                "{bar:30} {pos}/{len} runs  {msg}  ({elapsed})",
                a.json,
            );
            let run = crate::paper::linear::run_all(&|name| {
                bar.inc(1);
                bar.set_message(name.to_string());
            });
            bar.finish_and_clear();
            let run = run?;
            let seconds = t0.elapsed().as_secs_f64();
            crate::cli::add_report(a.report.as_deref(), |_| {
                Ok(crate::report::sections::paper_linear(&run, seconds))
            })?;
            let rep = run.report;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&rep)?);
            } else {
                print_linear(&rep);
                println!(
                    "\n{} runs in {seconds:.1} s",
                    crate::paper::linear::run_count()
                );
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

    /// An iteration count at the paper's tolerance ("–" when never reached).
    fn at(x: Option<usize>) -> String {
        x.map_or("–".into(), |n| n.to_string())
    }

    /// Prints the tables of Section 3.
    pub fn print_linear(r: &LinearReport) {
        println!("Supplement Section 3: linear examples (A, C, V, V̂ of Eq. 20-22; tracker solves Âc = v)\n");
        println!(
            "iters: steps to the tight rule (max |∇| ≤ {:e}); @tol: first step with the residual \
             measure < {:e} (the paper's tolerance)\n",
            crate::paper::linear::GRAD_TOL,
            crate::paper::linear::PAPER_RESIDUAL_TOL
        );
        print_tables_1_2(r);
        print_tables_3_6(r);
        print_ratios(r);
        print_singularity_and_fd(r);
        println!("\nStopping rules: {}", r.stopping_rules);
    }

    /// Tables 1 and 2 (unperturbed and perturbed V̂, from Â = I).
    fn print_tables_1_2(r: &LinearReport) {
        println!("Table 1: all four columns of C, unperturbed V, from Â = I (measure ‖Â−A‖²)");
        println!(
            "{:<10} {:>11} {:>11} {:>11} {:>6} {:>6}",
            "", "L_D", "L_γ1+γ2+γ3", "‖Â−A‖²", "@tol", "iters"
        );
        for (k, row) in &r.table1 {
            println!(
                "{:<10} {} {} {} {:>6} {:>6}",
                k,
                e(row.l_d),
                e(row.l_gammas),
                e(row.a_err),
                at(row.iters_paper_tol),
                row.iters
            );
        }
        println!(
            "\nTable 2: perturbed V̂, from Â = I; Â₄ = direct least-squares fit \
             (measure: γ1 ‖Â−Â₄‖², γ2 ‖Â−A‖²)"
        );
        println!(
            "{:<10} {:>11} {:>11} {:>11} {:>11} {:>11} {:>6} {:>6}",
            "", "L_D", "L_γ1", "L_γ2", "‖Â−Â₄‖²", "‖Â−A‖²", "@tol", "iters"
        );
        for (k, row) in &r.table2 {
            println!(
                "{:<10} {} {} {} {} {} {:>6} {:>6}",
                k,
                e(row.l_d),
                e(row.l_gamma1),
                e(row.l_gamma2),
                e(row.a_minus_a4),
                e(row.a_err),
                at(row.iters_paper_tol),
                row.iters
            );
        }
    }

    /// Tables 3-6 (T1 and T2, without and with ∂v̂/∂θ estimates).
    fn print_tables_3_6(r: &LinearReport) {
        for (title, t) in [
            ("Table 3: T1 (Eq. 23), residual ‖V − ÂC + ÂC̃‖²", &r.table3),
            ("Table 4: T2 (Eq. 28), residual ‖V − ÂC + Â²C̃‖²", &r.table4),
        ] {
            println!("\n{title}");
            println!(
                "{:<14} {:>11} {:>6} {:>6}  stop",
                "", "residual", "@tol", "iters"
            );
            for (k, row) in t {
                println!(
                    "{:<14} {} {:>6} {:>6}  {:?}",
                    k,
                    e(row.residual),
                    at(row.iters_paper_tol),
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
                "{:<17} {:>6} {:>6} {:>13} {:>11} {:>11}  stop",
                "", "@tol", "iters", "μ(Σ‖∂v̂/∂θ‖²)", "μ(L_v̂')", "residual"
            );
            for (k, row) in t {
                println!(
                    "{:<17} {:>6} {:>6} {:>13.3e} {} {}  {:?}",
                    k,
                    at(row.iters_paper_tol),
                    row.iters,
                    row.mean_dvhat_norm,
                    e(row.mean_l_vhat_prime),
                    e(row.residual),
                    row.stop
                );
            }
        }
    }

    /// The iteration ratios and the analysis of Table 4's γ1-only iteration at the optimum.
    fn print_ratios(r: &LinearReport) {
        println!("\nIteration ratios (at the paper's tolerance / at the tight rule):");
        for (k, q) in &r.ratios {
            println!(
                "  {:<42} {:>6} / {:.2}",
                k,
                q.paper_tol.map_or("–".into(), |x| format!("{x:.2}")),
                q.tight
            );
        }
        let a = &r.table4_analysis;
        println!(
            "\nTable 4, γ1 only: the gradient-descent iteration θ ← θ − lr·g(θ) at the optimum θ*"
        );
        for (name, s) in [
            ("without ∂v̂/∂θ", &a.without_dvhat),
            ("with ∂v̂/∂θ", &a.with_dvhat),
        ] {
            let ev: Vec<String> = s
                .jacobian_eigenvalues
                .iter()
                .map(|[re, im]| {
                    if *im == 0.0 {
                        format!("{re:.3}")
                    } else {
                        format!("{re:.3}{im:+.3}i")
                    }
                })
                .collect();
            println!(
                "  {:<15} eig(∂g/∂θ) = [{}], spectral radius of I − lr·∂g/∂θ = {:.5}",
                name,
                ev.join(", "),
                s.spectral_radius
            );
        }
        println!(
            "  both runs end at the same Â (‖Δ‖² = {:.1e}); along the way max ‖Â‖_F = {:.2} / {:.2} \
             and max residual = {:.3e} / {:.3e} (without / with); ‖Â‖_F back below twice its \
             final value after step {} / {}; without ∂v̂/∂θ the gradient used has median \
             cos∠ {:.3} and median norm ratio {:.3} to the exact one",
            a.optimum_distance2,
            a.max_theta_norm[0],
            a.max_theta_norm[1],
            a.max_residual[0],
            a.max_residual[1],
            a.detour_steps[0],
            a.detour_steps[1],
            a.median_cos_to_exact,
            a.median_norm_ratio_to_exact
        );
    }

    /// Section 3.3's singularity runs and Figure 4's L_Δ(s).
    fn print_singularity_and_fd(r: &LinearReport) {
        println!("\nSection 3.3 (∞·0 singularity), γ1 descent:");
        for k in ["scalar_start_one", "start_identity", "start_eq19"] {
            let s = &r.singularity[k];
            println!(
                "  {:<17} diverged={:<5} @tol={:<6} iters={:<6} ‖Â−A‖²={:.3e} Â={}",
                k,
                s["diverged"],
                s["iters_paper_tol"],
                s["iters"],
                s["A_err"].as_f64().unwrap_or(f64::NAN),
                s["A_final"]
            );
        }
        println!(
            "\nFigure 4: L_Δ(s) (median over the finite-difference sub-iterations of the autodiff runs)"
        );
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
    }
}
