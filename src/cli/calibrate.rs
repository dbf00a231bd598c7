//! `facecal calibrate`: Simon-Says calibration of a rig to a performer's captures (Eq. 32/33).

use crate::calibrate::{calibrate, CalibrateOptions, CalibrationReport};
use crate::expressions::{ExpressionSet, ResolvedSet};
use crate::io::{self, RigFile};
use crate::rig::RigExt;
use anyhow::{bail, Context};
use clap::Args;
use std::path::{Path, PathBuf};

/// Arguments of `facecal calibrate`.
#[derive(Args, Debug)]
pub struct CalibrateArgs {
    /// The template (or current) animation rig.
    #[arg(long)]
    pub rig: PathBuf,
    /// Captures: a folder with `<expression>.obj` or `<expression>.npy`, or one `.npz` whose
    /// keys are expression names.
    #[arg(long)]
    pub captures: PathBuf,
    /// Expression set: a built-in (arkit-full, arkit, metahuman-semantic, game-character) or
    /// a TOML file. Default: the rig's own (`arkit-full` on a rig with every ARKit shape,
    /// `arkit` on one with those `arkit` asks for, ...), or the next set the rig can make
    /// whose captures are all in --captures.
    #[arg(long)]
    pub expressions: Option<String>,
    /// Output rig file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Fit the captures with the asked-for controls alone, mistakes included (default: each
    /// capture is checked for mistakes, and one found is fitted as c⁺ of Eq. 32: the stray
    /// controls' motion goes to their own shapes).
    #[arg(long, conflicts_with = "augment")]
    pub no_augment: bool,
    /// The default (c⁺ for the mistakes found); accepted for scripts written when it was not.
    #[arg(long, hide = true)]
    pub augment: bool,
    /// Mask out the regions of spurious controls instead ((c, v⁻) pairs).
    #[arg(long)]
    pub mask_mistakes: bool,
    /// The naive fit (no masks, no augmentation, template neutral kept) — for comparison only.
    #[arg(long)]
    pub naive: bool,
    /// The prior on the correction to the template: `auto` (its weight by SURE from the
    /// capture noise and the data; default), `none` (the exact interpolating solve), or a
    /// fixed weight λ ≥ 0.
    #[arg(long)]
    pub prior: Option<String>,
    /// Also smooth the captured neutral with the prior (off by default: the smoothed
    /// neutral's bias costs more tracking accuracy than the noise it removes; see
    /// docs/pipeline.md). For a clean neutral mesh.
    #[arg(long)]
    pub smooth_neutral: bool,
    /// The rig's new neutral is the neutral capture alone (default: every capture that does
    /// not move a point is averaged into the neutral there; see docs/pipeline.md).
    #[arg(long)]
    pub no_pool_neutral: bool,
    /// The capture noise σ per coordinate in rig units, when known (default: estimated from
    /// the captures' static points).
    #[arg(long)]
    pub noise: Option<f64>,
    /// TOML file of calibration options (any field of `CalibrateOptions`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Report folder: calibration.json, calibration.csv, bar charts and index.html.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// The rig's length unit (`m`, `cm` or `mm`), overriding the unit its file records:
    /// every length-dependent default scales with it (docs/formats.md, "Units").
    #[arg(long)]
    pub units: Option<String>,
    /// Choose the bounded tracker's L1 weight and debiasing on the captures (each tracked
    /// at full, half and quarter strength; `calibrate::tracker_choice`) and record it in the
    /// output, where `finetune` and `track` pick it up. The default, except on rigs not
    /// affine in their controls with more than 10,000 points (there tracking the captures
    /// 30 times costs minutes), where this flag forces it.
    #[arg(long, conflicts_with = "no_select_tracker")]
    pub select_tracker: bool,
    /// Record no tracker: `finetune` and `track` then use plain `bounded` (or `--tracker`).
    #[arg(long)]
    pub no_select_tracker: bool,
}

/// `plan` with the `--expressions` file (when `spec` names one) and every file it names (its
/// mask files) as inputs, so no output overwrites them. A set that does not load adds only
/// itself: loading it later reports why.
pub fn set_inputs(plan: io::OutputPlan, spec: Option<&str>) -> io::OutputPlan {
    let spec = spec.unwrap_or("");
    let plan = plan.input_if_file("--expressions", spec);
    if !Path::new(spec).is_file() {
        return plan;
    }
    match ExpressionSet::load(spec) {
        Ok(set) => set
            .files()
            .iter()
            .fold(plan, |p, f| p.input("a mask file of --expressions", f)),
        Err(_) => plan,
    }
}

