//! `facecal synth …`: synthetic data with ground truth (library: [`crate::synth`]).

use crate::expressions::ExpressionSet;
use crate::io::{self, ControlTable, RigFile, RigMeta};
use crate::rig::RigExt;
use crate::synth::{self, Performer, SynthOptions};
use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use std::path::PathBuf;

/// `facecal synth` subcommands.
#[derive(Subcommand, Debug)]
pub enum SynthCommand {
    /// A hidden performer for a rig: Simon-Says captures, a range of motion and speech with
    /// their ground-truth controls, and the hidden truth (`truth/`).
    Performer(PerformerArgs),
}

/// Arguments of `facecal synth performer`.
#[derive(Args, Debug)]
pub struct PerformerArgs {
    /// The rig file.
    #[arg(long)]
    pub rig: PathBuf,
    /// A person's neutral OBJ (same vertex count) as the performer's identity (default: a
    /// smooth random change of the rig's neutral).
    #[arg(long)]
    pub identity: Option<PathBuf>,
    /// Expression set: a built-in name or a TOML file (default: the first of arkit-full,
    /// arkit and metahuman-semantic whose every control the rig has, else one built from the
    /// rig's controls).
    #[arg(long)]
    pub expressions: Option<String>,
    /// Seed.
    #[arg(long)]
    pub seed: u64,
    /// Output folder.
    #[arg(short, long)]
    pub output: PathBuf,
    /// The performer: `hard` (mistakes of every kind in a quarter of the captures, shapes
    /// mixed with other shapes, responses c^γ with γ in [0.7, 1.5], 60 correctives) or
    /// `classic` (three mistakes of another region, mixing within a region).
    #[arg(long, default_value = "hard", value_parser = super::experiment::parse_profile)]
    pub profile: crate::synth::Profile,
    /// Perform every capture exactly (no injected mistakes).
    #[arg(long)]
    pub no_mistakes: bool,
    /// Noise standard deviation in rig units (default 0.005·s, s the rig's length scale: 0.005
    /// on a rig in cm; docs/pipeline.md, "Units").
    #[arg(long)]
    pub noise: Option<f64>,
    /// Pixel noise (standard deviation, px) of the landmark takes seen through the synthetic
    /// camera (`camera.json`, `landmarks.json`, `*_landmarks.npy`).
    #[arg(long, default_value_t = crate::synth::view::PIXEL_NOISE)]
    pub pixel_noise: f64,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// The rig's length unit (`m`, `cm` or `mm`), overriding the unit its file records:
    /// every length-dependent default scales with it (docs/formats.md, "Units").
    #[arg(long)]
    pub units: Option<String>,
}

/// Runs a `synth` subcommand.
pub fn run(cmd: SynthCommand) -> anyhow::Result<()> {
    match cmd {
        SynthCommand::Performer(a) => performer(a),
    }
}

/// Frames per ramp of the range of motion.
const ROM_FRAMES_PER_RAMP: usize = 10;
/// Frames of the speech sequence and of the single-controls take.
const SPEECH_FRAMES: usize = 240;

