//! Synthetic performers for experiments and tests: a hidden "true" face that a rig of the
//! framework cannot reproduce exactly, its Simon-Says captures and performances with
//! ground-truth controls.
//!
//! The true geometry of controls c is
//!
//!   v*(c) = R(f(M c); θ*) + δ_identity + Σ_(i,j) κ_ij c_i c_j (R(e_j; θ*) − R(0; θ*)) ⊙ w_ij,
//!
//! with θ* the rig's parameters with each control's blocks scaled (a different motion
//! signature), M a mixing of controls of the same region (shapes that bleed into each other),
//! f per-control nonlinear response curves, δ_identity a smooth change of the neutral, and
//! combination correctives κ_ij. Everything is built from [`Rig`] products, so it works for
//! every framework. Deterministic per seed.
//!
//! Synthetic rigs and models live here too: [`joint`] (the MetaHuman-scale joint rig of
//! Section 5.1) and [`flame`] (a FLAME-structured model and semantic map, Section 6.3).

use crate::error::{Error, Result};
use crate::expressions::{region_of_control, ResolvedSet};
use crate::linalg;
use crate::rig::{Rig, RigExt};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

pub mod flame;
pub mod joint;

pub use flame::{synth_flame, synth_semantic_map};
pub use joint::{synth_joint_rig, SynthJointOptions, METAHUMAN_CONTROLS, METAHUMAN_N_PRIMARY};

/// How different the performer is from the rig.
#[derive(Clone, Debug, Serialize)]
pub struct SynthOptions {
    /// Seed (default 1).
    pub seed: u64,
    /// Per-control scale of the motion signature: θ* blocks × U(1 − s, 1 + s) (default 0.25).
    pub scale_spread: f64,
    /// Mixing between controls of one region (default 0.15).
    pub mixing: f64,
    /// Response-curve exponent spread: f(c) = c^γ, γ ∈ [1/(1+g), 1+g] (default 0.3).
    pub response: f64,
    /// Number of combination correctives (default 6) and their strength (default 0.3).
    pub correctives: usize,
    /// Strength of the correctives.
    pub corrective_strength: f64,
    /// Identity change amplitude relative to the face size (default 0.02).
    pub identity: f64,
    /// Capture noise (standard deviation, rig units; default 0.005, i.e. 0.005 cm on a rig in
    /// cm: [`SynthOptions::for_rig`] gives 0.005·s on a rig of length scale s,
    /// [`crate::rig::units`]).
    pub noise: f64,
    /// Rigid head motion of captures: max rotation in degrees (default 2) and translation
    /// relative to the face size (default 0.02).
    pub head_rotation_deg: f64,
    /// Relative translation.
    pub head_translation: f64,
    /// Number of expressions performed with a mistake (default 3).
    pub mistakes: usize,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            seed: 1,
            scale_spread: 0.25,
            mixing: 0.15,
            response: 0.3,
            correctives: 6,
            corrective_strength: 0.3,
            identity: 0.02,
            noise: 0.005,
            head_rotation_deg: 2.0,
            head_translation: 0.02,
            mistakes: 3,
        }
    }
}

impl SynthOptions {
    /// The defaults for `rig`: the noise 0.005·s rig units, s the rig's length scale
    /// ([`crate::rig::units`]); the other lengths are relative to the face already.
    pub fn for_rig(rig: &dyn Rig) -> SynthOptions {
        let d = SynthOptions::default();
        SynthOptions {
            noise: crate::rig::units::Length {
                scale: rig.length_scale(),
            }
            .apply(d.noise, 1),
            ..d
        }
    }
}