/// Reads one capture per expression of `set`; missing, doubled and unexpected captures are
/// named, and so are coordinates far outside the rig (`rest`: its rest geometry,
/// [`io::check_magnitude`]) and degenerate captures: a collapsed mesh
/// ([`io::check_not_collapsed`]) and a capture identical to the neutral's for an expression
/// that asks for controls. The last is an error, not a warning: calibration would learn that
/// those controls move nothing (a zero shape), fine-tuning would teach the tracker to return
/// them for a neutral face; such a capture is a copied file or a missed take, to be captured
/// again or its expression removed from the set.
/// `controls` names the rig's controls (for that message).
pub fn read_captures(
    dir: &Path,
    set: &ResolvedSet,
    rest: &[f64],
    controls: &[String],
) -> anyhow::Result<Vec<Vec<f64>>> {
    let caps = read_capture_files(dir, set, rest)?;
    let size = io::robust_box(rest).map_or(0.0, |b| b.1);
    for ((path, v), e) in caps.iter().zip(&set.expressions) {
        io::check_not_collapsed(path, &format!("capture `{}`", e.name), v, size)?;
    }
    // Identical within float precision (1e-7 × the rig's size): a real take always differs
    // by the performer's motion and the capture noise.
    let neutral = set
        .expressions
        .iter()
        .position(|e| e.controls.iter().all(|c| *c == 0.0));
    if let Some(k0) = neutral {
        let (p0, v0) = &caps[k0];
        for ((path, v), e) in caps.iter().zip(&set.expressions) {
            let asked: Vec<String> = e
                .controls
                .iter()
                .enumerate()
                .filter(|(_, c)| **c != 0.0)
                .map(|(j, c)| format!("{} = {c}", controls.get(j).map_or("?", |s| s.as_str())))
                .collect();
            if asked.is_empty() || v.len() != v0.len() {
                continue;
            }
            let diff = v
                .iter()
                .zip(v0)
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            if diff <= 1e-7 * size {
                bail!(
                    "{}: capture `{}` is identical to the neutral capture `{}` ({}) though the expression asks for {}; a copied file or a missed take? Capture it again or remove the expression from the set",
                    path.display(),
                    e.name,
                    set.expressions[k0].name,
                    p0.display(),
                    asked.join(", ")
                );
            }
        }
    }
    // Two expressions that ask for different controls cannot give the same take: one of the
    // files is a copy (each comparison stops at the first coordinate that differs).
    let tol = 1e-7 * size;
    for j in 1..caps.len() {
        for i in 0..j {
            let (ei, ej) = (&set.expressions[i], &set.expressions[j]);
            let (vi, vj) = (&caps[i].1, &caps[j].1);
            if ei.controls == ej.controls || vi.len() != vj.len() {
                continue;
            }
            if vi.iter().zip(vj).all(|(a, b)| (a - b).abs() <= tol) {
                bail!(
                    "{}: capture `{}` is identical to capture `{}` ({}) though the two expressions ask for different controls; a copied file? Capture it again or remove the expression from the set",
                    caps[j].0.display(),
                    ej.name,
                    ei.name,
                    caps[i].0.display()
                );
            }
        }
    }
    Ok(caps.into_iter().map(|c| c.1).collect())
}

/// The expression set of `--expressions` (`arg`), else the rig's default set
/// ([`crate::synth::default_expression_sets`]), else the first other set the rig can make
/// whose captures are all in `captures` (a rig with every ARKit shape captured with `arkit`
/// needs no flag). When no set's captures are all there, the default set, so the error
/// names its missing captures. With it, the name to record (the argument, or the chosen
/// set's name; the set built from the rig's controls is no built-in).
pub fn expression_set(
    arg: Option<&str>,
    rig: &dyn crate::rig::Rig,
    captures: &Path,
) -> anyhow::Result<(ExpressionSet, String)> {
    if let Some(a) = arg {
        return Ok((ExpressionSet::load(a)?, a.to_string()));
    }
    let sets = crate::synth::default_expression_sets(rig)?;
    let present = |set: &ExpressionSet| -> bool {
        let Ok(r) = set.resolve(rig) else {
            return false;
        };
        let names: Vec<&str> = r.expressions.iter().map(|e| e.name.as_str()).collect();
        missing_captures(captures, &names).is_ok_and(|m| m.is_empty())
    };
    let k = sets.iter().position(present).unwrap_or(0);
    let note = if k == 0 {
        "the rig's default"
    } else {
        "the captures' set"
    };
    eprintln!(
        "expression set `{}` ({note}; --expressions names another)",
        sets[k].name
    );
    let set = sets.into_iter().nth(k).expect("a position in the list");
    let name = set.name.clone();
    Ok((set, name))
}

