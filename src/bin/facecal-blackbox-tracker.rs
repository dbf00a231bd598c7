//! An example closed-source tracker for facecal's external-tracker protocol
//! (`docs/external-tracker.md`), used by the tests and as a template.
//!
//! It deliberately does *not* invert the rig exactly. For the rig R(c; θ) of the `.rig` file
//! (θ = the file's rig parameters) and a target v it
//! 1. solves the ridge least-squares problem min_c ‖R(c; θ) − v‖² + λ‖c‖², λ = 1e-3, in its own
//!    frame (the plain sum of squares over all coordinates, not facecal's per-point mean), in
//!    closed form for rigs affine in c (JᵀJ factored once per rig) and by 20 Gauss-Newton steps
//!    otherwise (from the warm start when given); controls outside a `free` mask are held at 0;
//! 2. clamps every control to [0, 1] (intersected with the rig's bounds);
//! 3. applies a dead zone: controls below 0.02 become 0;
//! 4. "seals the lips" (a threshold behaviour like Section 5.3's lip sealing): when the rig has
//!    `mouthClose` and `jawOpen` and the solved `mouthClose` exceeds 0.5, `mouthClose` is set to
//!    `jawOpen`, so the output jumps across that threshold of the geometry.
//!
//! Modes: with `--rig RIG --frames FRAMES.npy --out CONTROLS.npy [--warm W.npy] [--free F.npy]`
//! it tracks one batch and exits (one shot); without `--rig` it serves JSON lines on
//! stdin/stdout until stdin closes. Misbehaviour for tests: `--crash-after N` (exit 3 on the
//! track request after N successful ones), `--crash-once MARKER` (exit 3 on the first track
//! request of any process while the file MARKER does not exist, creating it: a tracker that
//! crashes once, then works), `--hang` (never answer a track request),
//! `--garbage` (answer / write something that is not JSON / not .npy), `--nan` (a NaN
//! control), `--wrong-shape` (one column too many).

// Numeric loops index several arrays in lock-step, as in the library.
#![allow(clippy::needless_range_loop)]

use clap::Parser;
use facecal::io::npy::{read_array, write_npy_f64};
use facecal::io::rigfile::RigFile;
use facecal::linalg;
use facecal::rig::{Rig, RigExt};
use faer::Mat;
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

const RIDGE: f64 = 1e-3;
const DEAD_ZONE: f64 = 0.02;
const SEAL_ABOVE: f64 = 0.5;

#[derive(Parser, Debug)]
#[command(about = "Example black-box tracker speaking facecal's external-tracker protocol")]
struct Args {
    /// One-shot mode: the tracking rig.
    #[arg(long)]
    rig: Option<PathBuf>,
    /// One-shot mode: (F, M) target geometries.
    #[arg(long)]
    frames: Option<PathBuf>,
    /// One-shot mode: where to write the (F, n) controls.
    #[arg(long)]
    out: Option<PathBuf>,
    /// One-shot mode: (F, n) warm starts (NaN rows: none).
    #[arg(long)]
    warm: Option<PathBuf>,
    /// One-shot mode: (F, n) decimation mask (1 = may be nonzero).
    #[arg(long)]
    free: Option<PathBuf>,
    /// Exit with status 3 on the track request after N successful ones.
    #[arg(long)]
    crash_after: Option<usize>,
    /// Exit with status 3 on a track request when this file does not exist, after creating it
    /// (so only the first request of all the processes sharing MARKER crashes).
    #[arg(long, value_name = "MARKER")]
    crash_once: Option<PathBuf>,
    /// Never answer track requests.
    #[arg(long)]
    hang: bool,
    /// Answer track requests with a line that is not JSON (one shot: write a non-.npy file).
    #[arg(long)]
    garbage: bool,
    /// Return a NaN control.
    #[arg(long)]
    nan: bool,
    /// Return one control column too many.
    #[arg(long)]
    wrong_shape: bool,
    /// Return this value as the first control of every frame (e.g. outside its bounds).
    #[arg(long, value_name = "VALUE", allow_negative_numbers = true)]
    first_control: Option<f64>,
    /// Answer every track request twice (a protocol error facecal must catch).
    #[arg(long)]
    answer_twice: bool,
    /// Answer without the request's id (a tracker of protocol version 1).
    #[arg(long)]
    no_id: bool,
}