/// A hidden true face. See the module docs.
#[derive(Clone, Debug, Serialize)]
pub struct Performer {
    /// θ* (the true parameters).
    pub theta: Vec<f64>,
    /// Row-major n×n control mixing M.
    pub mixing: Vec<f64>,
    /// Response exponents γ_j.
    pub gamma: Vec<f64>,
    /// (i, j, κ) correctives.
    pub correctives: Vec<(usize, usize, f64)>,
    /// Identity offset of the neutral (length M).
    #[serde(skip)]
    pub identity: Vec<f64>,
    /// Per-point weights of the correctives (length points).
    #[serde(skip)]
    pub corrective_weight: Vec<f64>,
}

fn face_size(rest: &[f64]) -> f64 {
    linalg::extent3(rest)
        .into_iter()
        .fold(0.0, f64::max)
        .max(1e-9)
}

impl Performer {
    /// A performer for `rig`; `identity` replaces the smooth random neutral change by a given
    /// neutral (same point count).
    pub fn new(rig: &dyn Rig, identity: Option<&[f64]>, o: &SynthOptions) -> Result<Performer> {
        let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
        let n = rig.n_controls();
        let theta0 = rig.params();
        let rest = rig.rest(theta0);
        let m = rig.n_outputs();
        // Motion signature: scale each control's own parameter blocks.
        let mut theta = theta0.to_vec();
        for j in 0..n {
            let s = 1.0 + rng.gen_range(-o.scale_spread..=o.scale_spread);
            for b in rig.control_param_blocks(j).blocks() {
                theta[b.clone()].iter_mut().for_each(|x| *x *= s);
            }
        }
        // Mixing within regions.
        let regions: Vec<&str> = rig
            .control_names()
            .iter()
            .map(|c| region_of_control(c))
            .collect();
        let mut mixing = vec![0.0; n * n];
        for i in 0..n {
            mixing[i * n + i] = 1.0;
            for j in 0..n {
                if i != j && regions[i] == regions[j] && rng.gen_bool(0.3) {
                    // (An empty range panics: no mixing is 0.)
                    mixing[i * n + j] = if o.mixing > 0.0 {
                        rng.gen_range(0.0..o.mixing)
                    } else {
                        0.0
                    };
                }
            }
        }
        let gamma = (0..n)
            .map(|_| rng.gen_range(1.0 / (1.0 + o.response)..=1.0 + o.response))
            .collect();
        let mut correctives = Vec::new();
        for _ in 0..o.correctives.min(n * n.saturating_sub(1) / 2) {
            let i = rng.gen_range(0..n);
            let mut j = rng.gen_range(0..n);
            if j == i {
                j = (i + 1) % n;
            }
            correctives.push((
                i,
                j,
                rng.gen_range(-o.corrective_strength..=o.corrective_strength),
            ));
        }
        let np = rig.n_points();
        let size = if m == 3 * np { face_size(&rest) } else { 1.0 };
        let identity = match identity {
            Some(v) => {
                if v.len() != m {
                    return Err(Error::shape("identity neutral", m, v.len()));
                }
                linalg::sub(v, &rest)
            }
            None => {
                // A few smooth bumps (Gaussians in space) make a different but plausible face.
                let mut off = vec![0.0; m];
                if m == 3 * np {
                    for _ in 0..6 {
                        let c = rng.gen_range(0..np);
                        let centre = [rest[3 * c], rest[3 * c + 1], rest[3 * c + 2]];
                        let dir: Vec<f64> = (0..3).map(|_| rng.gen_range(-1.0..1.0)).collect();
                        let width = 0.25 * size;
                        for p in 0..np {
                            let d2: f64 =
                                (0..3).map(|d| (rest[3 * p + d] - centre[d]).powi(2)).sum();
                            let w = (-d2 / (2.0 * width * width)).exp() * o.identity * size;
                            for d in 0..3 {
                                off[3 * p + d] += w * dir[d];
                            }
                        }
                    }
                }
                off
            }
        };
        let corrective_weight = (0..np)
            .map(|p| 0.5 + 0.5 * ((p as f64) * 0.01).sin().abs())
            .collect();
        Ok(Performer {
            theta,
            mixing,
            gamma,
            correctives,
            identity,
            corrective_weight,
        })
    }

