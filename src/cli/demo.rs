//! `facecal demo`: the whole pipeline on the embedded demo rig (or `--rig`), in under a minute.

use crate::demo::{self, DemoOptions};
use crate::experiment::{RigScore, TrialResult, RIGS, TAKES};
use crate::io::gltf::{write_gltf_dyn, write_gltf_with, GltfAnimation, Interpolation};
use crate::io::{AnyRig, RigFile};
use crate::report::{sections, BarSeries, Bars, Chart, Figure, Report, Table};
use crate::rig::{demo::demo_rig, Rig, RigExt};
use crate::synth::{Performer, SynthOptions};
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;

/// Arguments of `facecal demo`.
#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Output folder (report, animation).
    #[arg(short, long, default_value = "facecal-out")]
    pub output: PathBuf,
    /// A rig file to use instead of the embedded demo rig (e.g. the imported ICT rig).
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// Seed of the synthetic performer.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Fine-tuning iterations per stage.
    #[arg(long, default_value_t = 15)]
    pub iterations: usize,
    /// Capture noise of the performer, standard deviation in rig units (default 0.005·s, s the
    /// rig's length scale: 0.005 on a rig in cm; docs/pipeline.md, "Units").
    #[arg(long)]
    pub noise: Option<f64>,
    /// Print JSON instead of tables.
    #[arg(long)]
    pub json: bool,
    /// The rig's length unit (`m`, `cm` or `mm`), overriding the unit its file records:
    /// every length-dependent default scales with it (docs/formats.md, "Units").
    #[arg(long)]
    pub units: Option<String>,
    /// Track the calibrated and fine-tuned rigs with plain `bounded`, not with the tracker
    /// chosen on the captures (as `calibrate --no-select-tracker`).
    #[arg(long)]
    pub no_select_tracker: bool,
    /// Skip the second trial from 2D landmarks (the performer through a webcam-like camera).
    #[arg(long)]
    pub no_landmarks: bool,
}

/// Runs `facecal demo`.
pub fn run(a: DemoArgs) -> anyhow::Result<()> {
    crate::io::OutputPlan::new()
        .input_opt("--rig", a.rig.as_ref())
        .report(Some(&a.output), &["demo.json", "retarget_speech.glb"])
        .check()?;
    let (mut any, landmark_set) = match &a.rig {
        Some(p) => {
            let f = RigFile::load(p)?;
            let set = crate::io::landmarks::default_set(&f.meta, p)?;
            (f.rig, set)
        }
        None => (AnyRig::Blendshape(demo_rig()), None),
    };
    if let Some(u) = &a.units {
        let s = crate::rig::units::parse_units("--units", u)?;
        any.as_rig_mut().inputs_mut().set_length_scale(Some(s));
    }
    let template: &dyn Rig = any.as_rig();
    if let Some(x) = a.noise {
        if !(x.is_finite() && x >= 0.0) {
            anyhow::bail!("--noise {x}: expected a finite standard deviation ≥ 0 (rig units)");
        }
    }
    let o = DemoOptions {
        seed: a.seed,
        iterations: a.iterations,
        noise: a
            .noise
            .unwrap_or_else(|| SynthOptions::for_rig(template).noise),
        select_tracker: !a.no_select_tracker,
        landmarks: !a.no_landmarks,
        landmark_set,
        ..Default::default()
    };
    if !a.json {
        eprintln!("facecal demo: synthetic performer → calibrate → fine-tune → track → retarget (rig: {})", a.rig.as_ref().map_or("embedded demo rig".into(), |p| p.display().to_string()));
    }
    let t0 = std::time::Instant::now();
    let steps = [
        "synthetic performer",
        "calibration",
        "fine-tuning",
        "tracking",
    ];
    let bar = crate::cli::progress::Cleared(crate::cli::progress_bar(
        steps.len() as u64,
        "{bar:20} {msg} ({elapsed})",
        a.json,
    ));
    crate::cli::progress::follow_steps(&bar);
    let res = demo::run(&any, &o, &|step| {
        if let Some(i) = steps.iter().position(|s| *s == step) {
            bar.set_position(i as u64);
        }
        bar.set_message(step.to_string());
    })?;
    drop(bar);
    std::fs::create_dir_all(&a.output)
        .with_context(|| format!("{}: cannot create", a.output.display()))?;
    // Retarget the fine-tuned speech controls to a second identity of the same framework.
    let glb = a.output.join("retarget_speech.glb");
    // The embedded demo rig is in cm (as `rig demo` records): its export is placed in metres.
    let cm = a
        .rig
        .is_none()
        .then(|| crate::rig::units::scale_of_unit("cm"))
        .flatten();
    write_retarget(&glb, &any, &res, a.seed, cm)?;
    let mut json = serde_json::to_value(&res.trial)?;
    if let Some(l) = &res.landmarks {
        json["landmarks"] = serde_json::to_value(l)?;
    }
    let report = a.output.join("demo.json");
    let text = serde_json::to_string_pretty(&json)?;
    crate::io::atomic_write(&report, |w| {
        use std::io::Write;
        w.write_all(text.as_bytes())
            .map_err(|e| crate::Error::io(&report, e))
    })?;
    let html = write_report(&a.output, &res, template, t0.elapsed().as_secs_f64())?;
    if a.json {
        println!("{text}");
        return Ok(());
    }
    print_summary(&res.trial, &html, &glb, t0.elapsed().as_secs_f64());
    if let Some(l) = &res.landmarks {
        print_landmarks(l);
    }
    Ok(())
}