fn performer(a: PerformerArgs) -> anyhow::Result<()> {
    check_performer_args(&a)?;
    let mut file = RigFile::load(&a.rig)?;
    if let Some(u) = &a.units {
        file.set_units("--units", u)?;
    }
    let rig = file.rig.as_rig();
    if rig.output_kind() != crate::rig::OutputKind::Vertices {
        bail!(
            "{}: a {} rig without vertices cannot make mesh captures",
            a.rig.display(),
            rig.framework()
        );
    }
    let identity = match &a.identity {
        Some(p) => Some(read_identity(p, rig)?),
        None => None,
    };
    let set = match &a.expressions {
        Some(s) => ExpressionSet::load(s)?,
        None => synth::default_expression_set(rig)?,
    };
    let resolved = set.resolve(rig)?;
    check_noise_size(a.noise, rig)?;
    let o = synth_options(&a, rig);
    let bar = super::progress::steps("synthetic performer", a.json);
    bar.set_message("synthetic performer: the face");
    let p = Performer::new(rig, identity.as_deref(), &o)?;
    bar.set_message(format!(
        "synthetic performer: {} Simon-Says captures",
        resolved.expressions.len()
    ));
    // The takes' controls first (cheap): what the geometry will cost is known before any of it.
    let rom = synth::range_of_motion(&resolved, o.seed, ROM_FRAMES_PER_RAMP);
    let speech = synth::speech(rig, o.seed, SPEECH_FRAMES);
    let singles = synth::single_controls(&resolved, o.seed, SPEECH_FRAMES);
    let frames = resolved.expressions.len() + rom.len() + speech.len() + singles.len();
    let bytes = frames as f64 * rig.n_outputs() as f64 * 8.0;
    if bytes > MAX_PERFORMER_BYTES {
        bail!(
            "the expression set's {} expressions make {} captures and take frames (a range of motion of {}), {:.1} GB of geometry on this rig; the limit is {:.0} GB: use a smaller expression set",
            resolved.expressions.len(),
            frames,
            rom.len(),
            bytes / 1e9,
            MAX_PERFORMER_BYTES / 1e9
        );
    }
    let (caps, mistakes) = synth::captures(rig, &p, &resolved, &o);
    bar.set_message("synthetic performer: range of motion, speech and single controls");
    let rom_geo = synth::perform(rig, &p, &rom, o.noise, o.seed.wrapping_add(4000));
    let speech_geo = synth::perform(rig, &p, &speech, o.noise, o.seed.wrapping_add(5000));
    let singles_geo = synth::perform(rig, &p, &singles, o.noise, o.seed.wrapping_add(5500));
    bar.set_message("synthetic performer: the takes as 2D landmarks");
    let (lm_set, camera) = synth::view::default_view(
        rig,
        rig.params(),
        io::landmarks::default_set(&file.meta, &a.rig)?,
    );
    let view = crate::rig::LandmarkRig::new(rig, rig.params(), lm_set, Some(camera.clone()))?;
    let seen: Vec<Vec<Vec<f64>>> = [&rom, &speech, &singles]
        .iter()
        .enumerate()
        .map(|(t, take)| {
            let clean = synth::perform(rig, &p, take, 0.0, 0);
            synth::view::observe(
                &view,
                &clean,
                a.pixel_noise,
                o.seed.wrapping_add(6000 + t as u64),
            )
        })
        .collect();
    bar.set_message("synthetic performer: the true and oracle rigs");
    let truth_file = true_rig_file(&a, &file, &p)?;
    let oracle_file = oracle_rig_file(&a, &file, &p)?;
    let perf_json = serde_json::json!({
        "seed": a.seed,
        "rig": a.rig.file_name().map(|n| n.to_string_lossy().into_owned()),
        "expression_set": set.name,
        "options": o,
        "performer": p,
        "mistakes": mistakes,
    });
    let names = rig.control_names().to_vec();
    let topo = rig.topology();
    bar.set_message(format!(
        "synthetic performer: writing {}",
        a.output.display()
    ));
    write_performer(
        &a.output,
        &PerformerFiles {
            set: &set,
            resolved: &resolved,
            caps: &caps,
            topology: topo,
            names: &names,
            rom: &rom,
            rom_geo: &rom_geo,
            speech: &speech,
            speech_geo: &speech_geo,
            singles: &singles,
            singles_geo: &singles_geo,
            performer_json: &perf_json,
            truth_file: &truth_file,
            oracle_file: &oracle_file,
            landmarks: (view.set(), &camera, &seen),
        },
    )?;
    drop(bar);
    print_summary(&a, &set, &resolved, caps.len(), &rom, &speech, &mistakes)?;
    Ok(())
}

/// The inputs and the output folder are usable, `--noise` a finite value ≥ 0 (and below the
/// rig's size: [`check_noise_size`]).
fn check_performer_args(a: &PerformerArgs) -> anyhow::Result<()> {
    let mut plan = io::OutputPlan::new()
        .input("--rig", &a.rig)
        .input_opt("--identity", a.identity.as_ref());
    if let Some(e) = &a.expressions {
        plan = plan.input_if_file("--expressions", e);
    }
    plan.folder("-o", &a.output).check()?;
    if let Some(x) = a.noise {
        if !(x.is_finite() && x >= 0.0) {
            bail!("--noise {x}: expected a finite standard deviation ≥ 0");
        }
    }
    if !(a.pixel_noise.is_finite() && a.pixel_noise >= 0.0) {
        bail!(
            "--pixel-noise {}: expected a finite standard deviation ≥ 0 (px)",
            a.pixel_noise
        );
    }
    Ok(())
}

/// `--noise` at most the rig's size: larger, the captures and takes are noise (1.7e308 made
/// infinite coordinates, which every reader then refuses).
fn check_noise_size(noise: Option<f64>, rig: &dyn crate::rig::Rig) -> anyhow::Result<()> {
    let size = io::robust_box(&rig.rest(rig.params())).map_or(0.0, |b| b.1);
    if let Some(x) = noise.filter(|&x| size > 0.0 && x > size) {
        bail!(
            "--noise {}: more than the rig's size {size:.4}; expected a capture noise well below it (rig units)",
            crate::error::shown(x)
        );
    }
    Ok(())
}