    /// The effective rig controls f(M c), clamped to the bounds.
    pub fn effective_controls(&self, rig: &dyn Rig, c: &[f64]) -> Vec<f64> {
        let n = c.len();
        (0..n)
            .map(|i| {
                let x: f64 = (0..n).map(|j| self.mixing[i * n + j] * c[j]).sum();
                let (lo, hi) = rig.bounds()[i];
                let y = x.signum() * x.abs().powf(self.gamma[i]);
                y.clamp(lo, hi)
            })
            .collect()
    }

    /// The true geometry v*(c).
    pub fn geometry(&self, rig: &dyn Rig, c: &[f64]) -> Vec<f64> {
        let ce = self.effective_controls(rig, c);
        let mut v = rig.eval(&ce, &self.theta);
        linalg::axpy(1.0, &self.identity, &mut v);
        if !self.correctives.is_empty() {
            let n = c.len();
            let rest = rig.rest(&self.theta);
            let dim = (rig.n_outputs() / rig.n_points()).max(1);
            for &(i, j, k) in &self.correctives {
                let a = c[i] * c[j] * k;
                if a == 0.0 {
                    continue;
                }
                let mut e = vec![0.0; n];
                e[j] = 1.0;
                let d = linalg::sub(&rig.eval(&e, &self.theta), &rest);
                for (q, dq) in d.iter().enumerate() {
                    v[q] += a * dq * self.corrective_weight[q / dim];
                }
            }
        }
        v
    }
}

/// A mistake injected into a capture: the performer also moved `control` by `value`.
#[derive(Clone, Debug, Serialize)]
pub struct Mistake {
    /// Expression name.
    pub expression: String,
    /// The spurious control.
    pub control: String,
    /// Its value.
    pub value: f64,
}

/// Simon-Says captures of `set` by the performer: noise, head motion, optional mistakes.
pub fn captures(
    rig: &dyn Rig,
    p: &Performer,
    set: &ResolvedSet,
    o: &SynthOptions,
) -> (Vec<Vec<f64>>, Vec<Mistake>) {
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed.wrapping_add(1000));
    let names = rig.control_names();
    let np = rig.n_points();
    let is_vertices = rig.n_outputs() == 3 * np;
    let rest = rig.rest(rig.params());
    let size = if is_vertices { face_size(&rest) } else { 1.0 };
    // Mistakes go to expressions of the mouth or eyes region, each adding a control of another region.
    let candidates: Vec<usize> = set
        .expressions
        .iter()
        .enumerate()
        .filter(|(_, e)| e.controls.iter().any(|v| *v != 0.0))
        .map(|(k, _)| k)
        .collect();
    let mut mistakes = Vec::new();
    let mut chosen: Vec<usize> = Vec::new();
    for t in 0..o.mistakes.min(candidates.len()) {
        let k = candidates[(t * 7 + 3) % candidates.len()];
        if chosen.contains(&k) {
            continue;
        }
        let e = &set.expressions[k];
        let own: Vec<&str> = (0..names.len())
            .filter(|&j| e.controls[j] != 0.0)
            .map(|j| region_of_control(&names[j]))
            .collect();
        let others: Vec<usize> = (0..names.len())
            .filter(|&j| !own.contains(&region_of_control(&names[j])) && e.controls[j] == 0.0)
            .collect();
        if others.is_empty() {
            continue;
        }
        let j = others[rng.gen_range(0..others.len())];
        chosen.push(k);
        mistakes.push(Mistake {
            expression: e.name.clone(),
            control: names[j].clone(),
            value: rng.gen_range(0.3..0.5),
        });
    }
    let caps = set
        .expressions
        .iter()
        .map(|e| {
            let mut c = e.controls.clone();
            for m in mistakes.iter().filter(|m| m.expression == e.name) {
                if let Some(j) = rig.control_index(&m.control) {
                    c[j] = m.value;
                }
            }
            let mut v = p.geometry(rig, &c);
            for x in v.iter_mut() {
                *x += o.noise * gaussian(&mut rng);
            }
            if is_vertices && (o.head_rotation_deg > 0.0 || o.head_translation > 0.0) {
                v = random_rigid(&v, &mut rng, o.head_rotation_deg, o.head_translation * size);
            }
            v
        })
        .collect();
    (caps, mistakes)
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
    let u2: f64 = rng.gen_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