/// The landmark trial's lines: per take, the rigs tracked from 2D landmarks.
fn print_landmarks(t: &TrialResult) {
    println!(
        "
from 2D landmarks (the same performer through a webcam-like camera, 0.5 px noise, a head pose per frame; θ_T fine-tuned for this tracker; {} controls the landmarks cannot see left out{}):",
        t.unseen_controls.len(),
        if t.unseen_controls.is_empty() {
            String::new()
        } else {
            format!(": {}", t.unseen_controls.join(", "))
        }
    );
    println!(
        "  {:<8} {:>9} {:>11} {:>11} {:>9}  {:>8} {:>8}",
        "take", "fitted", "calibrated", "fine-tuned", "oracle", "cal/fit", "ft/cal"
    );
    for take in TAKES {
        let m = |r: &str| t.score(r, take).map_or(f64::NAN, |s| s.control_mae);
        let (fit, cal, ft, orc) = (m("fitted"), m("calibrated"), m("fine-tuned"), m("oracle"));
        println!(
            "  {take:<8} {fit:>9.4} {cal:>11.4} {ft:>11.4} {orc:>9.4}  {:>8.3} {:>8.3}",
            cal / fit,
            ft / cal
        );
    }
}

/// The retargeted animation: the fine-tuned (else calibrated) speech controls on a second
/// identity of the same framework (a blendshape rig's neutral moved to another performer's).
fn write_retarget(
    glb: &std::path::Path,
    any: &AnyRig,
    res: &demo::DemoResult,
    seed: u64,
    length_scale: Option<f64>,
) -> anyhow::Result<()> {
    let speech = res
        .controls("fine-tuned", "speech")
        .or_else(|| res.controls("calibrated", "speech"))
        .unwrap_or(&[]);
    let anim = GltfAnimation {
        frames: speech,
        fps: 30.0,
        interpolation: Interpolation::Linear,
    };
    if let AnyRig::Blendshape(b) = any {
        let other = Performer::new(
            b,
            None,
            &SynthOptions {
                seed: seed + 100,
                ..Default::default()
            },
        )?;
        let mut target = b.clone();
        let rest: Vec<f64> = target
            .neutral()
            .iter()
            .zip(&other.identity)
            .map(|(x, d)| x + d)
            .collect();
        target.set_neutral(rest)?;
        if length_scale.is_some() && target.inputs().length_scale().is_none() {
            target.inputs_mut().set_length_scale(length_scale);
        }
        write_gltf_with(glb, &target, Some(&anim))?;
    } else {
        write_gltf_dyn(glb, any.as_rig(), Some(&anim))?;
    }
    Ok(())
}