/// The synthetic options of `--seed`, `--no-mistakes` and `--noise` (the defaults scaled to
/// the rig's length unit: [`SynthOptions::for_rig`]).
fn synth_options(a: &PerformerArgs, rig: &dyn crate::rig::Rig) -> SynthOptions {
    let mut o = SynthOptions {
        seed: a.seed,
        ..SynthOptions::for_rig_profile(rig, a.profile)
    };
    if a.no_mistakes {
        o.mistakes = synth::MistakeOptions::none();
    }
    if let Some(x) = a.noise {
        o.noise = x;
    }
    o
}

/// What `synth performer` writes.
struct PerformerFiles<'a> {
    set: &'a ExpressionSet,
    resolved: &'a crate::expressions::ResolvedSet,
    caps: &'a [Vec<f64>],
    topology: Option<&'a crate::rig::Topology>,
    names: &'a [String],
    rom: &'a [Vec<f64>],
    rom_geo: &'a [Vec<f64>],
    speech: &'a [Vec<f64>],
    speech_geo: &'a [Vec<f64>],
    singles: &'a [Vec<f64>],
    singles_geo: &'a [Vec<f64>],
    performer_json: &'a serde_json::Value,
    truth_file: &'a RigFile,
    oracle_file: &'a RigFile,
    /// The landmark set, the camera and the takes (rom, speech, singles) seen as pixels.
    landmarks: (
        &'a crate::rig::LandmarkSet,
        &'a crate::rig::Camera,
        &'a [Vec<Vec<f64>>],
    ),
}

/// Writes the performer folder atomically: `captures/`, `expressions.toml`, the range of
/// motion, speech and single controls with their true controls, `truth/` (performer.json,
/// performer.rig: the θ* rig, oracle.rig: the performer's own linear rig).
fn write_performer(output: &std::path::Path, out: &PerformerFiles) -> crate::Result<()> {
    io::atomic_write_dir(output, |tmp| {
        let cdir = tmp.join("captures");
        std::fs::create_dir(&cdir).map_err(|e| crate::Error::io(&cdir, e))?;
        for (e, v) in out.resolved.expressions.iter().zip(out.caps) {
            io::write_obj(&cdir.join(format!("{}.obj", e.name)), v, out.topology)?;
        }
        let sp = tmp.join("expressions.toml");
        io::atomic_write(&sp, |w| {
            std::io::Write::write_all(w, out.set.text().as_bytes())
                .map_err(|e| crate::Error::io(&sp, e))
        })?;
        io::write_geometry_sequence(&tmp.join("rom.npy"), out.rom_geo, None)?;
        io::write_controls(
            &tmp.join("rom_truth.csv"),
            &ControlTable::new(out.names.to_vec(), out.rom.to_vec()),
        )?;
        io::write_geometry_sequence(&tmp.join("speech.npy"), out.speech_geo, None)?;
        io::write_controls(
            &tmp.join("speech_truth.csv"),
            &ControlTable::new(out.names.to_vec(), out.speech.to_vec()),
        )?;
        io::write_geometry_sequence(&tmp.join("singles.npy"), out.singles_geo, None)?;
        io::write_controls(
            &tmp.join("singles_truth.csv"),
            &ControlTable::new(out.names.to_vec(), out.singles.to_vec()),
        )?;
        let (set, cam, seen) = out.landmarks;
        io::landmarks::write_landmark_set(&tmp.join("landmarks.json"), set)?;
        io::landmarks::write_camera(&tmp.join("camera.json"), cam)?;
        for (name, frames) in ["rom", "speech", "singles"].iter().zip(seen) {
            io::landmarks::write_landmark_frames(
                &tmp.join(format!("{name}_landmarks.npy")),
                &io::landmarks::LandmarkFrames {
                    dim: 2,
                    frames: frames.clone(),
                },
            )?;
        }
        let tdir = tmp.join("truth");
        std::fs::create_dir(&tdir).map_err(|e| crate::Error::io(&tdir, e))?;
        let pj = tdir.join("performer.json");
        let text = serde_json::to_string_pretty(out.performer_json)
            .map_err(|e| crate::Error::invalid(format!("performer.json: {e}")))?;
        io::atomic_write(&pj, |w| {
            std::io::Write::write_all(w, text.as_bytes()).map_err(|e| crate::Error::io(&pj, e))
        })?;
        out.truth_file.save(&tdir.join("performer.rig"))?;
        out.oracle_file.save(&tdir.join("oracle.rig"))
    })
}