/// The expressions of `names` without a capture in `dir` (a folder of `<expression>.obj` /
/// `.npy`, or an `.npz` whose keys are expression names).
fn missing_captures<'a>(dir: &Path, names: &[&'a str]) -> anyhow::Result<Vec<&'a str>> {
    if dir.is_file() && io::extension(dir) == "npz" {
        let keys = io::npy::npz_names(dir)?;
        return Ok(names
            .iter()
            .copied()
            .filter(|n| !keys.iter().any(|k| k == n))
            .collect());
    }
    Ok(names
        .iter()
        .copied()
        .filter(|n| {
            !dir.join(format!("{n}.obj")).exists() && !dir.join(format!("{n}.npy")).exists()
        })
        .collect())
}

/// [`read_captures`] without the checks across captures: each capture with its file.
fn read_capture_files(
    dir: &Path,
    set: &ResolvedSet,
    rest: &[f64],
) -> anyhow::Result<Vec<(std::path::PathBuf, Vec<f64>)>> {
    let n_points = rest.len() / 3;
    let names: Vec<&str> = set.expressions.iter().map(|e| e.name.as_str()).collect();
    let expect = 3 * n_points;
    let check =
        |name: &str, path: &Path, v: Vec<f64>| -> anyhow::Result<(std::path::PathBuf, Vec<f64>)> {
            io::check_magnitude(path, &format!("capture `{name}`"), &v, rest)?;
            if v.len() != expect {
                bail!(
                    "{}: capture `{name}` has {} vertices, the rig has {n_points}",
                    path.display(),
                    v.len() / 3
                );
            }
            Ok((path.to_path_buf(), v))
        };
    if dir.is_file() && io::extension(dir) == "npz" {
        let missing = missing_captures(dir, &names)?;
        let mut out = Vec::new();
        if missing.is_empty() {
            for n in &names {
                out.push(check(n, dir, io::npy::read_array(dir, Some(n))?.data)?);
            }
        }
        if !missing.is_empty() {
            bail!(
                "{}: missing captures for {}",
                dir.display(),
                missing.join(", ")
            );
        }
        return Ok(out);
    }
    if !dir.is_dir() {
        bail!(
            "{}: expected a folder of captures or an .npz file",
            dir.display()
        );
    }
    let mut out = Vec::new();
    let mut missing = Vec::new();
    for n in &names {
        let obj = dir.join(format!("{n}.obj"));
        let npy = dir.join(format!("{n}.npy"));
        if obj.exists() && npy.exists() {
            bail!(
                "two captures for the expression `{n}`: {} and {}; keep one",
                obj.display(),
                npy.display()
            );
        } else if obj.exists() {
            out.push(check(n, &obj, io::read_mesh(&obj)?.positions)?);
        } else if npy.exists() {
            out.push(check(n, &npy, io::npy::read_array(&npy, None)?.data)?);
        } else {
            missing.push(*n);
        }
    }
    let mut unexpected = Vec::new();
    for entry in
        std::fs::read_dir(dir).with_context(|| format!("{}: cannot list", dir.display()))?
    {
        let p = entry?.path();
        let ext = io::extension(&p);
        if ext == "obj" || ext == "npy" {
            let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or("");
            if !names.contains(&stem) {
                unexpected.push(stem.to_string());
            }
        }
    }
    if !missing.is_empty() {
        bail!(
            "{}: missing captures for {} (expected <expression>.obj or .npy)",
            dir.display(),
            missing.join(", ")
        );
    }
    if !unexpected.is_empty() {
        unexpected.sort();
        eprintln!(
            "warning: {}: captures not in the expression set, ignored: {}",
            dir.display(),
            unexpected.join(", ")
        );
    }
    Ok(out)
}