/// The tables of `facecal demo` on stdout.
fn print_summary(t: &TrialResult, html: &std::path::Path, glb: &std::path::Path, secs: f64) {
    println!(
        "\n{:<10} {:<11} {:>12} {:>13} {:>13}",
        "take", "rig", "control MAE", "spurious MAE", "geometry RMS"
    );
    for take in TAKES {
        for rig in RIGS {
            if let Some(s) = t.score(rig, take) {
                println!(
                    "{:<10} {:<11} {:>12.4} {:>13.4} {:>13.4}",
                    take, rig, s.control_mae, s.spurious_mae, s.geometry_rms
                );
            }
        }
    }
    println!("\nagainst the fitted rig (what a user has without facecal) and the oracle (the performer's own linear rig):");
    for take in TAKES {
        let m = |r: &str| t.score(r, take).map(|s| s.control_mae);
        let (Some(fit), Some(cal)) = (m("fitted"), m("calibrated")) else {
            continue;
        };
        let mut line = format!("  {take:<8} calibrated/fitted {:.3}", cal / fit);
        if let Some(ft) = m("fine-tuned") {
            line += &format!(", fine-tuned/fitted {:.3}", ft / fit);
            if let Some(o) = m("oracle") {
                line += &if cal > o {
                    format!(
                        ", fine-tuning closes {:.0}% of the calibrated → oracle gap",
                        100.0 * (cal - ft) / (cal - o)
                    )
                } else {
                    ", the calibrated rig is at or below the oracle".to_string()
                };
            }
        }
        println!("{line}");
    }
    let count = |d| {
        t.calibration
            .expressions
            .iter()
            .filter(|e| e.decision == d)
            .count()
    };
    use crate::calibrate::Decision;
    println!(
        "calibration: {} captures kept, {} mistaken (fitted as c⁺), {} down-weighted; the performer made {} mistakes",
        count(Decision::Kept),
        count(Decision::Mistaken),
        count(Decision::DownWeighted),
        t.mistakes.len()
    );
    println!("\nexpression shapes, relative error against the performer's (‖S − S*‖ / ‖S*‖):");
    for e in &t.shape_errors {
        println!("  {:<11} {:.3}", e.rig, e.relative);
    }
    if let Some(n) = t.noise_estimate() {
        println!(
            "capture noise: σ = {:.4} estimated (true {:.4}); prior weight λ = {}",
            n.sigma,
            t.noise,
            t.calibration
                .shapes_prior
                .as_ref()
                .map_or("–".into(), |p| format!("{:.3}", p.lambda))
        );
    }
    if let Some(p) = &t.calibration.neutral_pool {
        println!(
            "neutral: pooled from {:.1} captures per point, noise σ = {:.4}",
            p.mean_captures, p.sigma
        );
    }
    if let Some(s) = trackers(t) {
        println!("{s}");
    }
    if let Some(ft) = &t.finetune {
        if let Some(h) = &ft.headroom {
            println!("\nfine-tuning: {}", h.describe());
        }
        println!("fine-tuning, Simon-Says control error (L2 over expressions) per stage:");
        for s in &ft.stages {
            println!("  stage {}: {}", s.stage, s.change());
        }
    }
    for (k, v) in &t.seconds {
        println!("  {k}: {v:.1} s");
    }
    println!(
        "\nreport: {}  animation (second identity): {}  total {:.1} s",
        html.display(),
        glb.display(),
        secs
    );
}