/// Prints the summary (as JSON with `--json`).
fn print_summary(
    a: &PerformerArgs,
    set: &ExpressionSet,
    resolved: &crate::expressions::ResolvedSet,
    n_captures: usize,
    rom: &[Vec<f64>],
    speech: &[Vec<f64>],
    mistakes: &[synth::Mistake],
) -> anyhow::Result<()> {
    if a.json {
        let v = serde_json::json!({
            "output": a.output,
            "expression_set": set.name,
            "captures": resolved.expressions.iter().map(|e| &e.name).collect::<Vec<_>>(),
            "left_out": resolved.skipped,
            "rom_frames": rom.len(),
            "speech_frames": speech.len(),
            "singles_frames": SPEECH_FRAMES,
            "mistakes": mistakes,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "wrote {}: {} captures ({}), {} ROM frames, {} speech frames, {} single-control frames (each also as 2D landmarks: *_landmarks.npy through camera.json, {} px noise), {} injected mistakes (truth/)",
            a.output.display(),
            n_captures,
            set.name,
            rom.len(),
            speech.len(),
            SPEECH_FRAMES,
            a.pixel_noise,
            mistakes.len()
        );
        super::print_left_out(resolved);
    }
    Ok(())
}

/// The most geometry (bytes of f64 coordinates over the captures and the takes) that
/// `synth performer` generates: an expression set of thousands of expressions would
/// otherwise fill memory (a set of 10,000 made a 200,000-frame range of motion).
pub const MAX_PERFORMER_BYTES: f64 = 4e9;

/// A person's neutral (`--identity`): the rig's vertex count, not collapsed.
fn read_identity(p: &std::path::Path, rig: &dyn crate::rig::Rig) -> anyhow::Result<Vec<f64>> {
    let m = io::read_mesh(p)?;
    if m.n_vertices() != rig.n_points() {
        bail!(
            "{}: {} vertices; expected the rig's {} (same topology)",
            p.display(),
            m.n_vertices(),
            rig.n_points()
        );
    }
    let size = io::robust_box(&rig.rest(rig.params())).map_or(0.0, |b| b.1);
    io::check_not_collapsed(p, "the identity", &m.positions, size)?;
    io::check_magnitude(p, "the identity", &m.positions, &rig.rest(rig.params()))?;
    Ok(m.positions)
}

/// The performer's oracle rig ([`synth::oracle_rig`]: its own geometry for each control alone,
/// the best a linear tracking rig can do) as a rig file (the template's units and scale).
fn oracle_rig_file(a: &PerformerArgs, file: &RigFile, p: &Performer) -> anyhow::Result<RigFile> {
    let mut oracle: crate::io::AnyRig = synth::oracle_rig(file.rig.as_rig(), p)
        .with_context(|| format!("{}: building the oracle rig", a.rig.display()))?
        .into();
    if let Some(s) = file.rig.as_rig().inputs().length_scale() {
        oracle.as_rig_mut().inputs_mut().set_length_scale(Some(s));
    }
    Ok(performer_rig_file(a, file, oracle, "oracle"))
}

/// The performer's true rig as a rig file (the template's units, its provenance named).
fn true_rig_file(a: &PerformerArgs, file: &RigFile, p: &Performer) -> anyhow::Result<RigFile> {
    let mut truth_rig = file.rig.clone();
    synth::true_rig(truth_rig.as_rig_mut(), p)
        .with_context(|| format!("{}: building the true rig", a.rig.display()))?;
    Ok(performer_rig_file(a, file, truth_rig, "true"))
}

/// One of the performer's rigs (`what`: true, oracle) as a rig file in the template's units,
/// its provenance naming the seed and the template.
fn performer_rig_file(
    a: &PerformerArgs,
    file: &RigFile,
    rig: crate::io::AnyRig,
    what: &str,
) -> RigFile {
    RigFile::new(
        rig,
        RigMeta {
            units: file.meta.units.clone(),
            provenance: io::rigfile::Provenance {
                source: Some(format!(
                    "facecal synth performer: the {what} rig of seed {} for {}",
                    a.seed,
                    a.rig.file_name().unwrap_or_default().to_string_lossy()
                )),
                command: None,
                facecal_version: String::new(),
            },
            ..Default::default()
        },
    )
}
