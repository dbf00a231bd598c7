//! Rig diagnostics: controls a tracker cannot determine. A control whose shape moves no point
//! leaves its value arbitrary; two controls with the same (or proportional) shapes can trade
//! values freely; both make the tracking problem singular. Found from the Gram matrix
//! (∂R/∂c)ᵀ(∂R/∂c) at the middle of the control bounds, never from the dense Jacobian alone.

use super::Rig;
use crate::rig::RigExt;

/// Relative tolerance: a column norm below `ZERO · (largest column norm)` is zero; a cosine
/// above `1 − PARALLEL` makes two columns parallel.
const ZERO: f64 = 1e-12;
const PARALLEL: f64 = 1e-9;

/// One problem of a rig, with the controls it is about and what to do.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct RigIssue {
    /// `zero_shape` or `identical_shapes` / `parallel_shapes`.
    pub kind: &'static str,
    /// The controls concerned.
    pub controls: Vec<String>,
    /// A message naming them, what goes wrong, and a suggestion.
    pub message: String,
}

/// The controls of `rig` (under θ) that a tracker cannot tell apart or cannot determine.
pub fn diagnose(rig: &dyn Rig, theta: &[f64]) -> Vec<RigIssue> {
    let n = rig.n_controls();
    if n == 0 {
        return Vec::new();
    }
    let c: Vec<f64> = rig
        .bounds()
        .iter()
        .map(|&(lo, hi)| {
            let (lo, hi) = (lo.max(-1.0), hi.min(1.0));
            if lo <= hi {
                0.5 * (lo + hi)
            } else {
                0.0
            }
        })
        .collect();
    let g = rig.gram_c(&c, theta);
    let names = rig.control_names();
    let norms: Vec<f64> = (0..n).map(|i| g[(i, i)].max(0.0).sqrt()).collect();
    let largest = norms.iter().cloned().fold(0.0, f64::max);
    let zero = |i: usize| !norms[i].is_finite() || norms[i] <= ZERO * largest;
    let mut out = Vec::new();
    for i in 0..n {
        if zero(i) {
            out.push(RigIssue {
                kind: "zero_shape",
                controls: vec![names[i].clone()],
                message: format!(
                    "control `{}` moves no vertex: a tracker cannot determine its value; fix its \
                     shape or leave it out (`rig import --exclude {}`)",
                    names[i], names[i]
                ),
            });
        }
    }
    for i in 0..n {
        for j in i + 1..n {
            if zero(i) || zero(j) {
                continue;
            }
            let cos = g[(i, j)] / (norms[i] * norms[j]);
            if cos > 1.0 - PARALLEL {
                let identical = (norms[i] - norms[j]).abs() <= 1e-9 * norms[i].max(norms[j]);
                out.push(RigIssue {
                    kind: if identical {
                        "identical_shapes"
                    } else {
                        "parallel_shapes"
                    },
                    controls: vec![names[i].clone(), names[j].clone()],
                    message: format!(
                        "controls `{}` and `{}` have {} shapes: a tracker cannot tell them \
                         apart; merge them or leave one out (`rig import --exclude {}`)",
                        names[i],
                        names[j],
                        if identical {
                            "identical"
                        } else {
                            "proportional"
                        },
                        names[j]
                    ),
                });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::{BlendshapeRig, Shape};

    fn rig(shapes: &[(&str, [f64; 6])]) -> BlendshapeRig {
        let neutral = vec![0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
        let shapes = shapes
            .iter()
            .map(|(n, d)| Shape::from_dense(*n, d, None))
            .collect();
        BlendshapeRig::new(neutral, shapes).unwrap()
    }

    #[test]
    fn a_sound_rig_has_no_issue() {
        let r = rig(&[
            ("a", [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
            ("b", [0.0, 1.0, 0.0, 0.0, 0.0, 0.5]),
        ]);
        assert!(diagnose(&r, r.params()).is_empty());
    }

    #[test]
    fn zero_identical_and_proportional_shapes_are_found() {
        let r = rig(&[
            ("a", [1.0, 0.0, 0.0, 0.0, 2.0, 0.0]),
            ("dead", [0.0; 6]),
            ("a_copy", [1.0, 0.0, 0.0, 0.0, 2.0, 0.0]),
            ("a_half", [0.5, 0.0, 0.0, 0.0, 1.0, 0.0]),
            ("b", [0.0, 1.0, 0.0, 0.0, 0.0, 0.0]),
        ]);
        let issues = diagnose(&r, r.params());
        let kinds: Vec<(&str, Vec<&str>)> = issues
            .iter()
            .map(|i| (i.kind, i.controls.iter().map(String::as_str).collect()))
            .collect();
        assert_eq!(
            kinds,
            [
                ("zero_shape", vec!["dead"]),
                ("identical_shapes", vec!["a", "a_copy"]),
                ("parallel_shapes", vec!["a", "a_half"]),
                ("parallel_shapes", vec!["a_copy", "a_half"]),
            ]
        );
        assert!(issues[1].message.contains("cannot tell them apart"));
        assert!(issues[0].message.contains("--exclude dead"));
    }
}
