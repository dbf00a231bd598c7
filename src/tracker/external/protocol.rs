//! The external-tracker protocol (`docs/external-tracker.md`): the messages and files facecal
//! and a black box exchange — the requests of the JSON-lines mode and their answers, the
//! arguments of the one-shot mode, the (F, M) / (F, n) arrays of a batch, the `.rig` file of
//! θ_T — and their checks. How the process is run (spawning, pipes, timeouts) is
//! [`super::process`]'s.
//!
//! The rig goes to the tracker as a `.rig` file written by `io::rigfile`: `io` sits below
//! `tracker` (it knows rigs and files, nothing of trackers), so the protocol uses the one
//! rig-file format rather than a second one.

use crate::error::{Error, Result};
use crate::io::npy::Array;
use crate::io::rigfile::{AnyRig, RigFile, RigMeta};
use crate::rig::{Rig, RigExt};
use crate::tracker::{check_target, TrackRequest};
use std::path::{Path, PathBuf};

/// The protocol version facecal speaks (sent in `hello`). Version 2: every request carries an
/// `id` that its answer must echo.
pub const PROTOCOL_VERSION: u32 = 2;
/// The longest answer line facecal reads from a JSON-lines tracker (16 MiB; one frame's
/// controls take a few kB): a tracker that writes more without a newline is stopped with an
/// error instead of filling memory.
pub const MAX_LINE_BYTES: usize = 16 << 20;

/// How facecal talks to the tracker process.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// A long-lived process speaking JSON lines on stdin/stdout (spec `external:CMD`).
    JsonLines,
    /// One process per batch, arguments on the command line (spec `external-oneshot:CMD`).
    OneShot,
}

/// `{"op":"hello","version":1}`, sent once after start.
pub(super) fn hello() -> serde_json::Value {
    serde_json::json!({"op": "hello", "version": PROTOCOL_VERSION})
}

/// The message for a `hello` answer that names another protocol version; None when it names
/// none or this one.
pub(super) fn version_mismatch(answer: &serde_json::Value) -> Option<String> {
    let ver = answer.get("version").and_then(|x| x.as_u64())?;
    (ver != u64::from(PROTOCOL_VERSION))
        .then(|| format!("speaks protocol version {ver}; facecal speaks {PROTOCOL_VERSION}"))
}

/// `{"op":"rig","path":…}`: load the rig file at `path`.
pub(super) fn rig(path: &Path) -> serde_json::Value {
    serde_json::json!({"op": "rig", "path": path})
}

/// `{"op":"track",…}`: track the frames of one batch.
pub(super) fn track(
    frames: &Path,
    out: &Path,
    warm: &Option<PathBuf>,
    free: &Option<PathBuf>,
) -> serde_json::Value {
    serde_json::json!({
        "op": "track",
        "frames": frames,
        "out": out,
        "warm": warm,
        "free": free,
    })
}

/// The arguments of one one-shot run: `--rig --frames --out [--warm] [--free]`.
pub(super) fn oneshot_args<'a>(
    rig: &'a Path,
    frames: &'a Path,
    out: &'a Path,
    warm: &'a Option<PathBuf>,
    free: &'a Option<PathBuf>,
) -> Vec<(&'static str, &'a Path)> {
    let mut args: Vec<(&str, &Path)> = vec![("--rig", rig), ("--frames", frames), ("--out", out)];
    if let Some(p) = warm {
        args.push(("--warm", p));
    }
    if let Some(p) = free {
        args.push(("--free", p));
    }
    args
}

/// The arrays of one batch of F requests on a rig with M outputs and n controls: `frames`
/// (F, M); `warm` (F, n), rows of NaN for frames without a warm start, when any request has
/// one; `free` (F, n), 1 = may be nonzero, when any request has a decimation mask.
pub(super) struct Batch {
    pub frames: Vec<f64>,
    pub warm: Option<Vec<f64>>,
    pub free: Option<Vec<f64>>,
}