/// The demo's report: its own section (scores, curves, heat maps) plus the calibration and
/// fine-tuning sections, in `dir/index.html`.
fn write_report(
    dir: &std::path::Path,
    res: &demo::DemoResult,
    template: &dyn Rig,
    secs: f64,
) -> anyhow::Result<PathBuf> {
    use crate::report::Section;
    let r = Report::create(dir)?;
    let t = &res.trial;
    let scored: Vec<&str> = RIGS
        .iter()
        .copied()
        .filter(|rig| t.score(rig, "rom").is_some())
        .collect();
    // The template rig (the template's neutral) is far off; the bars show the others.
    let charted: Vec<&str> = scored
        .iter()
        .copied()
        .filter(|r| *r != "template")
        .collect();
    let mut figures = score_figures(t, &charted);
    let curve_rigs: Vec<&str> = charted
        .iter()
        .copied()
        .filter(|r| !matches!(*r, "true" | "oracle"))
        .collect();
    for take in TAKES {
        figures.extend(take_figures(&r, res, template, &scored, &curve_rigs, take)?);
    }
    let demo = Section {
        id: "demo".into(),
        order: 0,
        title: "facecal demo: template, fitted, calibrated, fine-tuned and true rigs".into(),
        command: crate::report::command_line(),
        key_numbers: key_numbers(t, &scored, secs),
        tables: tables(t, &scored),
        figures,
    };
    r.add(&sections::calibration(
        &t.calibration,
        lap(t, "calibration"),
    ))?;
    if let Some(ft) = &t.finetune {
        r.add(&sections::finetune(ft, lap(t, "fine-tuning")))?;
    }
    if let Some(lt) = &res.landmarks {
        r.add(&landmark_section(res, lt, &charted, &curve_rigs))?;
    }
    Ok(r.add(&demo)?)
}

/// Which tracker each rig was scored with, when the tracker was chosen on the captures.
fn trackers(t: &TrialResult) -> Option<String> {
    let c = t.tracker_choice.as_ref()?;
    let refs: Vec<String> = t
        .reference_trackers
        .iter()
        .map(|(rig, spec)| format!("{rig} `{spec}`"))
        .collect();
    Some(format!(
        "tracker chosen on the captures: calibrated and fine-tuned `{}`; {}; template and fitted `bounded`",
        c.spec,
        refs.join(", ")
    ))
}

/// The bar charts of the scores per take and rig (`charted`), and of the shape errors.
fn score_figures(t: &TrialResult, charted: &[&str]) -> Vec<Figure> {
    let bars = |title: &str, y: &str, f: fn(&RigScore) -> f64| {
        Chart::Bars(Bars {
            title: title.into(),
            y_label: y.into(),
            categories: TAKES.iter().map(|t| t.to_string()).collect(),
            series: charted
                .iter()
                .map(|rig| BarSeries {
                    name: rig.to_string(),
                    values: TAKES
                        .iter()
                        .map(|take| t.score(rig, take).map_or(f64::NAN, f))
                        .collect(),
                })
                .collect(),
        })
    };
    vec![
        Figure {
            file: "demo_control_mae.png".into(),
            caption: format!(
                "Semantic error: control MAE against the ground truth, per take and tracking \
                 rig (lower is better; the template rig with the template's neutral is in the \
                 table only).{}",
                trackers(t).map_or(String::new(), |s| format!(" The {s}."))
            ),
            chart: Some(bars("Control MAE", "mean absolute control error", |s| {
                s.control_mae
            })),
        },
        Figure {
            file: "demo_spurious_mae.png".into(),
            caption: "Spurious activations: MAE of the controls whose truth is 0.".into(),
            chart: Some(bars("Spurious MAE", "mean absolute error, truth 0", |s| {
                s.spurious_mae
            })),
        },
        Figure {
            file: "demo_geometry.png".into(),
            caption: "Geometry error of R(T(v; θ_T); θ_R) against the frames (mean per-frame RMS \
                      per vertex)."
                .into(),
            chart: Some(bars("Geometry RMS", "RMS per-vertex distance", |s| {
                s.geometry_rms
            })),
        },
        Figure {
            file: "demo_shape_error.png".into(),
            caption: "Expression shapes: relative error ‖S − S*‖ / ‖S*‖ of each rig's shapes \
                      against the performer's."
                .into(),
            chart: Some(Chart::Bars(Bars {
                title: "Shape error".into(),
                y_label: "relative error".into(),
                categories: vec!["shapes".into()],
                series: t
                    .shape_errors
                    .iter()
                    .map(|e| BarSeries {
                        name: e.rig.clone(),
                        values: vec![e.relative],
                    })
                    .collect(),
            })),
        },
    ]
}