fn random_rigid(v: &[f64], rng: &mut ChaCha8Rng, max_deg: f64, max_t: f64) -> Vec<f64> {
    let ax: Vec<f64> = (0..3).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let nrm = linalg::norm(&ax).max(1e-12);
    let (x, y, z) = (ax[0] / nrm, ax[1] / nrm, ax[2] / nrm);
    let a = rng.gen_range(-max_deg..=max_deg).to_radians();
    let (s, c) = a.sin_cos();
    let r = [
        [
            c + x * x * (1.0 - c),
            x * y * (1.0 - c) - z * s,
            x * z * (1.0 - c) + y * s,
        ],
        [
            y * x * (1.0 - c) + z * s,
            c + y * y * (1.0 - c),
            y * z * (1.0 - c) - x * s,
        ],
        [
            z * x * (1.0 - c) - y * s,
            z * y * (1.0 - c) + x * s,
            c + z * z * (1.0 - c),
        ],
    ];
    let t: Vec<f64> = (0..3).map(|_| rng.gen_range(-max_t..=max_t)).collect();
    let mut out = vec![0.0; v.len()];
    for p in 0..v.len() / 3 {
        for i in 0..3 {
            out[3 * p + i] = t[i] + (0..3).map(|j| r[i][j] * v[3 * p + j]).sum::<f64>();
        }
    }
    out
}

/// A range-of-motion performance: every expression at other strengths (ramps to 0.4, 0.7 and
/// 1.0) and pairwise mixes; returns ground-truth controls per frame.
pub fn range_of_motion(set: &ResolvedSet, seed: u64, frames_per_ramp: usize) -> Vec<Vec<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(2000));
    let active: Vec<&Vec<f64>> = set
        .expressions
        .iter()
        .map(|e| &e.controls)
        .filter(|c| c.iter().any(|v| *v != 0.0))
        .collect();
    let mut frames = Vec::new();
    let ramp = |target: &[f64], frames: &mut Vec<Vec<f64>>| {
        let k = frames_per_ramp.max(2);
        for f in 0..k {
            let t = (std::f64::consts::PI * f as f64 / (k - 1) as f64).sin();
            frames.push(target.iter().map(|v| (v * t).clamp(0.0, 1.0)).collect());
        }
    };
    for c in &active {
        let s: f64 = [0.4, 0.7, 1.0][rng.gen_range(0..3)];
        let target: Vec<f64> = c.iter().map(|v| v * s).collect();
        ramp(&target, &mut frames);
    }
    for _ in 0..active.len() {
        let a = active[rng.gen_range(0..active.len())];
        let b = active[rng.gen_range(0..active.len())];
        let (sa, sb) = (rng.gen_range(0.3..0.8), rng.gen_range(0.3..0.8));
        let target: Vec<f64> = a
            .iter()
            .zip(b.iter())
            .map(|(x, y)| (x * sa + y * sb).min(1.0))
            .collect();
        ramp(&target, &mut frames);
    }
    frames
}

