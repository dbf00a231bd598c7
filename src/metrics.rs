//! Animation-focused metrics of tracked controls against ground truth (Section 6.5 of the
//! supplement): control errors (MAE, L2) per control and averaged over frames, split into
//! primary entries (truth ≠ 0) and spurious ones (truth = 0), and into primary vs tweaker
//! controls; sparsity (controls above 0.1 per frame); false activations; and, given a rig and
//! the tracked geometry, the geometry error of the tracked controls.
//!
//! Definitions (F frames, n controls, t tracked, g truth):
//! - per control j: `mae_j = Σ_f |t_fj − g_fj| / F`, `l2_j = sqrt(Σ_f (t_fj − g_fj)² / F)`
//!   (root mean square over frames);
//! - per frame f: `mae_f = Σ_j |t_fj − g_fj| / n`, `l2_f = ‖t_f − g_f‖₂`; the report gives
//!   their averages over frames;
//! - primary entries: (f, j) with `|g_fj| > ZERO`; spurious entries: `|g_fj| ≤ ZERO`, of
//!   which *active* ones have `t_fj > ZERO` (a control the tracker used that the truth did
//!   not);
//! - sparsity: mean over frames of the number of controls with value > [`SPARSITY_THRESHOLD`];
//! - false activations: entries with `t_fj > 0.1` while `g_fj < 0.01`.

use crate::error::{Error, Result};
use crate::rig::{Rig, RigExt};
use rayon::prelude::*;
use serde::Serialize;
use std::path::Path;

/// Sparsity threshold of Section 6.5: a control counts as used when its value exceeds it.
pub const SPARSITY_THRESHOLD: f64 = 0.1;
/// A truth value below this counts as "off" for false activations.
pub const FALSE_ACTIVATION_TRUTH: f64 = 0.01;
/// Values with magnitude at most this count as zero (primary / spurious split).
pub const ZERO: f64 = 1e-9;

/// Primary vs tweaker classification of controls (Section 6.5).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Classes {
    /// Per control (in the order of the names given), true for a tweaker.
    pub tweaker: Vec<bool>,
    /// Where the classification came from (for reports).
    pub source: String,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct ClassesFile {
    tweakers: Vec<String>,
}

impl Classes {
    /// The default: a control is a tweaker when its name starts with `tweak` (any case).
    pub fn by_prefix(names: &[String]) -> Classes {
        Classes {
            tweaker: names
                .iter()
                .map(|n| n.to_lowercase().starts_with("tweak"))
                .collect(),
            source: "names starting with `tweak`".into(),
        }
    }

    /// A TOML file `tweakers = ["name", …]`; every name must be one of `names`.
    pub fn load(path: &Path, names: &[String]) -> Result<Classes> {
        let text = crate::files::read_to_string(path)?;
        let f: ClassesFile = toml::from_str(&text).map_err(|e| {
            let line = e.span().map(|s| text[..s.start].lines().count().max(1));
            Error::parse(
                path,
                line,
                format!("{}; expected `tweakers = [\"name\", …]`", e.message()),
            )
        })?;
        let mut tweaker = vec![false; names.len()];
        for t in &f.tweakers {
            match names.iter().position(|n| n == t) {
                Some(i) => tweaker[i] = true,
                None => {
                    let line = text
                        .lines()
                        .position(|l| l.contains(&format!("\"{t}\"")))
                        .map(|i| i + 1);
                    return Err(Error::parse(
                        path,
                        line,
                        format!("field `tweakers`: `{t}` is not one of the evaluated controls"),
                    ));
                }
            }
        }
        Ok(Classes {
            tweaker,
            source: path.display().to_string(),
        })
    }
}

/// Errors of one control.
#[derive(Clone, Debug, Serialize)]
pub struct ControlMetrics {
    /// Control name.
    pub name: String,
    /// `primary` or `tweaker`.
    pub class: &'static str,
    /// Mean absolute error over frames.
    pub mae: f64,
    /// Root mean square error over frames.
    pub l2: f64,
    /// Frames where the truth is nonzero.
    pub primary_frames: usize,
    /// Frames where the truth is zero but the tracked value is > 0.
    pub spurious_frames: usize,
}

/// Mean absolute and L2 errors over a group of entries.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ErrorStats {
    /// Number of (frame, control) entries in the group.
    pub entries: usize,
    /// Mean absolute error over the entries (0 when empty).
    pub mae: f64,
    /// Root mean square error over the entries (0 when empty).
    pub rms: f64,
}

impl ErrorStats {
    fn from_sums(entries: usize, abs: f64, sq: f64) -> ErrorStats {
        if entries == 0 {
            return ErrorStats::default();
        }
        ErrorStats {
            entries,
            mae: abs / entries as f64,
            rms: (sq / entries as f64).sqrt(),
        }
    }
}