/// The figures of one take: control curves of `curve_rigs` against the truth, and heat
/// maps of the geometry error per vertex of the `scored` rigs (all, and without the template).
fn take_figures(
    r: &Report,
    res: &demo::DemoResult,
    template: &dyn Rig,
    scored: &[&str],
    curve_rigs: &[&str],
    take: &str,
) -> anyhow::Result<Vec<Figure>> {
    let t = &res.trial;
    let runs: Vec<(&str, &[Vec<f64>])> = curve_rigs
        .iter()
        .filter_map(|rig| res.controls(rig, take).map(|c| (*rig, c)))
        .collect();
    let mut figures = vec![Figure {
        file: format!("demo_{take}_curves.png"),
        caption: format!(
            "{take}: control curves of the tracking rigs (solid) and the truth (dashed), \
             for the controls with the largest errors."
        ),
        chart: Some(Chart::Curves(sections::control_curves(
            &format!("{take}: tracked vs truth"),
            &res.names,
            &runs,
            res.truth(take),
            9,
        ))),
    }];
    let panels: Vec<(&str, Vec<f64>)> = scored
        .iter()
        .filter_map(|rig| {
            t.runs
                .iter()
                .find(|x| x.rig == *rig && x.take == take)
                .and_then(|x| x.eval.geometry.as_ref())
                .map(|g| (*rig, g.per_point.clone()))
        })
        .collect();
    let tuned: Vec<(&str, Vec<f64>)> = panels
        .iter()
        .filter(|(r, _)| *r != "template")
        .cloned()
        .collect();
    figures.extend(sections::heatmap_figure(
        r,
        &format!("demo_{take}_heatmap.png"),
        &format!("{take}: geometry error per vertex"),
        template,
        template.params(),
        &panels,
    )?);
    // The template rig dominates the shared scale: the others on their own scale.
    figures.extend(sections::heatmap_figure(
        r,
        &format!("demo_{take}_heatmap_tuned.png"),
        &format!("{take}: fitted, calibrated, fine-tuned and true rigs"),
        template,
        template.params(),
        &tuned,
    )?);
    Ok(figures)
}

/// The report's section of the trial from 2D landmarks: its scores (table and bars) and the
/// control curves of each take.
fn landmark_section(
    res: &demo::DemoResult,
    lt: &TrialResult,
    charted: &[&str],
    curve_rigs: &[&str],
) -> crate::report::Section {
    let mut figures: Vec<Figure> = score_figures(lt, charted)
        .into_iter()
        .map(|mut f| {
            f.file = format!("landmarks_{}", f.file);
            f.caption = format!("From 2D landmarks. {}", f.caption);
            f
        })
        .collect();
    for take in TAKES {
        let runs: Vec<(&str, &[Vec<f64>])> = curve_rigs
            .iter()
            .filter_map(|rig| {
                lt.runs
                    .iter()
                    .find(|r| r.rig == *rig && r.take == take)
                    .map(|r| (*rig, r.controls.as_slice()))
            })
            .collect();
        figures.push(Figure {
            file: format!("demo_landmarks_{take}_curves.png"),
            caption: format!(
                "{take} from 2D landmarks: control curves (solid) and the truth (dashed), for the controls with the largest errors."
            ),
            chart: Some(Chart::Curves(sections::control_curves(
                &format!("{take} from 2D landmarks: tracked vs truth"),
                &res.names,
                &runs,
                res.truth(take),
                9,
            ))),
        });
    }
    let scored: Vec<&str> = RIGS
        .iter()
        .copied()
        .filter(|rig| lt.score(rig, "rom").is_some())
        .collect();
    crate::report::Section {
        id: "demo-landmarks".into(),
        order: 1,
        title: "facecal demo from 2D landmarks: the same performer through a webcam-like camera"
            .into(),
        command: crate::report::command_line(),
        key_numbers: vec![(
            "controls the landmarks cannot see (left out)".into(),
            if lt.unseen_controls.is_empty() {
                "none".into()
            } else {
                lt.unseen_controls.join(", ")
            },
        )],
        tables: tables(lt, &scored),
        figures,
    }
}

