//! `facecal demo`: the whole pipeline on the embedded demo rig (or `--rig`), in under a minute.

use crate::demo::{self, DemoOptions};
use crate::io::gltf::{write_gltf_dyn, write_gltf_with, GltfAnimation, Interpolation};
use crate::io::{AnyRig, RigFile};
use crate::rig::{demo::demo_rig, Rig};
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
    /// Print JSON instead of tables.
    #[arg(long)]
    pub json: bool,
}

/// Runs `facecal demo`.
pub fn run(a: DemoArgs) -> anyhow::Result<()> {
    let any = match &a.rig {
        Some(p) => RigFile::load(p)?.rig,
        None => AnyRig::Blendshape(demo_rig()),
    };
    let template: &dyn Rig = any.as_rig();
    let boxed: Box<dyn Rig> = any.clone().into_boxed();
    let o = DemoOptions {
        seed: a.seed,
        iterations: a.iterations,
        ..Default::default()
    };
    if !a.json {
        eprintln!("facecal demo: synthetic performer → calibrate → fine-tune → track → retarget (rig: {})", a.rig.as_ref().map_or("embedded demo rig".into(), |p| p.display().to_string()));
    }
    let t0 = std::time::Instant::now();
    let res = demo::run(template, boxed, &o)?;
    std::fs::create_dir_all(&a.output)
        .with_context(|| format!("{}: cannot create", a.output.display()))?;
    // Retarget the fine-tuned speech controls to a second identity of the same framework.
    let glb = a.output.join("retarget_speech.glb");
    if let AnyRig::Blendshape(b) = &any {
        let other = Performer::new(
            b,
            None,
            &SynthOptions {
                seed: a.seed + 100,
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
        let anim = GltfAnimation {
            frames: &res.speech_controls,
            fps: 30.0,
            interpolation: Interpolation::Linear,
        };
        write_gltf_with(&glb, &target, Some(&anim))?;
    } else {
        let anim = GltfAnimation {
            frames: &res.speech_controls,
            fps: 30.0,
            interpolation: Interpolation::Linear,
        };
        write_gltf_dyn(&glb, template, Some(&anim))?;
    }
    let json = serde_json::to_value(&res)?;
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
    println!(
        "\n{:<10} {:<11} {:>12} {:>13} {:>13}",
        "take", "rig", "control MAE", "spurious MAE", "geometry RMS"
    );
    for s in &res.scores {
        println!(
            "{:<10} {:<11} {:>12.4} {:>13.4} {:>13.4}",
            s.performance, s.rig, s.control_mae, s.spurious_mae, s.geometry_rms
        );
    }
    println!("\nfine-tuning, Simon-Says control error (L2 over expressions) per stage:");
    for s in &res.finetune.stages {
        println!(
            "  stage {}: {:.4} → {:.4}",
            s.stage,
            s.before.total(),
            s.after.total()
        );
    }
    for (k, v) in &res.seconds {
        println!("  {k}: {v:.1} s");
    }
    println!(
        "\nreport: {}  animation (second identity): {}  total {:.1} s",
        html.display(),
        glb.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The demo's report: its own section (scores, curves, heat maps) plus the calibration and
/// fine-tuning sections, in `dir/index.html`.
fn write_report(
    dir: &std::path::Path,
    res: &demo::DemoResult,
    template: &dyn Rig,
    secs: f64,
) -> anyhow::Result<PathBuf> {
    use crate::report::{sections, BarSeries, Bars, Chart, Figure, Report, Section, Table};
    let r = Report::create(dir)?;
    let rigs = ["generic", "calibrated", "fine-tuned"];
    let takes = ["rom", "speech"];
    let score = |rig: &str, take: &str, f: fn(&demo::RigScore) -> f64| {
        res.scores
            .iter()
            .find(|s| s.rig == rig && s.performance == take)
            .map_or(f64::NAN, f)
    };
    let bars = |title: &str, y: &str, f: fn(&demo::RigScore) -> f64| {
        Chart::Bars(Bars {
            title: title.into(),
            y_label: y.into(),
            categories: takes.iter().map(|t| t.to_string()).collect(),
            series: rigs
                .iter()
                .map(|rig| BarSeries {
                    name: rig.to_string(),
                    values: takes.iter().map(|t| score(rig, t, f)).collect(),
                })
                .collect(),
        })
    };
    let run = |rig: &str, take: &str| {
        res.runs
            .iter()
            .find(|x| x.rig == rig && x.performance == take)
    };
    let mut figures = vec![
        Figure {
            file: "demo_control_mae.png".into(),
            caption: "Semantic error: control MAE against the ground truth, per performance and \
                      tracking rig (lower is better)."
                .into(),
            chart: Some(bars("Control MAE", "mean absolute control error", |s| {
                s.control_mae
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
    ];
    for take in takes {
        let runs: Vec<(&str, &[Vec<f64>])> = rigs
            .iter()
            .filter_map(|rig| run(rig, take).map(|x| (*rig, x.controls.as_slice())))
            .collect();
        let truth = if take == "rom" {
            &res.rom_truth
        } else {
            &res.speech_truth
        };
        figures.push(Figure {
            file: format!("demo_{take}_curves.png"),
            caption: format!(
                "{take}: control curves of the three tracking rigs (solid) and the truth (dashed), \
                 for the controls with the largest errors."
            ),
            chart: Some(Chart::Curves(sections::control_curves(
                &format!("{take}: tracked vs truth"),
                &res.names,
                &runs,
                Some(truth),
                9,
            ))),
        });
        let panels: Vec<(&str, Vec<f64>)> = rigs
            .iter()
            .filter_map(|rig| {
                run(rig, take)
                    .and_then(|x| x.eval.geometry.as_ref())
                    .map(|g| (*rig, g.per_point.clone()))
            })
            .collect();
        figures.extend(sections::heatmap_figure(
            &r,
            &format!("demo_{take}_heatmap.png"),
            &format!("{take}: geometry error per vertex"),
            template,
            template.params(),
            &panels,
        )?);
        // The generic rig dominates the shared scale: calibrated vs fine-tuned on their own
        // scale shows what fine-tuning costs in geometry.
        figures.extend(sections::heatmap_figure(
            &r,
            &format!("demo_{take}_heatmap_tuned.png"),
            &format!("{take}: calibrated vs fine-tuned"),
            template,
            template.params(),
            &panels[panels.len().saturating_sub(2)..],
        )?);
    }
    let rows = res
        .scores
        .iter()
        .map(|s| {
            vec![
                s.performance.clone(),
                s.rig.clone(),
                format!("{:.4}", s.control_mae),
                format!("{:.4}", s.spurious_mae),
                format!("{:.4}", s.geometry_rms),
            ]
        })
        .collect();
    let mut key_numbers: Vec<(String, String)> = res
        .scores
        .iter()
        .map(|s| {
            (
                format!("{} control MAE, {}", s.performance, s.rig),
                format!("{:.4}", s.control_mae),
            )
        })
        .collect();
    key_numbers.push(("total seconds".into(), format!("{secs:.1}")));
    let demo = Section {
        id: "demo".into(),
        order: 0,
        title: "facecal demo: generic vs calibrated vs fine-tuned".into(),
        command: crate::report::command_line(),
        key_numbers,
        tables: vec![
            Table {
                title: "Tracking errors".into(),
                header: ["take", "rig", "control MAE", "spurious MAE", "geometry RMS"]
                    .map(String::from)
                    .to_vec(),
                rows,
            },
            Table {
                title: "Seconds per step".into(),
                header: vec!["step".into(), "seconds".into()],
                rows: res
                    .seconds
                    .iter()
                    .map(|(k, v)| vec![k.clone(), format!("{v:.2}")])
                    .collect(),
            },
        ],
        figures,
    };
    r.add(&sections::calibration(
        &res.calibration,
        lap(res, "calibration"),
    ))?;
    r.add(&sections::finetune(&res.finetune, lap(res, "fine-tuning")))?;
    Ok(r.add(&demo)?)
}

fn lap(res: &demo::DemoResult, step: &str) -> f64 {
    res.seconds
        .iter()
        .find(|(k, _)| k == step)
        .map_or(0.0, |(_, v)| *v)
}
