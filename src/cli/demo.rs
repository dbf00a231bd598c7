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
    let html = a.output.join("index.html");
    let page = html_page(&res);
    crate::io::atomic_write(&html, |w| {
        use std::io::Write;
        w.write_all(page.as_bytes())
            .map_err(|e| crate::Error::io(&html, e))
    })?;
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

fn html_page(r: &demo::DemoResult) -> String {
    let mut rows = String::new();
    for s in &r.scores {
        rows.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{:.4}</td><td>{:.4}</td><td>{:.4}</td></tr>\n",
            s.performance, s.rig, s.control_mae, s.spurious_mae, s.geometry_rms
        ));
    }
    let mut stages = String::new();
    for s in &r.finetune.stages {
        stages.push_str(&format!(
            "<tr><td>{}</td><td>{:.4}</td><td>{:.4}</td></tr>\n",
            s.stage,
            s.before.total(),
            s.after.total()
        ));
    }
    format!(
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>facecal demo</title>\
<style>body{{font-family:sans-serif;margin:2em}}td,th{{padding:4px 10px;text-align:right}}</style></head><body>\
<h1>facecal demo</h1><p>Synthetic performer → calibration → fine-tuning → tracking → retargeting (retarget_speech.glb).</p>\
<h2>Tracking errors</h2><table><tr><th>take</th><th>rig</th><th>control MAE</th><th>spurious MAE</th><th>geometry RMS</th></tr>{rows}</table>\
<h2>Fine-tuning (Simon-Says control error)</h2><table><tr><th>stage</th><th>before</th><th>after</th></tr>{stages}</table>\
<p>Raw numbers: demo.json</p></body></html>"
    )
}