/// Geometry error of the tracked controls (RMS per vertex, per frame).
#[derive(Clone, Debug, Serialize)]
pub struct GeometryError {
    /// Mean over frames of the per-frame RMS vertex error.
    pub rms_mean: f64,
    /// Max over frames of the per-frame RMS vertex error.
    pub rms_max: f64,
    /// Frame (0-based row) of the max.
    pub worst_frame: usize,
    /// Mean over frames of each point's distance (for heat maps).
    #[serde(skip)]
    pub per_point: Vec<f64>,
}

/// Everything `facecal eval` reports.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    /// Number of frames.
    pub frames: usize,
    /// Number of controls.
    pub controls: usize,
    /// Mean over frames of the per-frame mean absolute error.
    pub mae: f64,
    /// Mean over frames of the per-frame L2 norm of the error.
    pub l2: f64,
    /// Entries where the truth is nonzero.
    pub primary: ErrorStats,
    /// Entries where the truth is zero (their error is the tracked value).
    pub spurious: ErrorStats,
    /// Entries where the truth is zero and the tracked value is > 0.
    pub spurious_active: usize,
    /// Errors of the primary-class controls (all entries).
    pub primary_controls: ErrorStats,
    /// Errors of the tweaker-class controls (all entries).
    pub tweaker_controls: ErrorStats,
    /// Number of tweaker controls.
    pub n_tweakers: usize,
    /// Where the classes came from.
    pub classes: String,
    /// Mean number of tracked controls > 0.1 per frame.
    pub sparsity_tracked: f64,
    /// Mean number of truth controls > 0.1 per frame.
    pub sparsity_truth: f64,
    /// Entries with tracked > 0.1 while truth < 0.01.
    pub false_activations: usize,
    /// Per control.
    pub per_control: Vec<ControlMetrics>,
    /// Geometry error, when a rig and the tracked geometry were given.
    pub geometry: Option<GeometryError>,
}

/// The metrics of Section 6.5 for `tracked` against `truth` (frames × controls, columns named
/// `names`, same order in both); `classes` gives the tweakers. Errors when the shapes
/// disagree (naming the frame) or a value is not finite.
pub fn evaluate(
    names: &[String],
    tracked: &[Vec<f64>],
    truth: &[Vec<f64>],
    classes: &Classes,
) -> Result<EvalReport> {
    let n = names.len();
    let nf = tracked.len();
    if truth.len() != nf {
        return Err(Error::shape("frames of the truth", nf, truth.len()));
    }
    if classes.tweaker.len() != n {
        return Err(Error::shape("control classes", n, classes.tweaker.len()));
    }
    for (what, t) in [("tracked", tracked), ("truth", truth)] {
        for (f, row) in t.iter().enumerate() {
            if row.len() != n {
                return Err(Error::shape(format!("{what} frame {f}"), n, row.len()));
            }
            if let Some(j) = row.iter().position(|x| !x.is_finite()) {
                return Err(Error::invalid(format!(
                    "{what} frame {f}, control `{}` is not finite",
                    names[j]
                )));
            }
        }
    }
    let mut abs_c = vec![0.0; n];
    let mut sq_c = vec![0.0; n];
    let mut prim_c = vec![0usize; n];
    let mut spur_c = vec![0usize; n];
    let (mut p_n, mut p_abs, mut p_sq) = (0usize, 0.0, 0.0);
    let (mut s_n, mut s_abs, mut s_sq) = (0usize, 0.0, 0.0);
    let (mut mae_sum, mut l2_sum) = (0.0, 0.0);
    let (mut used_t, mut used_g, mut false_act) = (0usize, 0usize, 0usize);
    for (t, g) in tracked.iter().zip(truth) {
        let mut fa = 0.0;
        let mut fs = 0.0;
        for j in 0..n {
            let e = t[j] - g[j];
            let (a, s) = (e.abs(), e * e);
            abs_c[j] += a;
            sq_c[j] += s;
            fa += a;
            fs += s;
            if g[j].abs() > ZERO {
                p_n += 1;
                p_abs += a;
                p_sq += s;
                prim_c[j] += 1;
            } else {
                s_n += 1;
                s_abs += a;
                s_sq += s;
                if t[j] > ZERO {
                    spur_c[j] += 1;
                }
            }
            used_t += (t[j] > SPARSITY_THRESHOLD) as usize;
            used_g += (g[j] > SPARSITY_THRESHOLD) as usize;
            false_act += (t[j] > SPARSITY_THRESHOLD && g[j] < FALSE_ACTIVATION_TRUTH) as usize;
        }
        mae_sum += if n == 0 { 0.0 } else { fa / n as f64 };
        l2_sum += fs.sqrt();
    }
    let per_frame = |x: f64| if nf == 0 { 0.0 } else { x / nf as f64 };
    let class_stats = |tw: bool| {
        let cols: Vec<usize> = (0..n).filter(|&j| classes.tweaker[j] == tw).collect();
        ErrorStats::from_sums(
            cols.len() * nf,
            cols.iter().map(|&j| abs_c[j]).sum(),
            cols.iter().map(|&j| sq_c[j]).sum(),
        )
    };
    let per_control = (0..n)
        .map(|j| ControlMetrics {
            name: names[j].clone(),
            class: if classes.tweaker[j] {
                "tweaker"
            } else {
                "primary"
            },
            mae: per_frame(abs_c[j]),
            l2: per_frame(sq_c[j]).sqrt(),
            primary_frames: prim_c[j],
            spurious_frames: spur_c[j],
        })
        .collect();
    Ok(EvalReport {
        frames: nf,
        controls: n,
        mae: per_frame(mae_sum),
        l2: per_frame(l2_sum),
        primary: ErrorStats::from_sums(p_n, p_abs, p_sq),
        spurious: ErrorStats::from_sums(s_n, s_abs, s_sq),
        spurious_active: spur_c.iter().sum(),
        primary_controls: class_stats(false),
        tweaker_controls: class_stats(true),
        n_tweakers: classes.tweaker.iter().filter(|t| **t).count(),
        classes: classes.source.clone(),
        sparsity_tracked: per_frame(used_t as f64),
        sparsity_truth: per_frame(used_g as f64),
        false_activations: false_act,
        per_control,
        geometry: None,
    })
}