/// A pangram-like speech sequence: smooth trajectories of jaw and lip controls through
/// phoneme-like keyframes (one to three mouth/jaw controls each), eased between keys.
pub fn speech(rig: &dyn Rig, seed: u64, n_frames: usize) -> Vec<Vec<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(3000));
    let n = rig.n_controls();
    let mouth: Vec<usize> = (0..n)
        .filter(|&j| matches!(region_of_control(&rig.control_names()[j]), "mouth" | "jaw"))
        .collect();
    let pool = if mouth.is_empty() {
        (0..n).collect::<Vec<_>>()
    } else {
        mouth
    };
    let key_every = 6usize;
    let n_keys = n_frames / key_every + 2;
    let keys: Vec<Vec<f64>> = (0..n_keys)
        .map(|_| {
            let mut c = vec![0.0; n];
            for _ in 0..rng.gen_range(1..=3) {
                let j = pool[rng.gen_range(0..pool.len())];
                c[j] = rng.gen_range(0.2..0.8);
            }
            c
        })
        .collect();
    (0..n_frames)
        .map(|f| {
            let k = f / key_every;
            let t = (f % key_every) as f64 / key_every as f64;
            let s = t * t * (3.0 - 2.0 * t);
            (0..n)
                .map(|j| (1.0 - s) * keys[k][j] + s * keys[k + 1][j])
                .collect()
        })
        .collect()
}

/// Geometry of a performance: the performer's true geometry of each frame of `controls`, in
/// the rig frame (no head motion), with Gaussian noise of standard deviation `noise` drawn
/// from a stream seeded by `seed` (frames are computed in parallel, noise added in order, so
/// the result is the same for any thread count).
pub fn perform(
    rig: &dyn Rig,
    p: &Performer,
    controls: &[Vec<f64>],
    noise: f64,
    seed: u64,
) -> Vec<Vec<f64>> {
    use rayon::prelude::*;
    let mut frames: Vec<Vec<f64>> = controls.par_iter().map(|c| p.geometry(rig, c)).collect();
    if noise > 0.0 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for f in frames.iter_mut() {
            for x in f.iter_mut() {
                *x += noise * gaussian(&mut rng);
            }
        }
    }
    frames
}

/// The rig the performer would be if it were exactly of the rig's framework: the same rig with
/// θ = θ* and the neutral = rest + identity offset (RigExt::set_params / RigExt::set_rest). Mixing,
/// response curves and correctives are not representable and stay hidden.
pub fn true_rig(rig: &mut dyn Rig, p: &Performer) -> Result<()> {
    rig.set_params(&p.theta);
    let mut rest = rig.rest(&p.theta);
    linalg::axpy(1.0, &p.identity, &mut rest);
    rig.set_rest(&rest)
}

/// The best a linear rig can do for this performer: a blendshape rig on the performer's true
/// neutral v*(0) whose shape j is the performer's own geometry change for control j alone,
/// v*(e_j) − v*(0) — its same-region mixing and its scale included, its response curves and
/// correctives not (a linear rig cannot hold them). No calibration from expressions that move
/// several controls at once can do better than this in general: they show only the sum of
/// their controls' shapes. The template's bounds and topology are kept. Vertex rigs only.
pub fn oracle_rig(rig: &dyn Rig, p: &Performer) -> Result<crate::rig::BlendshapeRig> {
    use crate::rig::blendshape::{BlendshapeRig, Shape};
    let n = rig.n_controls();
    if rig.output_kind() != crate::rig::OutputKind::Vertices {
        return Err(Error::invalid(format!(
            "the oracle rig needs vertex outputs; this {} rig has none",
            rig.framework()
        )));
    }
    let zero = vec![0.0; n];
    let base = p.geometry(rig, &zero);
    let shapes: Vec<Shape> = (0..n)
        .into_par_iter()
        .map(|j| {
            let mut e = zero.clone();
            e[j] = 1.0;
            let d = linalg::sub(&p.geometry(rig, &e), &base);
            // Points the control does not move keep exactly their value: a sparse shape.
            Shape::from_dense(rig.control_names()[j].clone(), &d, Some(0.0))
        })
        .collect();
    let mut out = BlendshapeRig::new(base, shapes)?;
    out.set_bounds(rig.bounds().to_vec())?;
    out.set_topology(rig.topology().cloned());
    Ok(out)
}