/// The loaded rig and its factorisation.
struct Solver {
    rig: Box<dyn Rig>,
    theta: Vec<f64>,
    /// For rigs affine in c: R(0), J and (JᵀJ + λI)⁻¹.
    affine: Option<(Vec<f64>, Mat<f64>, Mat<f64>)>,
    mouth_close: Option<usize>,
    jaw_open: Option<usize>,
}

impl Solver {
    fn load(path: &Path) -> Result<Solver, String> {
        let file = RigFile::load(path).map_err(|e| e.to_string())?;
        let rig: Box<dyn Rig> = file.rig.into_boxed();
        let theta = rig.params().to_vec();
        let n = rig.n_controls();
        let affine = rig.is_affine_in_c().then(|| {
            let zero = vec![0.0; n];
            let r0 = rig.eval(&zero, &theta);
            let j = rig.jacobian_c(&zero, &theta);
            let g = ridge_gram(&j);
            (r0, j, linalg::pinv(&g, 1e-14))
        });
        Ok(Solver {
            mouth_close: rig.control_index("mouthClose"),
            jaw_open: rig.control_index("jawOpen"),
            rig,
            theta,
            affine,
        })
    }

    fn n(&self) -> usize {
        self.rig.n_controls()
    }

    /// The raw ridge solution for one target.
    fn solve(&self, v: &[f64], warm: Option<&[f64]>, free: Option<&[bool]>) -> Vec<f64> {
        let n = self.n();
        let cols: Vec<usize> = (0..n).filter(|&i| free.is_none_or(|f| f[i])).collect();
        if let (Some((r0, j, ginv)), None) = (&self.affine, free) {
            let b = linalg::matvec_t(j, &linalg::sub(v, r0));
            return linalg::matvec(ginv, &b);
        }
        // Gauss-Newton on the free controls (one step is exact for affine rigs).
        let mut c = warm.map_or(vec![0.0; n], |w| w.to_vec());
        for i in 0..n {
            if !cols.contains(&i) {
                c[i] = 0.0;
            }
        }
        let steps = if self.affine.is_some() { 1 } else { 20 };
        for _ in 0..steps {
            let r = linalg::sub(&self.rig.eval(&c, &self.theta), v);
            let j = self.rig.jacobian_c_cols(&c, &self.theta, &cols);
            let g = ridge_gram(&j);
            let grad: Vec<f64> = linalg::matvec_t(&j, &r)
                .iter()
                .zip(&cols)
                .map(|(x, &i)| -(x + RIDGE * c[i]))
                .collect();
            let (d, _) = linalg::sym_pinv_solve(&g, &grad, 1e-14);
            for (k, &i) in cols.iter().enumerate() {
                c[i] += d[k];
            }
            if linalg::norm(&d) < 1e-12 {
                break;
            }
        }
        c
    }

    /// Clamping, dead zone, lip sealing.
    fn postprocess(&self, mut c: Vec<f64>) -> Vec<f64> {
        for (x, (lo, hi)) in c.iter_mut().zip(self.rig.bounds()) {
            *x = x.clamp(lo.max(0.0), hi.min(1.0).max(lo.max(0.0)));
            if *x < DEAD_ZONE {
                *x = 0.0;
            }
        }
        if let (Some(mc), Some(jo)) = (self.mouth_close, self.jaw_open) {
            if c[mc] > SEAL_ABOVE {
                c[mc] = c[jo];
            }
        }
        c
    }