/// Geometry error of `controls` (frames × the rig's controls) on `rig` against `frames`
/// (frames × M): per frame the RMS over points of the point distance; mean and max over frames.
pub fn geometry_error(
    rig: &dyn Rig,
    controls: &[Vec<f64>],
    frames: &[Vec<f64>],
) -> Result<GeometryError> {
    if controls.len() != frames.len() {
        return Err(Error::shape(
            "geometry frames (one per control frame)",
            controls.len(),
            frames.len(),
        ));
    }
    let m = rig.n_outputs();
    if let Some(k) = frames.iter().position(|f| f.len() != m) {
        return Err(Error::shape(
            format!("geometry frame {k}"),
            m,
            frames[k].len(),
        ));
    }
    let np = rig.n_points().max(1);
    let dim = (m / np).max(1);
    let theta = rig.params();
    // Chunks of frames in parallel, each summing its per-point distances in frame order, then
    // the chunks in order: the same sums for any thread count.
    const CHUNK: usize = 16;
    let parts: Vec<(Vec<f64>, Vec<f64>)> = controls
        .par_chunks(CHUNK)
        .zip(frames.par_chunks(CHUNK))
        .map(|(cs, vs)| {
            let mut per_point = vec![0.0; np];
            let mut rms = Vec::with_capacity(cs.len());
            for (c, v) in cs.iter().zip(vs) {
                let r = rig.eval(c, theta);
                let mut s = 0.0;
                for (k, (a, b)) in r.chunks(dim).zip(v.chunks(dim)).enumerate() {
                    let d2: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
                    s += d2;
                    per_point[k] += d2.sqrt();
                }
                rms.push((s / np as f64).sqrt());
            }
            (rms, per_point)
        })
        .collect();
    let mut rms = Vec::with_capacity(controls.len());
    let mut per_point = vec![0.0; np];
    for (r, p) in parts {
        rms.extend(r);
        for (a, b) in per_point.iter_mut().zip(p) {
            *a += b;
        }
    }
    let nf = controls.len().max(1) as f64;
    per_point.iter_mut().for_each(|x| *x /= nf);
    let mut worst = 0;
    for (k, r) in rms.iter().enumerate() {
        if *r > rms[worst] {
            worst = k;
        }
    }
    Ok(GeometryError {
        rms_mean: if rms.is_empty() {
            0.0
        } else {
            rms.iter().sum::<f64>() / rms.len() as f64
        },
        rms_max: rms.get(worst).copied().unwrap_or(0.0),
        worst_frame: worst,
        per_point,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn metrics_by_hand() {
        let n = names(&["jawOpen", "tweakLip"]);
        let truth = vec![vec![0.5, 0.0], vec![0.0, 0.0]];
        let tracked = vec![vec![0.4, 0.2], vec![0.0, 0.05]];
        let r = evaluate(&n, &tracked, &truth, &Classes::by_prefix(&n)).unwrap();
        assert_eq!(r.n_tweakers, 1);
        assert!((r.mae - (0.3 / 2.0 + 0.05 / 2.0) / 2.0).abs() < 1e-12);
        assert_eq!(r.primary.entries, 1);
        assert!((r.primary.mae - 0.1).abs() < 1e-12);
        assert_eq!(r.spurious.entries, 3);
        assert_eq!(r.spurious_active, 2);
        assert_eq!(r.false_activations, 1);
        assert!((r.sparsity_tracked - 1.0).abs() < 1e-12);
        assert!((r.sparsity_truth - 0.5).abs() < 1e-12);
        assert!((r.tweaker_controls.mae - 0.125).abs() < 1e-12);
        assert!((r.per_control[1].l2 - ((0.04 + 0.0025) / 2.0f64).sqrt()).abs() < 1e-12);
        assert!(evaluate(&n, &tracked, &truth[..1], &Classes::by_prefix(&n)).is_err());
    }
}