/// The default expression set for a rig: the first of [`default_expression_sets`].
pub fn default_expression_set(rig: &dyn Rig) -> Result<crate::expressions::ExpressionSet> {
    let mut sets = default_expression_sets(rig)?;
    Ok(sets.swap_remove(0))
}

/// The expression sets a rig can make, the default first: of `arkit-full`, `arkit` and
/// `metahuman-semantic` (in this order) those whose every control the rig has, then one built
/// from the rig's own controls ([`expressions_from_controls`]) where it can be built. Never
/// empty.
///
/// `arkit-full` comes first: a rig with every ARKit shape (ICT-FaceKit, a full ARKit glTF) is
/// calibrated from one capture per shape and side, since from `arkit`'s left+right and
/// four-brow expressions calibration sees only the sum of those shapes, and never sees the
/// shapes `arkit` does not ask for (README, "One capture per shape"). A rig that lacks some
/// of them (the demo rig) gets `arkit`.
pub fn default_expression_sets(rig: &dyn Rig) -> Result<Vec<crate::expressions::ExpressionSet>> {
    use crate::expressions::ExpressionSet;
    let mut out = Vec::new();
    for name in ["arkit-full", "arkit", "metahuman-semantic"] {
        let set = ExpressionSet::load(name)?;
        let all = set
            .expressions
            .iter()
            .flat_map(|e| e.controls.iter())
            .all(|(c, _)| !crate::arkit::resolve(c, rig.control_names()).is_empty());
        if all {
            out.push(set);
        }
    }
    // The set built from the rig's controls is only needed where no built-in one fits.
    match expressions_from_controls(rig) {
        Ok(set) => out.push(set),
        Err(e) if out.is_empty() => return Err(e),
        Err(_) => {}
    }
    Ok(out)
}

/// The left/right partner of a control name (`_L`/`_R`, `Left`/`Right`, `_l`/`_r`), if any.
fn lr_partner(name: &str) -> Option<(String, String)> {
    const PAIRS: [(&str, &str); 6] = [
        ("_L", "_R"),
        ("_l", "_r"),
        ("Left", "Right"),
        ("left", "right"),
        (".L", ".R"),
        ("L", "R"),
    ];
    for (l, r) in PAIRS {
        if let Some(stem) = name.strip_suffix(l) {
            return Some((stem.to_string(), format!("{stem}{r}")));
        }
    }
    None
}

fn snake(name: &str) -> String {
    let mut out = String::new();
    let mut prev_lower = false;
    for ch in name.chars() {
        if ch.is_ascii_alphanumeric() {
            if ch.is_ascii_uppercase() && prev_lower {
                out.push('_');
            }
            prev_lower = ch.is_ascii_lowercase() || ch.is_ascii_digit();
            out.push(ch.to_ascii_lowercase());
        } else {
            if !out.ends_with('_') {
                out.push('_');
            }
            prev_lower = false;
        }
    }
    let s = out.trim_matches('_').to_string();
    if s.starts_with(|c: char| c.is_ascii_lowercase()) {
        s
    } else {
        format!("c_{s}")
    }
}