impl Batch {
    /// The arrays of `reqs`, each target and warm start / mask checked against the rig.
    pub fn encode(rig: &dyn Rig, reqs: &[TrackRequest]) -> Result<Batch> {
        let (f, m, n) = (reqs.len(), rig.n_outputs(), rig.n_controls());
        let mut frames = Vec::with_capacity(f * m);
        for r in reqs {
            check_target(rig, r.target)?;
            frames.extend_from_slice(r.target);
        }
        let mut warm = reqs.iter().any(|r| r.warm.is_some()).then(Vec::new);
        let mut free = reqs.iter().any(|r| r.free.is_some()).then(Vec::new);
        for r in reqs {
            if let Some(w) = warm.as_mut() {
                match r.warm {
                    Some(x) if x.len() != n => return Err(Error::shape("warm start", n, x.len())),
                    Some(x) => w.extend_from_slice(x),
                    None => w.extend(std::iter::repeat_n(f64::NAN, n)),
                }
            }
            if let Some(fr) = free.as_mut() {
                match r.free {
                    Some(x) if x.len() != n => {
                        return Err(Error::shape("decimation mask (free)", n, x.len()))
                    }
                    Some(x) => fr.extend(x.iter().map(|&b| if b { 1.0 } else { 0.0 })),
                    None => fr.extend(std::iter::repeat_n(1.0, n)),
                }
            }
        }
        Ok(Batch { frames, warm, free })
    }
}

/// Parses one answer line of the JSON-lines protocol: `{"ok":true,…}` → Ok(Ok),
/// `{"ok":false,"error":…}` → Ok(Err); anything else is `Err` with a message quoting the line.
pub fn parse_answer(
    line: &str,
) -> std::result::Result<std::result::Result<serde_json::Value, String>, String> {
    let short: String = line.chars().take(200).collect();
    let v: serde_json::Value = crate::files::json(line.as_bytes())
        .map_err(|e| format!("malformed answer (not JSON: {e}): `{short}`"))?;
    match v.get("ok").and_then(|o| o.as_bool()) {
        Some(true) => Ok(Ok(v)),
        Some(false) => Ok(Err(v
            .get("error")
            .and_then(|e| e.as_str())
            .unwrap_or("(no error message)")
            .to_string())),
        None => Err(format!(
            "malformed answer (expected an object with a boolean `ok`): `{short}`"
        )),
    }
}

/// How far (as a share of a control's range) a black box's control may lie outside the
/// control's bounds and be clamped back; further is an error.
pub const BOUNDS_SLACK: f64 = 1e-3;

/// Validates the controls array a black box wrote for `f` frames of a rig with `n` controls:
/// shape (f, n), every value finite and inside its control's `bounds` (within
/// [`BOUNDS_SLACK`] of the range, clamped there; `names` name the control in the message).
/// Returns the values, or a message.
pub fn check_controls(
    a: Array,
    f: usize,
    n: usize,
    bounds: &[(f64, f64)],
    names: &[String],
) -> std::result::Result<Vec<f64>, String> {
    if a.shape != [f, n] {
        return Err(format!(
            "wrote controls of shape {:?}; expected ({f}, {n}) (frames × rig controls)",
            a.shape
        ));
    }
    if let Some(i) = a.data.iter().position(|v| !v.is_finite()) {
        return Err(format!(
            "returned a non-finite control ({}) for frame {}, control {}",
            a.data[i],
            i / n,
            i % n
        ));
    }
    let mut data = a.data;
    for (i, v) in data.iter_mut().enumerate() {
        let Some(&(lo, hi)) = bounds.get(i % n) else {
            continue;
        };
        let slack = BOUNDS_SLACK * (hi - lo).abs().max(1.0);
        if *v < lo - slack || *v > hi + slack {
            let name = names.get(i % n).map_or("?", String::as_str);
            return Err(format!(
                "returned {v} for control `{name}` (frame {}), outside its bounds [{lo}, {hi}]",
                i / n
            ));
        }
        *v = v.clamp(lo, hi);
    }
    Ok(data)
}

/// The tracking rig as a [`RigFile`] whose rig parameters are θ.
pub fn export_rig(rig: &dyn Rig, theta: &[f64]) -> Result<RigFile> {
    if theta.len() != rig.n_params() {
        return Err(Error::shape(
            "tracking parameters θ_T",
            rig.n_params(),
            theta.len(),
        ));
    }
    let Some(mut file) = AnyRig::from_dyn(rig) else {
        return Err(Error::invalid(format!(
            "a `{}` rig cannot be written to a .rig file for an external tracker (supported: {})",
            rig.framework(),
            crate::io::rigfile::FRAMEWORKS.join(", ")
        )));
    };
    file.as_rig_mut().set_params(theta);
    Ok(RigFile::new(file, RigMeta::default()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn answers_are_parsed_strictly() {
        assert!(parse_answer(r#"{"ok":true}"#).unwrap().is_ok());
        assert_eq!(
            parse_answer(r#"{"ok":false,"error":"boom"}"#)
                .unwrap()
                .unwrap_err(),
            "boom"
        );
        assert!(parse_answer("hello").unwrap_err().contains("not JSON"));
        assert!(parse_answer(r#"{"ok":1}"#)
            .unwrap_err()
            .contains("boolean `ok`"));
    }
}