    fn track(
        &self,
        frames: &Path,
        warm: Option<&Path>,
        free: Option<&Path>,
    ) -> Result<(usize, Vec<f64>), String> {
        let (m, n) = (self.rig.n_outputs(), self.n());
        let a = read_array(frames, None).map_err(|e| e.to_string())?;
        if a.shape.len() != 2 || a.shape[1] != m {
            return Err(format!(
                "frames have shape {:?}; expected (F, {m})",
                a.shape
            ));
        }
        let f = a.shape[0];
        let read_fn = |p: Option<&Path>, what: &str| -> Result<Option<Vec<f64>>, String> {
            let Some(p) = p else { return Ok(None) };
            let x = read_array(p, None).map_err(|e| e.to_string())?;
            if x.shape != [f, n] {
                return Err(format!(
                    "{what} has shape {:?}; expected ({f}, {n})",
                    x.shape
                ));
            }
            Ok(Some(x.data))
        };
        let warm = read_fn(warm, "warm")?;
        let free = read_fn(free, "free")?;
        let mut out = Vec::with_capacity(f * n);
        for k in 0..f {
            let row = |x: &Option<Vec<f64>>| x.as_ref().map(|d| d[k * n..(k + 1) * n].to_vec());
            let w = row(&warm).filter(|w| w.iter().all(|v| v.is_finite()));
            // An all-free row is no mask (the factored path, identical to no mask at all).
            let fr: Option<Vec<bool>> = row(&free)
                .map(|r| r.iter().map(|&x| x != 0.0).collect::<Vec<bool>>())
                .filter(|m| m.iter().any(|b| !b));
            let raw = self.solve(&a.data[k * m..(k + 1) * m], w.as_deref(), fr.as_deref());
            let mut c = self.postprocess(raw);
            if let Some(fr) = &fr {
                for i in 0..n {
                    if !fr[i] {
                        c[i] = 0.0;
                    }
                }
            }
            out.extend(c);
        }
        Ok((f, out))
    }
}

/// JᵀJ + λI.
fn ridge_gram(j: &Mat<f64>) -> Mat<f64> {
    let mut g = linalg::gram(j);
    for b in 0..g.ncols() {
        g[(b, b)] += RIDGE;
    }
    g
}

/// Tracks one batch and writes the controls, applying the misbehaviour flags.
fn track_and_write(
    args: &Args,
    solver: &Solver,
    frames: &Path,
    out: &Path,
    warm: Option<&Path>,
    free: Option<&Path>,
) -> Result<(), String> {
    let (f, mut c) = solver.track(frames, warm, free)?;
    let mut n = solver.n();
    if args.nan && !c.is_empty() {
        c[0] = f64::NAN;
    }
    if let Some(v) = args.first_control {
        for row in c.chunks_mut(n.max(1)) {
            row[0] = v;
        }
    }
    if args.wrong_shape {
        c = c
            .chunks(n.max(1))
            .flat_map(|r| r.iter().copied().chain([0.0]))
            .collect();
        n += 1;
    }
    write_npy_f64(out, &[f, n], &c).map_err(|e| e.to_string())
}

/// `--crash-once MARKER`: crash (exit 3) when MARKER does not exist yet, creating it first.
fn crash_once(args: &Args) {
    if let Some(m) = &args.crash_once {
        if std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(m)
            .is_ok()
        {
            eprintln!("facecal-blackbox-tracker: crashing on purpose, once (--crash-once)");
            std::process::exit(3);
        }
    }
}

fn hang() -> ! {
    loop {
        std::thread::sleep(std::time::Duration::from_secs(3600));
    }
}

fn oneshot(args: &Args, rig: &Path) -> Result<(), String> {
    let (Some(frames), Some(out)) = (&args.frames, &args.out) else {
        return Err("one-shot mode needs --rig, --frames and --out".into());
    };
    if args.crash_after == Some(0) {
        eprintln!("facecal-blackbox-tracker: crashing on purpose (--crash-after 0)");
        std::process::exit(3);
    }
    crash_once(args);
    if args.hang {
        hang();
    }
    let solver = Solver::load(rig)?;
    if args.garbage {
        return std::fs::write(out, b"this is not an npy file").map_err(|e| e.to_string());
    }
    track_and_write(
        args,
        &solver,
        frames,
        out,
        args.warm.as_deref(),
        args.free.as_deref(),
    )
}