/// An expression set built from the rig's controls (issue 7): a neutral, one expression per
/// left/right pair (both sides at 1) or per unpaired control, and a few combinations of two
/// expressions of different regions (at 0.6 each). Named `<rig framework>-controls`.
pub fn expressions_from_controls(rig: &dyn Rig) -> Result<crate::expressions::ExpressionSet> {
    use std::fmt::Write as _;
    let names = rig.control_names();
    let mut used = vec![false; names.len()];
    let mut groups: Vec<(String, Vec<String>)> = Vec::new();
    for (i, n) in names.iter().enumerate() {
        if used[i] {
            continue;
        }
        used[i] = true;
        let mut members = vec![n.clone()];
        let mut stem = n.clone();
        if let Some((s, partner)) = lr_partner(n) {
            if let Some(k) = names.iter().position(|m| *m == partner) {
                if !used[k] {
                    used[k] = true;
                    members.push(partner);
                    stem = s;
                }
            }
        }
        groups.push((stem, members));
    }
    let mut seen = std::collections::BTreeSet::new();
    let mut text = format!(
        "# Built from the controls of a {} rig: one expression per left/right pair or control,\n# plus a few combinations.\nname = \"{}-controls\"\n\n[[expression]]\nname = \"neutral\"\ncontrols = []\n",
        rig.framework(),
        rig.framework()
    );
    let quote = |s: &str| serde_json::to_string(s).unwrap_or_default();
    let mut exprs: Vec<(String, Vec<String>)> = Vec::new();
    for (stem, members) in &groups {
        let mut name = snake(stem);
        if name == "neutral" {
            name = "neutral_control".into();
        }
        let base = name.clone();
        let mut k = 2;
        while !seen.insert(name.clone()) {
            name = format!("{base}_{k}");
            k += 1;
        }
        exprs.push((name, members.clone()));
    }
    for (name, members) in &exprs {
        let list: Vec<String> = members.iter().map(|m| quote(m)).collect();
        let _ = write!(
            text,
            "\n[[expression]]\nname = \"{name}\"\ncontrols = [{}]\n",
            list.join(", ")
        );
    }
    // A few combinations: pairs of expressions from different regions.
    let mut combos = 0;
    'outer: for a in 0..exprs.len() {
        for b in a + 1..exprs.len() {
            if combos >= 3 {
                break 'outer;
            }
            let ra = region_of_control(&exprs[a].1[0]);
            let rb = region_of_control(&exprs[b].1[0]);
            if ra == rb || (a + b) % 3 != 0 {
                continue;
            }
            let mut name = format!("{}_and_{}", exprs[a].0, exprs[b].0);
            if !seen.insert(name.clone()) {
                name = format!("{name}_combo");
            }
            let list: Vec<String> = exprs[a]
                .1
                .iter()
                .chain(&exprs[b].1)
                .map(|m| format!("{} = 0.6", quote(m)))
                .collect();
            let _ = write!(
                text,
                "\n[[expression]]\nname = \"{name}\"\ncontrols = {{ {} }}\n",
                list.join(", ")
            );
            combos += 1;
        }
    }
    crate::expressions::ExpressionSet::parse(
        &text,
        std::path::Path::new(&format!(
            "<built from the {} rig's controls>",
            rig.framework()
        )),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::{BlendshapeRig, Shape};

    /// The oracle holds each control's own geometry: with mixing, response curves and
    /// correctives switched off the performer is linear, and the oracle reproduces it for any
    /// controls; with mixing on, it still reproduces every single control at 1 (mixing
    /// included) and differs from the performer's θ* rig there.
    #[test]
    fn the_oracle_is_the_performers_linear_rig() {
        let demo = crate::rig::demo::demo_rig();
        let n = demo.n_controls();
        let linear = SynthOptions {
            seed: 3,
            mixing: 0.0,
            response: 0.0,
            correctives: 0,
            ..Default::default()
        };
        let p = Performer::new(&demo, None, &linear).unwrap();
        let o = oracle_rig(&demo, &p).unwrap();
        assert_eq!(o.control_names(), demo.control_names());
        assert_eq!(o.bounds(), demo.bounds());
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..3 {
            let c: Vec<f64> = (0..n).map(|_| rng.gen_range(0.0..0.6)).collect();
            let d = linalg::norm_inf(&linalg::sub(
                &o.eval(&c, o.params()),
                &p.geometry(&demo, &c),
            ));
            assert!(d < 1e-9, "linear performer: oracle off by {d}");
        }
        let mixed = Performer::new(
            &demo,
            None,
            &SynthOptions {
                seed: 3,
                ..Default::default()
            },
        )
        .unwrap();
        let o = oracle_rig(&demo, &mixed).unwrap();
        let mut truth = demo.clone();
        true_rig(&mut truth, &mixed).unwrap();
        let (mut worst_oracle, mut worst_true) = (0.0f64, 0.0f64);
        for j in 0..n {
            let mut e = vec![0.0; n];
            e[j] = 1.0;
            let v = mixed.geometry(&demo, &e);
            worst_oracle =
                worst_oracle.max(linalg::norm_inf(&linalg::sub(&o.eval(&e, o.params()), &v)));
            worst_true = worst_true.max(linalg::norm_inf(&linalg::sub(
                &truth.eval(&e, truth.params()),
                &v,
            )));
        }
        assert!(
            worst_oracle < 1e-9,
            "oracle off by {worst_oracle} on a single control"
        );
        assert!(
            worst_true > 1e-3,
            "the θ* rig should miss the mixing ({worst_true})"
        );
    }

    #[test]
    fn default_sets() {
        let demo = crate::rig::demo::demo_rig();
        assert_eq!(default_expression_set(&demo).unwrap().name, "arkit");
        // A rig with every shape `arkit-full` names gets it (one capture per shape and side);
        // without one of them (here `mouthLeft`), the set of left+right expressions.
        let full = crate::expressions::ExpressionSet::load("arkit-full").unwrap();
        let mut every: Vec<String> = full
            .expressions
            .iter()
            .flat_map(|e| e.controls.iter().map(|c| c.0.clone()))
            .collect();
        every.sort();
        every.dedup();
        let rig_of = |names: &[String]| {
            let shapes = names
                .iter()
                .enumerate()
                .map(|(j, n)| {
                    let mut d = vec![0.0; 3 * names.len()];
                    d[3 * j] = 1.0;
                    Shape::from_dense(n.as_str(), &d, None)
                })
                .collect();
            BlendshapeRig::new(vec![0.0; 3 * names.len()], shapes).unwrap()
        };
        let set = default_expression_set(&rig_of(&every)).unwrap();
        assert_eq!(set.name, "arkit-full");
        assert_eq!(set.resolve(&rig_of(&every)).unwrap().expressions.len(), 50);
        let fewer: Vec<String> = every
            .iter()
            .filter(|n| *n != "mouthLeft")
            .cloned()
            .collect();
        assert_eq!(
            default_expression_set(&rig_of(&fewer)).unwrap().name,
            "arkit"
        );
        let names = [
            "JawOpen",
            "SmileLeft",
            "SmileRight",
            "eyeBlink_L",
            "eyeBlink_R",
            "tweakNose",
        ];
        let neutral: Vec<f64> = (0..12).map(|k| k as f64).collect();
        let shapes = names
            .iter()
            .enumerate()
            .map(|(j, n)| {
                let mut d = vec![0.0; 12];
                d[j % 12] = 1.0;
                Shape::from_dense(*n, &d, None)
            })
            .collect();
        let rig = BlendshapeRig::new(neutral, shapes).unwrap();
        let set = default_expression_set(&rig).unwrap();
        assert_eq!(set.name, "blendshape-controls");
        let e: Vec<(&str, Vec<&str>)> = set
            .expressions
            .iter()
            .map(|e| {
                (
                    e.name.as_str(),
                    e.controls.iter().map(|c| c.0.as_str()).collect(),
                )
            })
            .collect();
        assert_eq!(e[0], ("neutral", vec![]));
        assert_eq!(e[1], ("jaw_open", vec!["JawOpen"]));
        assert_eq!(e[2], ("smile", vec!["SmileLeft", "SmileRight"]));
        assert_eq!(e[3], ("eye_blink", vec!["eyeBlink_L", "eyeBlink_R"]));
        assert_eq!(e[4], ("tweak_nose", vec!["tweakNose"]));
        assert!(e.len() > 5, "combinations: {e:?}");
        set.resolve(&rig).unwrap();
        // The text round-trips (it is what `synth performer` writes).
        let again = crate::expressions::ExpressionSet::parse(set.text(), "x".as_ref()).unwrap();
        assert_eq!(again.expressions.len(), set.expressions.len());
    }
}