/// Runs `facecal calibrate`.
pub fn run(a: CalibrateArgs) -> anyhow::Result<()> {
    let plan = io::OutputPlan::new()
        .input("--rig", &a.rig)
        .input("--captures", &a.captures)
        .input_opt("--config", a.config.as_ref());
    set_inputs(plan, a.expressions.as_deref())
        .output_as("-o", &a.output, &["rig"])
        .report(a.report.as_ref(), &["calibration.json", "calibration.csv"])
        .check()?;
    let mut file = RigFile::load(&a.rig)?;
    if let Some(u) = &a.units {
        file.set_units("--units", u)?;
    }
    super::warn_rig_issues(&a.rig, file.rig.as_rig(), file.rig.as_rig().params());
    let framework = file.rig.framework();
    let mut opts = if a.naive {
        CalibrateOptions::naive()
    } else {
        CalibrateOptions::for_framework(framework)
    };
    if let Some(cfg) = &a.config {
        opts = super::config_over(&opts, cfg)?;
    }
    opts.augment &= !a.no_augment;
    opts.mask_mistakes |= a.mask_mistakes;
    opts.prior.neutral |= a.smooth_neutral;
    opts.pool_neutral &= !a.no_pool_neutral;
    if let Some(p) = &a.prior {
        opts.prior.weight = parse_prior(p)?;
    }
    if let Some(x) = a.noise {
        if !(x.is_finite() && x >= 0.0) {
            bail!("--noise {x}: expected a finite standard deviation ≥ 0 (rig units)");
        }
        opts.noise = Some(x);
    }
    opts.validate()?;
    let (set, _) = expression_set(a.expressions.as_deref(), file.rig.as_rig(), &a.captures)?;
    let set = set.resolve(file.rig.as_rig())?;
    let bar = super::progress::steps("calibration", a.json);
    bar.set_message(format!(
        "calibration: reading {} captures",
        set.expressions.len()
    ));
    let rest = file.rig.as_rig().rest(file.rig.as_rig().params());
    let captures = read_captures(&a.captures, &set, &rest, file.rig.as_rig().control_names())?;
    let t0 = std::time::Instant::now();
    let report = calibrate(file.rig.as_rig_mut(), &set, &captures, &opts)?;
    if let (Some(given), Some(est)) = (opts.noise, report.noise.as_ref()) {
        let ratio = given / est.sigma;
        if est.sigma > 0.0 && !(0.1..=10.0).contains(&ratio) {
            eprintln!(
                "warning: --noise {given} is {ratio:.3}× the capture noise σ = {:.4} estimated from the captures ({}): {}; check the value and its units (rig units per coordinate)",
                est.sigma,
                est.source,
                if ratio > 1.0 {
                    "the prior then treats most of every expression as noise (the neutral pools the captures, the shapes stay the template's)"
                } else {
                    "the prior then trusts every capture's noise as signal"
                }
            );
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    bar.set_message(format!("calibration: writing {}", a.output.display()));
    // The command that reproduces the run: without --expressions when none was given (the
    // same rig and captures choose the same set; a set built from the rig's controls has no
    // name to give).
    file.meta.provenance.command = Some(format!(
        "facecal calibrate --rig {} --captures {}{}",
        a.rig.display(),
        a.captures.display(),
        a.expressions
            .as_deref()
            .map_or(String::new(), |e| format!(" --expressions {e}"))
    ));
    // The parameter layout may have changed (widened supports): the old tracking θ is void.
    file.theta_tracking = None;
    let select = !a.no_select_tracker
        && (a.select_tracker
            || crate::calibrate::tracker_choice::is_default_for(file.rig.as_rig()));
    if !select && !a.no_select_tracker {
        tracing::info!(
            "no tracker choice by default on this rig (not affine in c, {} points); --select-tracker forces it",
            file.rig.as_rig().n_points()
        );
    }
    let choice = match select {
        true => {
            bar.set_message("calibration: choosing the tracker on the captures");
            let rig = file.rig.as_rig();
            let c = crate::calibrate::choose_tracker(
                rig,
                rig.params(),
                &set,
                &captures,
                &Default::default(),
            )?;
            super::merge_extra(
                &mut file.meta.extra,
                &serde_json::json!({ "tracker": c.spec, "tracker_choice": c }),
            );
            Some(c)
        }
        false => None,
    };
    file.save(&a.output)?;
    drop(bar);
    if let Some(dir) = &a.report {
        write_report(dir, &report)?;
    }
    super::add_report(a.report.as_deref(), |_| {
        Ok(crate::report::sections::calibration(&report, secs))
    })?;
    if a.json {
        let mut j = serde_json::to_value(&report)?;
        j["seconds"] = serde_json::json!(secs);
        j["output"] = serde_json::json!(a.output);
        j["left_out"] = serde_json::json!(set.skipped);
        j["tracker_choice"] = serde_json::to_value(&choice)?;
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        print_report(&report, secs, &a.output);
        if let Some(c) = &choice {
            print_tracker_choice(c);
        }
        super::print_left_out(&set);
    }
    Ok(())
}

/// `auto`, `none` or a weight λ ≥ 0.
pub fn parse_prior(s: &str) -> anyhow::Result<crate::calibrate::PriorWeight> {
    use crate::calibrate::PriorWeight;
    match s {
        "auto" => Ok(PriorWeight::Auto),
        "none" => Ok(PriorWeight::Fixed(0.0)),
        x => match x.parse::<f64>() {
            Ok(v) if v.is_finite() && v >= 0.0 => Ok(PriorWeight::Fixed(v)),
            _ => bail!("--prior {x}: expected `auto`, `none` or a weight λ ≥ 0"),
        },
    }
}

fn print_report(r: &CalibrationReport, secs: f64, out: &Path) {
    println!(
        "Simon-Says calibration ({} solve, {} free parameters, {:.2} s)",
        r.method, r.free_parameters, secs
    );
    println!("RMS per-vertex error, before → after (masked | whole), and what calibration made of each capture:");
    println!(
        "{:<24} {:>10} {:>10} {:>10} {:>10}  decision",
        "expression", "masked", "→", "whole", "→"
    );
    for e in &r.expressions {
        let decision = match e.decision {
            crate::calibrate::Decision::Kept => "kept",
            crate::calibrate::Decision::Mistaken => "mistaken",
            crate::calibrate::Decision::DownWeighted => "down-weighted",
        };
        println!(
            "{:<24} {:>10.4} {:>10.4} {:>10.4} {:>10.4}  {decision}{}",
            e.name,
            e.masked_before,
            e.masked_after,
            e.whole_before,
            e.whole_after,
            if e.reason.is_empty() {
                String::new()
            } else {
                format!(": {}", e.reason)
            }
        );
    }
    let count = |d| r.expressions.iter().filter(|e| e.decision == d).count();
    println!(
        "{} kept, {} mistaken, {} down-weighted (strength: an asked-for control in the capture against the template's shape, \
         the performer's own or an over- or underdone expression: one capture cannot tell which)",
        count(crate::calibrate::Decision::Kept),
        count(crate::calibrate::Decision::Mistaken),
        count(crate::calibrate::Decision::DownWeighted)
    );
    println!("neutral replaced by the capture: {}", r.neutral_replaced);
    match &r.noise {
        Some(n) => println!(
            "capture noise: σ = {:.4} per coordinate (estimated on the {}, {} samples){}",
            n.sigma,
            n.source,
            n.samples,
            if r.options.noise.is_some() {
                format!("; σ = {:.4} given", r.noise_used)
            } else {
                String::new()
            }
        ),
        None => println!("capture noise: not estimated (no neutral capture or no vertices)"),
    }
    if let Some(p) = &r.neutral_pool {
        println!(
            "neutral pooled from {:.1} captures per point on average: noise σ = {:.4} ({} point samples kept out as moving)",
            p.mean_captures, p.sigma, p.rejected
        );
    }
    for (what, p) in [("shapes", &r.shapes_prior), ("neutral", &r.neutral_prior)] {
        if let Some(p) = p {
            println!(
                "prior on the correction of the {what}: λ = {:.3} ({} unknowns, {:.0} effective parameters, residual noise {:.4})",
                p.lambda, p.unknowns, p.dof, p.residual_noise
            );
        }
    }
    println!("wrote {}", out.display());
}

fn print_tracker_choice(c: &crate::calibrate::TrackerChoice) {
    println!(
        "tracker chosen on the captures (control MAE at full, half and quarter strength; t of the gain over the first, which a setting needs above {} to replace it):",
        crate::calibrate::tracker_choice::SIGNIFICANCE
    );
    for k in &c.candidates {
        println!(
            "  l1 {:<8} debias {:<5} {:.5}  t {:>6.2}{}",
            k.l1,
            k.debias,
            k.control_mae,
            k.t,
            if k.l1 == c.chosen.l1 && k.debias == c.chosen.debias {
                "  ← recorded"
            } else {
                ""
            }
        );
    }
    println!(
        "finetune and track use `{}` unless --tracker says otherwise",
        c.spec
    );
}

fn write_report(dir: &Path, r: &CalibrationReport) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let json = dir.join("calibration.json");
    let text = serde_json::to_string_pretty(r)?;
    io::atomic_write(&json, |w| {
        use std::io::Write;
        w.write_all(text.as_bytes())
            .map_err(|e| crate::Error::io(&json, e))
    })?;
    let csv = dir.join("calibration.csv");
    let mut t = String::from("expression,masked_before,masked_after,whole_before,whole_after\n");
    for e in &r.expressions {
        t.push_str(&format!(
            "{},{},{},{},{}\n",
            e.name, e.masked_before, e.masked_after, e.whole_before, e.whole_after
        ));
    }
    io::atomic_write(&csv, |w| {
        use std::io::Write;
        w.write_all(t.as_bytes())
            .map_err(|e| crate::Error::io(&csv, e))
    })?;
    Ok(())
}