fn path_field(msg: &serde_json::Value, key: &str) -> Result<Option<PathBuf>, String> {
    match msg.get(key) {
        None | Some(serde_json::Value::Null) => Ok(None),
        Some(serde_json::Value::String(s)) => Ok(Some(PathBuf::from(s))),
        Some(v) => Err(format!("`{key}` must be a path or null, got {v}")),
    }
}

fn serve(args: &Args) -> Result<(), String> {
    let stdin = std::io::stdin();
    let mut stdout = std::io::stdout().lock();
    let mut solver: Option<Solver> = None;
    let mut tracked = 0usize;
    for line in stdin.lock().lines() {
        let line = line.map_err(|e| e.to_string())?;
        if line.trim().is_empty() {
            continue;
        }
        let answer: Result<serde_json::Value, String> = (|| {
            let msg: serde_json::Value =
                serde_json::from_str(&line).map_err(|e| format!("request is not JSON: {e}"))?;
            match msg.get("op").and_then(|o| o.as_str()) {
                Some("hello") => Ok(serde_json::json!({
                    "ok": true, "version": 2, "name": "facecal-blackbox-tracker"
                })),
                Some("rig") => {
                    let p = path_field(&msg, "path")?.ok_or("`rig` needs a path")?;
                    solver = Some(Solver::load(&p)?);
                    Ok(serde_json::json!({"ok": true}))
                }
                Some("track") => {
                    if args.crash_after.is_some_and(|n| tracked >= n) {
                        eprintln!(
                            "facecal-blackbox-tracker: crashing on purpose after {tracked} requests"
                        );
                        std::process::exit(3);
                    }
                    crash_once(args);
                    if args.hang {
                        hang();
                    }
                    let s = solver.as_ref().ok_or("`track` before any `rig`")?;
                    let frames = path_field(&msg, "frames")?.ok_or("`track` needs frames")?;
                    let out = path_field(&msg, "out")?.ok_or("`track` needs out")?;
                    let warm = path_field(&msg, "warm")?;
                    let free = path_field(&msg, "free")?;
                    track_and_write(args, s, &frames, &out, warm.as_deref(), free.as_deref())?;
                    tracked += 1;
                    Ok(serde_json::json!({"ok": true}))
                }
                Some(op) => Err(format!("unknown op `{op}`")),
                None => Err("request has no `op`".into()),
            }
        })();
        // Every answer echoes its request's id (protocol version 2).
        let id = serde_json::from_str::<serde_json::Value>(&line)
            .ok()
            .and_then(|m| m.get("id").cloned());
        let with_id = |mut v: serde_json::Value| {
            if let (Some(id), false) = (&id, args.no_id) {
                v["id"] = id.clone();
            }
            v.to_string()
        };
        let reply = match answer {
            Ok(v) if args.garbage && msg_is_track(&line) => {
                let _ = v;
                "garbage, not json".to_string()
            }
            Ok(v) => with_id(v),
            Err(e) => with_id(serde_json::json!({"ok": false, "error": e})),
        };
        writeln!(stdout, "{reply}").map_err(|e| e.to_string())?;
        if args.answer_twice && msg_is_track(&line) {
            writeln!(stdout, "{reply}").map_err(|e| e.to_string())?;
        }
        stdout.flush().map_err(|e| e.to_string())?;
    }
    Ok(())
}

fn msg_is_track(line: &str) -> bool {
    serde_json::from_str::<serde_json::Value>(line)
        .ok()
        .and_then(|m| m.get("op").and_then(|o| o.as_str()).map(|o| o == "track"))
        .unwrap_or(false)
}

fn main() {
    let args = Args::parse();
    let r = match &args.rig {
        Some(rig) => oneshot(&args, rig),
        None => serve(&args),
    };
    if let Err(e) = r {
        eprintln!("facecal-blackbox-tracker: {e}");
        std::process::exit(2);
    }
}