/// The key numbers: control MAE per take and rig, the ratios to the fitted rig, the noise.
fn key_numbers(t: &TrialResult, scored: &[&str], secs: f64) -> Vec<(String, String)> {
    let mut key_numbers: Vec<(String, String)> = Vec::new();
    for take in TAKES {
        for rig in scored {
            if let Some(s) = t.score(rig, take) {
                key_numbers.push((
                    format!("{take} control MAE, {rig}"),
                    format!("{:.4}", s.control_mae),
                ));
            }
        }
    }
    if let (Some(c), Some(f)) = (
        t.mean("calibrated", |s| s.control_mae),
        t.mean("fitted", |s| s.control_mae),
    ) {
        key_numbers.push((
            "calibrated / fitted control MAE".into(),
            format!("{:.3}", c / f),
        ));
    }
    if let (Some(c), Some(f)) = (
        t.mean("fine-tuned", |s| s.control_mae),
        t.mean("fitted", |s| s.control_mae),
    ) {
        key_numbers.push((
            "fine-tuned / fitted control MAE".into(),
            format!("{:.3}", c / f),
        ));
    }
    if let Some(n) = t.noise_estimate() {
        key_numbers.push((
            "capture noise σ (estimated / true)".into(),
            format!("{:.4} / {:.4}", n.sigma, t.noise),
        ));
    }
    key_numbers.push(("total seconds".into(), format!("{secs:.1}")));
    key_numbers
}

/// The tables: the tracking errors, the shape errors, the seconds per step.
fn tables(t: &TrialResult, scored: &[&str]) -> Vec<Table> {
    let mut rows = Vec::new();
    for take in TAKES {
        for rig in scored {
            if let Some(s) = t.score(rig, take) {
                rows.push(vec![
                    take.to_string(),
                    rig.to_string(),
                    format!("{:.4}", s.control_mae),
                    format!("{:.4}", s.spurious_mae),
                    format!("{:.4}", s.geometry_rms),
                ]);
            }
        }
    }
    vec![
        Table {
            title: "Tracking errors on the held-out takes".into(),
            header: ["take", "rig", "control MAE", "spurious MAE", "geometry RMS"]
                .map(String::from)
                .to_vec(),
            rows,
        },
        Table {
            title: "Expression shapes: relative error against the performer's".into(),
            header: vec!["rig".into(), "‖S − S*‖ / ‖S*‖".into()],
            rows: t
                .shape_errors
                .iter()
                .map(|e| vec![e.rig.clone(), format!("{:.3}", e.relative)])
                .collect(),
        },
        Table {
            title: "Seconds per step".into(),
            header: vec!["step".into(), "seconds".into()],
            rows: t
                .seconds
                .iter()
                .map(|(k, v)| vec![k.clone(), format!("{v:.2}")])
                .collect(),
        },
    ]
}

fn lap(t: &TrialResult, step: &str) -> f64 {
    t.seconds
        .iter()
        .find(|(k, _)| k == step)
        .map_or(0.0, |(_, v)| *v)
}
